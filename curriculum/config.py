"""A run as YAML: the agent, the evaluation protocol and a list of stages (Pydantic models).

Every field is validated before training starts; :func:`load_config` turns Pydantic's errors
into one message naming the file, the key path and what is allowed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PositiveInt,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from agents.config import TD3Config
from tasks.config import TaskConfig
from tasks.evaluation import EVAL_SEED_BASE

METRICS = (
    "cte_variance",
    "avg_reward",
    "avg_reward_per_step",
    "avg_tile_reward",
    "avg_cte",
    "lap_completion_rate",
    "off_road_episodes",
    "mean_speed",
)
"""Evaluation metrics a promotion criterion may test (tasks.metrics.compute_metrics)."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)


class EvalConfig(_Strict):
    """Deterministic evaluation on fixed held-out tracks."""

    every_steps: PositiveInt = 5000
    """Evaluate after each this many environment steps (summed over envs)."""
    episodes: PositiveInt = 10
    """Tracks per evaluation, seeded seed, seed+1, ...; training never sees them."""
    seed: int = Field(EVAL_SEED_BASE, ge=EVAL_SEED_BASE)
    """First evaluation track seed. Training tracks are seeded below EVAL_SEED_BASE (1e9)."""
    plot: bool = True
    """Log an image of the first evaluated lap to TensorBoard at each evaluation."""


class Criterion(_Strict):
    """One promotion test on an evaluation metric: ``{metric: avg_cte, op: "<=", value: 0.3}``."""

    metric: Literal[METRICS]  # type: ignore[valid-type]
    op: Literal[">=", ">", "<=", "<", "=="]
    value: float


_SPEED_MODES = {"fixed_speed": "fixed", "sampled_speed": "sampled", "acceleration": "acceleration"}


class StageConfig(_Strict):
    """One stage: what the car must do, for how long, and when it is done.

    ``kind`` fixes the speed mode and which action dimensions a scripted controller drives:
    fixed_speed and sampled_speed steer only; acceleration drives [steer, gas, brake] directly
    (the paper's extension 2).
    """

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    """Stage name; names the stage's checkpoint and evaluation files."""
    kind: Literal["fixed_speed", "sampled_speed", "acceleration"]
    task: dict[str, Any] = Field(default_factory=dict)
    """Keyword arguments of PathFollowing-v0 (tasks.config.TaskConfig) other than speed_mode."""
    max_episode_steps: PositiveInt = 2000
    """Step limit of a training and evaluation episode (a truncation)."""
    max_steps: PositiveInt
    """Budget of the stage in environment steps (summed over envs)."""
    min_steps: int = Field(0, ge=0)
    """Environment steps before the stage may end on its criteria."""
    criteria: list[Criterion] = Field(default_factory=list)
    """All must hold at `patience` consecutive evaluations to end the stage early."""
    patience: PositiveInt = 1
    """Consecutive evaluations (after min_steps) at which every criterion must hold."""
    on_budget_exhausted: Literal["stop", "promote"] = "promote"
    """At max_steps without promotion: end the run (stop) or go on to the next stage."""
    exploration_noise: float | None = Field(None, ge=0.0)
    """Overrides the agent's exploration noise on entering the stage."""
    tau: float | None = Field(None, gt=0.0, le=1.0)
    """Overrides the agent's tau on entering the stage."""

    @field_validator("task")
    @classmethod
    def _check_task(cls, task: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        """Validate the env arguments now, not when the env is built."""
        if "speed_mode" in task:
            raise ValueError("speed_mode is set by the stage's kind; remove it")
        kind = info.data.get("kind")
        if kind is not None:
            try:
                TaskConfig(speed_mode=_SPEED_MODES[kind], **task)
            except ValidationError as e:
                problems = "; ".join(
                    f"{'.'.join(map(str, err['loc'])) or 'task'}: "
                    f"{err['msg'].removeprefix('Value error, ')}"
                    + (" (unknown key)" if err["type"] == "extra_forbidden" else "")
                    for err in e.errors()
                )
                raise ValueError(problems) from None
        return task

    @model_validator(mode="after")
    def _check(self) -> StageConfig:
        if self.min_steps > self.max_steps:
            raise ValueError(f"min_steps ({self.min_steps}) exceeds max_steps ({self.max_steps})")
        return self

    @property
    def speed_mode(self) -> str:
        return _SPEED_MODES[self.kind]

    def task_config(self) -> TaskConfig:
        return TaskConfig(speed_mode=self.speed_mode, **self.task)


class RunConfig(_Strict):
    """A whole run: ``curriculum run CONFIG`` trains its stages in order with one agent."""

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    """Run name; the default run directory is runs/<name>."""
    seed: int = Field(0, ge=0)
    """Seeds networks, exploration and the training tracks."""
    agent: TD3Config = Field(default_factory=TD3Config)
    eval: EvalConfig = Field(default_factory=EvalConfig)
    stages: Annotated[list[StageConfig], Field(min_length=1)]
    torch_threads: PositiveInt = 1
    """CPU threads for torch; one is fastest for these 100-unit networks on small machines."""

    @model_validator(mode="after")
    def _unique_names(self) -> RunConfig:
        names = [s.name for s in self.stages]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"stage names must be unique, repeated: {duplicates}")
        return self


class ConfigError(Exception):
    """A config that cannot be used; the message says where and why."""


def _location(loc: tuple[Any, ...], data: Any) -> str:
    """Key path such as ``stages[0](fixed).task.speed``: list items show their ``name``."""
    path, node = "", data
    for item in loc:
        if isinstance(item, int) and isinstance(node, list) and item < len(node):
            node = node[item]
            name = node.get("name") if isinstance(node, dict) else None
            path += f"[{item}]" + (f"({name})" if name else "")
        else:
            path += f".{item}" if path else str(item)
            node = node.get(item) if isinstance(node, dict) else None
    return path or "(top level)"


def parse_config(data: Any, source: str = "<config>") -> RunConfig:
    """Validate a mapping as a :class:`RunConfig`, raising :class:`ConfigError` on any problem."""
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: expected a mapping of keys at the top level, got {type(data).__name__}"
        )
    try:
        return RunConfig.model_validate(data)
    except ValidationError as e:
        lines = [f"{source}: {e.error_count()} problem(s) in the config:"]
        for err in e.errors():
            # Union/tagged errors carry the model name in loc; drop names that are not keys.
            loc = tuple(x for x in err["loc"] if not (isinstance(x, str) and x[:1].isupper()))
            where = _location(loc, data)
            message = err["msg"].removeprefix("Value error, ")
            if err["type"] == "extra_forbidden":
                message = "unknown key"
            lines.append(
                f"  - {where}: {message} (got {err.get('input')!r})"
                if err["type"] != "missing"
                else f"  - {where}: required key missing"
            )
        raise ConfigError("\n".join(lines)) from None


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> RunConfig:
    """Read and validate a YAML run config; ``overrides`` replace top-level keys (e.g. seed)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if isinstance(data, dict) and overrides:
        data = {**data, **overrides}
    return parse_config(data, str(path))


def dump_config(config: RunConfig) -> str:
    """The resolved config (every default filled in) as YAML."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
