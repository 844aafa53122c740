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
    PositiveFloat,
    PositiveInt,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from agents.config import LearnerSettings, TD3BCConfig, TD3Config
from curriculum.config_compat import MOVED_STAGE_KEYS, upgraded
from tasks.config import TaskConfig
from tasks.evaluation import EVAL_SEED_BASE, TEST_SEED
from tasks.rewards import STORED_TERM_CONSTANTS, TERM_NAMES

METRICS = (
    "cte_variance",
    "avg_reward",
    "avg_reward_per_step",
    "avg_tile_reward",
    "avg_cte",
    "max_cte",
    "lap_completion_rate",
    "off_road_episodes",
    "stalled_episodes",
    "mean_speed",
    "mean_lap_time_s",
    "median_lap_time_s",
)
"""Evaluation metrics a promotion criterion may test (tasks.metrics.compute_metrics). A lap
time is None unless every episode completed its lap, and then fails every criterion on it."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)


class EvalConfig(_Strict):
    """Deterministic evaluation on fixed held-out tracks."""

    every_steps: PositiveInt = 5000
    """Evaluate after each this many environment steps (summed over envs)."""
    episodes: PositiveInt = 10
    """Tracks per evaluation, seeded seed, seed+1, ...; training never sees them."""
    seed: int = Field(EVAL_SEED_BASE, ge=EVAL_SEED_BASE)
    """First evaluation track seed. Training tracks are seeded below EVAL_SEED_BASE (1e9);
    the evaluation tracks (with the stages' confirmation tracks) end before TEST_SEED
    (1,000,001,000), where the held-out test tracks begin."""
    plot: bool = True
    """Log an image of the first evaluated lap to TensorBoard at each evaluation."""


class Criterion(_Strict):
    """One promotion test on an evaluation metric: ``{metric: avg_cte, op: "<=", value: 0.3}``."""

    metric: Literal[METRICS]  # type: ignore[valid-type]
    """An evaluation metric (the keys of `curriculum eval --json`)."""
    op: Literal[">=", ">", "<=", "<", "=="]
    """Comparison of the metric with the value."""
    value: float
    """Threshold."""

    def __str__(self) -> str:
        return f"{self.metric} {self.op} {self.value:g}"


StageKind = Literal["fixed_speed", "sampled_speed", "masked_acceleration", "full_acceleration"]
_SPEED_MODES = {
    "fixed_speed": "fixed",
    "sampled_speed": "sampled",
    "masked_acceleration": "acceleration",
    "full_acceleration": "acceleration",
}


class LayoutConfig(_Strict):
    """One observation and action layout for every stage, so no weight changes shape.

    Merged into each stage's ``task``: the superset observation [heading, cte, speed, extras]
    and the action [steer, gas, brake] (gas and brake are ignored at a forced wheel speed).
    """

    observe_speed: bool = True
    """Put the normalised speed in the observation (the paper does outside fixed speed)."""
    speed_obs_range: tuple[float, float] = (0.0, 150.0)
    """Wheel speeds (rad/s) mapped to [0.01, 1]; one scale for constant and measured speed."""
    lookahead: tuple[float, ...] = ()
    """Track heading change observed this far ahead (world units), e.g. [10, 30, 60]."""
    observe_target_speed: bool = False
    """Append the speed profile's target speed (same scale as the speed)."""
    observe_motion: bool = False
    """Append the car's yaw rate, sideways velocity and rear-wheel slip (TaskConfig)."""

    def task_kwargs(self) -> dict[str, Any]:
        return {**self.model_dump(), "full_action": True}


class SpeedControllerConfig(_Strict):
    """Gains of the speed-tracking controller that drives masked gas and brake."""

    gas_gain: float = Field(0.1, ge=0.0)
    """Gas per rad/s below the target speed."""
    brake_gain: float = Field(0.05, ge=0.0)
    """Brake per rad/s above the target plus the deadband."""
    deadband: float = Field(2.0, ge=0.0)
    """Overshoot (rad/s) tolerated before braking."""
    max_brake: float = Field(0.8, ge=0.0, lt=0.9)
    """Brake cap; the car locks its wheels from 0.9."""


class SpeedCommandConfig(_Strict):
    """Gas and brake as commands to a target speed (tasks.action_mask.SpeedCommandWrapper):
    each step the target moves by ``rate * (gas - brake)`` and relaxes by ``leak`` of its
    gap to the task's optimal speed; the stage's speed controller drives the pedals."""

    rate: float = Field(3.0, gt=0.0)
    """rad/s per step of a full command (gas 1, brake 0)."""
    leak: float = Field(0.1, ge=0.0, lt=1.0)
    """Fraction of the gap to the optimal speed the target loses each step: a constant command
    sets the target about ``rate / leak`` rad/s from it, and counts for about 1 / leak steps."""
    speed_range: tuple[float, float] = (40.0, 100.0)
    """(low, high) rad/s the target stays within."""

    @model_validator(mode="after")
    def _ordered(self) -> SpeedCommandConfig:
        low, high = self.speed_range
        if not 0.0 <= low < high:
            raise ValueError(f"speed_range must be 0 <= low < high rad/s, got {self.speed_range}")
        return self


class ActorFitConfig(_Strict):
    """A supervised fit of actor outputs, then critic steps (the warm start)."""

    gradient_steps: PositiveInt = 2000
    """Regression steps (each on one batch sampled from the replay buffer)."""
    batch_size: PositiveInt = 256
    """States per regression step."""
    lr: float = Field(1e-3, gt=0.0)
    """Adam learning rate of the regression (a temporary optimiser; the actor's is kept)."""
    critic_steps: int = Field(5000, ge=0)
    """Then TD3 gradient steps on the critics alone (the actor frozen, every action taken from
    the buffer), so they learn the value of the imitated driving under this stage's reward
    before the actor follows their gradient."""


class WarmStartConfig(ActorFitConfig):
    """Supervised warm start of the actions a stage unmasks (see EntryConfig.warm_start)."""

    target: Literal["stored", "speed_controller"] = "stored"
    """What the gas and brake outputs are fitted to at each stored state. stored: the applied
    actions in the buffer, what the previous stage's speed controller did along its target
    speeds. speed_controller: what this stage's `speed_controller` would do with one
    constant target, the speed the stage's reward pays most for (its task's
    `optimal_speed`); it depends on the observed speed only, so the actor can represent
    it, where the stored actions followed targets the actor never saw (fitted to those, it
    learns their average at each speed, gas and brake at once, and drove faster than the
    targets' mean in docs/experiments.md). Needs the speed in the observation."""


class EntryConfig(_Strict):
    """What the stage does on its entry, before it trains, and while its actor is frozen at
    its start. Done once: a resumed stage has it in its checkpoint."""

    replay: Literal["keep", "clear", "relabel"] = "relabel"
    """Keep stored rewards, empty the buffer, or recompute every stored reward under this
    stage's reward weights from the stored reward terms. Under ``speed_command`` a kept or
    relabelled buffer's gas and brake, the previous stage's pedal positions, become the
    steady command (0.5 and 0.5)."""
    warm_start: WarmStartConfig | None = None
    """Fit the actor's newly unmasked outputs (gas and brake, which the previous stage's speed
    controller drove) at the replay buffer's states to what a speed controller does there
    (WarmStartConfig.target), so the agent takes over driving as the controller did rather
    than from outputs that never got a gradient. None: no warm start. Needs a
    full_acceleration stage."""
    freeze_actor_steps: int = Field(0, ge=0)
    """Environment steps at the start of the stage during which only the critics learn (the
    actor is frozen where it entered), so they fit the new stage's dynamics and reward before
    the actor follows their gradient. Without it, critics fitted to the previous stage (or,
    after replay: clear, to a near-empty buffer) can steer the carried-over actor off within
    the stage's first evaluations. Must not exceed the stage's min_steps, so the stage cannot
    end before its actor has trained."""
    evaluate: bool = False
    """Evaluate once on entry (after any warm start), before training: the policy the stage
    starts from then counts for its criteria and competes for its best checkpoint, so with
    hand_over.weights: best a stage never ends worse than it began."""

    @model_validator(mode="after")
    def _check(self) -> EntryConfig:
        if self.warm_start is not None and self.replay == "clear":
            raise ValueError(
                "warm_start imitates the actions stored in the replay buffer, which "
                "replay: clear empties first; use keep or relabel"
            )
        return self


class HandOverConfig(_Strict):
    """The weights the stage ends with and hands to the next stage (and its checkpoint)."""

    weights: Literal["last", "best"] = "last"
    """'last', the current ones; 'best', those of the stage's best evaluation
    (checkpoints/<stage>.best.pt: most of the stage's criteria met, then fewest off road or
    stalled, then reward per step) when it beats the last one; the last ones are then kept
    as checkpoints/<stage>.last.pt. TD3 can fall off late in a stage; 'best' keeps a collapse
    from being carried forward. The replay buffer and counters are the current ones either
    way."""
    confirm_episodes: int = Field(0, ge=0)
    """With weights: best, an evaluation that would become the stage's best is first driven
    on this many further evaluation tracks (the seeds after eval.episodes'), and is kept only
    if it still scores above the best over all of its tracks; the best's score is then that
    over all of them. A few tracks do not certify a fast policy's margin to the road's edge,
    and confirming only would-be bests costs far less than driving more tracks at every
    evaluation. Promotion follows the evaluations as before. 0: no confirmation
    (docs/experiments.md, 2026-12-22, "Confirming the would-be best on ten more tracks")."""
    actor_average: int | None = Field(None, gt=0)
    """Keep an exponential moving average of the actor's weights: each gradient step moves it
    1/actor_average of the way (a horizon of about that many gradient steps). The actor can
    swing from one evaluation to the next; its average moves more slowly. average_role says
    what it is for. None: no average."""
    average_role: Literal["judged", "fallback"] = "judged"
    """What the actor_average is for. judged: the stage's evaluations, and so its criteria and
    hand-over, drive it instead of the actor, and the stage hands over the average it judged
    (probed on the lap-time stage and not adopted). fallback: evaluations drive the actor,
    and when one misses a criterion the average is evaluated on the same tracks too, as a
    candidate for weights: best only (promotion follows the actor's evaluations); the stage
    hands over whichever scored best, the actor or the average. Needs actor_average and
    weights: best. configs/full.yaml's last stage uses it (docs/experiments.md,
    2026-12-18, "The actor's average as a fallback")."""

    @model_validator(mode="after")
    def _check(self) -> HandOverConfig:
        if self.average_role == "fallback" and (
            self.actor_average is None or self.weights != "best"
        ):
            raise ValueError(
                "average_role: fallback makes the actor's moving average a candidate for the "
                "hand-over: set actor_average (its horizon) and weights: best"
            )
        if self.confirm_episodes and self.weights != "best":
            raise ValueError(
                "confirm_episodes confirms an evaluation before it becomes the stage's best "
                "checkpoint: set weights: best"
            )
        return self


class SpeedLevelsConfig(_Strict):
    """An automatic curriculum inside a stage, as Isaac Lab's terrain levels: the stage trains
    and is evaluated at one level's speeds at a time, slowest first, and moves up a level at an
    evaluation where every ``advance`` criterion held. Its own criteria (promotion) and its
    best checkpoint count only from the level it is at: a level's evaluations are not compared
    with an easier one's. Outside training (`curriculum eval` of its checkpoints, the next
    stage's references) the stage is its last level."""

    ranges: Annotated[list[tuple[PositiveFloat, PositiveFloat]], Field(min_length=2)]
    """``task.speed_range`` of each level (rad/s), slowest first: the per-episode speed of a
    sampled_speed stage, the target speeds of a masked_acceleration one."""
    advance: Annotated[list[Criterion], Field(min_length=1)]
    """All must hold at one evaluation to move up a level (from the last one, the stage's
    ``criteria`` promote)."""

    @field_validator("ranges")
    @classmethod
    def _check_ranges(cls, ranges: list[tuple[float, float]]) -> list[tuple[float, float]]:
        for k, (lo, hi) in enumerate(ranges):
            if lo > hi:
                raise ValueError(f"level {k}: (min, max) with min <= max, got {(lo, hi)}")
        return ranges


class PriceConfig(_Strict):
    """A price on one criterion, learned from the stage's evaluations: a Lagrange multiplier.
    After each evaluation of the actor, the weight the critics put on ``term`` (over the
    learner's ``reward_shaping``) moves by ``step * (metric / target - 1)``, clipped to [0,
    ``max_weight``]: it rises while the evaluations are over the target and falls while under
    it, so the learner trades speed for the line only as far as the criterion needs. The
    environment's reward, and so every evaluation and the hand-over's ranking, is unchanged."""

    metric: Literal["avg_cte", "max_cte", "cte_variance"] = "avg_cte"
    """The evaluation metric held at ``target`` (world units); lower is better."""
    target: PositiveFloat
    """Where the price holds the metric: under a criterion's threshold by the margin the
    evaluation tracks' figures miss unseen tracks by."""
    term: Literal[TERM_NAMES] = "centre_abs"  # type: ignore[valid-type]
    """The raw reward term (tasks.rewards.TERM_NAMES) the price weighs; a penalty (<= 0)."""
    step: PositiveFloat
    """Weight added per evaluation at twice the target (units of the term's weight)."""
    max_weight: PositiveFloat
    """The most the price adds to the term's weight."""


class BCConfig(TD3BCConfig):
    """TD3+BC in this stage alone (later stages do not inherit it): the actor minimises
    -alpha * Q / mean|Q| + (pi(s) - a)^2 over the learned action dimensions, a being the
    reference action."""

    reference: Literal["stored", "speed_controller", "entry_policy"] = "stored"
    """The action a the actor is pulled towards: the replay buffer's (stored), or, for gas and
    brake, what the stage's speed controller does keeping the reward's optimal speed at the
    batch's states (speed_controller; as WarmStartConfig.target, steering still the stored
    one), so the actor improves on the controller it was warm-started from rather than
    drifting back to the previous stage's data; needs a full_acceleration stage and the speed
    observed. entry_policy: what the actor did at the batch's states as it entered the stage
    (after any warm start), a frozen copy kept in the checkpoint. The stored actions are the
    actor's own once the stage has driven a while, so they follow it wherever it drifts; the
    entry policy does not. Probed on the lap-time stage, where the steering must change with
    the speed, and not in configs/full.yaml (docs/experiments.md, 2026-12-18,
    "Seed 7's CTE: TD3+BC on the entry steering")."""


def _check_env_arguments(kind: str | None, task: dict[str, Any]) -> None:
    """Raise ValueError naming each problem of ``task`` as PathFollowing-v0's arguments."""
    if "speed_mode" in task:
        raise ValueError("speed_mode is set by the stage's kind; remove it")
    if kind is None:  # the kind's own error is reported
        return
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


class StageConfig(_Strict):
    """One stage: what the car must do, for how long, and when it is done; then how it starts
    (``entry``), what it hands on (``hand_over``), and how its learner differs (``learner``,
    ``bc``).

    ``kind`` fixes the speed mode and who drives which action:

    - fixed_speed: the agent steers at a constant wheel speed;
    - sampled_speed: the agent steers at a speed drawn per episode (speed observed);
    - masked_acceleration: real gas/brake physics, but a speed-tracking controller drives gas
      and brake along the task's speed profile; the agent only steers;
    - full_acceleration: the agent drives steer, gas and brake (the paper's extension 2).
    """

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    """Stage name; names the stage's checkpoint and evaluation files."""
    kind: StageKind
    """Speed mode and who drives which action (see the stage description above)."""
    task: dict[str, Any] = Field(default_factory=dict)
    """Keyword arguments of PathFollowing-v0 (tasks.config.TaskConfig) other than speed_mode."""
    eval_task: dict[str, Any] = Field(default_factory=dict)
    """Task keys that differ in the stage's evaluations (its criteria, its hand-over choice,
    its eval JSON and ``curriculum eval`` of its checkpoints) from its training, e.g. a
    ``speed_range`` of the next stage's speeds. Empty: evaluated as trained."""
    max_episode_steps: PositiveInt = 2000
    """Step limit of a training and evaluation episode (a truncation)."""
    max_steps: PositiveInt
    """Budget of the stage in environment steps (summed over envs). Checked after each training
    iteration, so a stage can run over by up to one iteration (the paper's iteration lasts
    until every env has finished an episode)."""
    min_steps: int = Field(0, ge=0)
    """Environment steps before the stage may end on its criteria."""
    takes_unused_budget: bool = False
    """The steps that the stages before it in this run left of their ``max_steps`` are added
    to its ``max_steps`` (and to ``min_steps`` where that is its whole budget), so the run
    takes the sum of the budgets: a curriculum at as many steps as its ``--ablate
    last-alone``. Stages a ``--from-stage`` run did not run leave nothing."""
    criteria: list[Criterion] = Field(default_factory=list)
    """All must be met at `patience` consecutive evaluations to end the stage early."""
    patience: PositiveInt = 1
    """Consecutive evaluations (after min_steps) at which every criterion must be met."""
    on_budget_exhausted: Literal["stop", "promote"] = "promote"
    """At max_steps without promotion: end the run (stop) or go on to the next stage."""
    speed_controller: SpeedControllerConfig = Field(default_factory=SpeedControllerConfig)
    """Drives gas and brake in masked_acceleration stages (and follows speed_command)."""
    speed_command: SpeedCommandConfig | None = None
    """full_acceleration only: the agent's gas and brake command a target speed that the
    stage's speed controller follows (SpeedCommandConfig) instead of moving the pedals. None:
    the agent's gas and brake are the pedals."""
    speed_levels: SpeedLevelsConfig | None = None
    """sampled_speed and masked_acceleration: speeds that grow within the stage, a level at a
    time, on a metric threshold (SpeedLevelsConfig); the levels then set ``task.speed_range``.
    None: the stage's speeds stay ``task.speed_range``."""
    price: PriceConfig | None = None
    """A learned price on one criterion's term for the critics (PriceConfig, a Lagrange
    multiplier). None: the learner's reward_shaping as it is."""
    entry: EntryConfig = Field(default_factory=EntryConfig)
    """On entering the stage: the replay buffer, a warm start, an entry evaluation, and steps
    with the actor frozen."""
    hand_over: HandOverConfig = Field(default_factory=HandOverConfig)
    """The weights the stage hands to the next one: its last or its best evaluation's."""
    learner: LearnerSettings = Field(default_factory=LearnerSettings)
    """The agent's settings that change from this stage on (each in force until a later
    stage changes it again)."""
    bc: BCConfig | None = None
    """TD3+BC in this stage (BCConfig). None: plain TD3."""

    @field_validator("task")
    @classmethod
    def _check_task(cls, task: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        """Validate the env arguments now, not when the env is built."""
        _check_env_arguments(info.data.get("kind"), task)
        return task

    @field_validator("eval_task")
    @classmethod
    def _check_eval_task(cls, eval_task: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        # With the task invalid (its own error is reported), eval_task's keys are checked alone.
        task = info.data.get("task", {})
        _check_env_arguments(info.data.get("kind"), {**task, **eval_task})
        return eval_task

    def with_budget(self, budget: int) -> StageConfig:
        """This stage with ``max_steps`` = ``budget`` env steps: ``min_steps`` becomes the new
        budget where it was the whole old one, else stays, capped at the new budget."""
        whole = self.min_steps == self.max_steps
        minimum = budget if whole else min(self.min_steps, budget)
        return self.model_copy(update={"max_steps": budget, "min_steps": minimum})

    def with_extra_budget(self, steps: int) -> StageConfig:
        """This stage with ``steps`` more env steps of budget (``takes_unused_budget``)."""
        return self if steps <= 0 else self.with_budget(self.max_steps + steps)

    def evaluated(self) -> StageConfig:
        """This stage as its evaluations run it: ``task`` with ``eval_task`` over it."""
        if not self.eval_task:
            return self
        return self.model_copy(update={"task": {**self.task, **self.eval_task}, "eval_task": {}})

    @model_validator(mode="after")
    def _check(self) -> StageConfig:
        """What one block cannot check alone: the blocks against the stage's kind and steps."""
        if self.min_steps > self.max_steps:
            raise ValueError(f"min_steps ({self.min_steps}) exceeds max_steps ({self.max_steps})")
        frozen = self.entry.freeze_actor_steps
        if frozen > self.min_steps:
            raise ValueError(
                f"entry.freeze_actor_steps ({frozen}) exceeds min_steps ({self.min_steps}): "
                "the stage could end before its actor has trained"
            )
        unmasking = self.kind == "full_acceleration"
        if self.entry.warm_start is not None and not unmasking:
            raise ValueError(
                f"entry.warm_start fits the actions a stage unmasks; only full_acceleration "
                f"unmasks gas and brake, but this stage is {self.kind}"
            )
        if self.bc is not None and self.bc.reference == "speed_controller" and not unmasking:
            raise ValueError(
                "bc.reference: speed_controller pulls gas and brake towards the speed "
                f"controller; it needs a full_acceleration stage, but this stage is {self.kind}"
            )
        if self.speed_command is not None and not unmasking:
            raise ValueError(
                f"speed_command is how the agent drives gas and brake; this stage is "
                f"{self.kind}, where it does not (only full_acceleration)"
            )
        if self.speed_levels is not None:
            if self.kind not in ("sampled_speed", "masked_acceleration"):
                raise ValueError(
                    f"speed_levels grow a stage's speed_range: a sampled_speed or "
                    f"masked_acceleration stage's, but this stage is {self.kind}"
                )
            for block in ("task", "eval_task"):
                if "speed_range" in getattr(self, block):
                    raise ValueError(
                        f"speed_levels set the stage's speed range, in training and in its "
                        f"evaluations: remove {block}.speed_range"
                    )
        if self.speed_command is not None and self.task.get("speed_change_prob", 0.0):
            raise ValueError(
                "speed_command: the agent moves the target speed, so the task must not "
                "redraw it (set speed_change_prob: 0)"
            )
        return self

    @property
    def speed_mode(self) -> str:
        return _SPEED_MODES[self.kind]

    @property
    def masked(self) -> tuple[bool, bool, bool]:
        """[steer, gas, brake]: True where the speed controller, not the agent, drives."""
        return (False, True, True) if self.kind == "masked_acceleration" else (False,) * 3

    def learn_mask(self, act_dim: int) -> list[bool]:
        """Action dimensions the agent learns here: steer only, unless full_acceleration."""
        if act_dim == 1 or self.kind == "full_acceleration":
            return [True] * act_dim
        return [True] + [False] * (act_dim - 1)

    def at_level(self, level: int) -> StageConfig:
        """This stage at speed level ``level`` (SpeedLevelsConfig): ``task.speed_range`` is
        that level's. Without speed_levels, the stage itself."""
        if self.speed_levels is None:
            return self
        speeds = tuple(self.speed_levels.ranges[level])
        return self.model_copy(update={"task": {**self.task, "speed_range": speeds}})

    def task_config(self, layout: LayoutConfig | None = None) -> TaskConfig:
        """The env arguments: the stage's task, with the run's shared layout merged in (a stage
        with speed_levels not put at one, :meth:`at_level`, is at its last)."""
        extra = layout.task_kwargs() if layout is not None else {}
        clash = sorted(set(extra) & set(self.task))
        if clash:
            raise ValueError(f"stage {self.name!r} sets {clash}, which the run's layout fixes")
        task = self.task
        if self.speed_levels is not None and "speed_range" not in task:
            task = {**task, "speed_range": tuple(self.speed_levels.ranges[-1])}
        return TaskConfig(speed_mode=self.speed_mode, **task, **extra)


class RunConfig(_Strict):
    """A whole run: ``curriculum run CONFIG`` trains its stages in order with one agent."""

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    """Run name; the default run directory is runs/<name>."""
    seed: int = Field(0, ge=0)
    """Seeds networks, exploration and the training tracks."""
    agent: TD3Config = Field(default_factory=TD3Config)
    """The learner's hyperparameters (one agent lives across all stages)."""
    eval: EvalConfig = Field(default_factory=EvalConfig)
    """Evaluation protocol shared by every stage."""
    layout: LayoutConfig | None = None
    """Shared observation/action layout of a multi-stage curriculum; None keeps each stage's
    own (the paper's) layout, which only works when all stages have the same one."""
    stages: Annotated[list[StageConfig], Field(min_length=1)]
    """The stages, trained in this order."""
    torch_threads: PositiveInt = 1
    """CPU threads for torch. One suits runs side by side (a sweep's workers) on a small
    machine; a run alone on 2 idle cores learns ~1.2x faster with 2 (`curriculum run
    --torch-threads 2`). Another count sums the matrix products in another order, so its
    run is another draw of the same seed."""

    def learner_settings(self, index: int) -> LearnerSettings:
        """The learner's settings in force in stage ``index``: for each, the last of stages
        0..index to set it (its ``learner`` block), else the agent's own. Exploration noise
        and tau stay None until a stage sets them: the agent's own values are then its
        schedule's, which its one-off reductions change."""
        scheduled = ("exploration_noise", "tau")
        settings = {
            key: None if key in scheduled else getattr(self.agent, key, None)
            for key in LearnerSettings.model_fields
        }
        for stage in self.stages[: index + 1]:
            settings.update(stage.learner.model_dump(exclude_none=True))
        return LearnerSettings(**settings)

    @model_validator(mode="after")
    def _unique_names(self) -> RunConfig:
        names = [s.name for s in self.stages]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"stage names must be unique, repeated: {duplicates}")
        for stage in self.stages:
            ws = stage.entry.warm_start
            task = stage.task_config(self.layout)  # a layout key set twice, a bad merged value
            stage.evaluated().task_config(self.layout)
            uses = [
                name
                for name, used in (
                    ("entry.warm_start.target", ws and ws.target),
                    ("bc.reference", stage.bc and stage.bc.reference),
                )
                if used == "speed_controller"
            ]
            if uses and not task.resolved_observe_speed():
                raise ValueError(
                    f"stage {stage.name!r}: {' and '.join(uses)} speed_controller computes gas "
                    "and brake from the observed speed, but the observation has none; set "
                    "layout.observe_speed: true"
                )
        self._relabel_constants_agree()
        self._evaluation_tracks_before_the_test_tracks()
        return self

    def _evaluation_tracks_before_the_test_tracks(self) -> None:
        """The tracks that choose weights (eval.seed.., with the confirmation tracks after
        them) stay below TEST_SEED: a final test on tracks the run chose its weights on
        would read better than the policy is."""
        confirm = max(s.hand_over.confirm_episodes for s in self.stages)
        tracks = self.eval.episodes + confirm
        last = self.eval.seed + tracks - 1
        if last >= TEST_SEED:
            counted = f"eval.episodes {self.eval.episodes}" + (
                f" + hand_over.confirm_episodes {confirm}" if confirm else ""
            )
            raise ValueError(
                f"eval.seed {self.eval.seed}: the evaluation tracks ({counted}) reach "
                f"{last}, into the held-out test tracks from {TEST_SEED}; allowed: eval.seed "
                f"from {EVAL_SEED_BASE} to {TEST_SEED - tracks}"
            )

    def _relabel_constants_agree(self) -> None:
        """A relabelling stage recomputes stored rewards under its weights, from raw terms
        (and terminated flags) that carry the collecting stages' constants: those must be
        its own, else the relabelled rewards are not its reward."""
        first_kept = 0  # the first stage whose transitions may still be in the buffer
        for index, stage in enumerate(self.stages):
            if stage.entry.replay == "clear":
                first_kept = index
                continue
            if stage.entry.replay != "relabel":
                continue
            mine = stage.task_config(self.layout)
            for earlier in self.stages[first_kept:index]:
                theirs = earlier.task_config(self.layout)
                differ = [
                    f"{k} ({getattr(theirs, k)!r} there, {getattr(mine, k)!r} here)"
                    for k in STORED_TERM_CONSTANTS
                    if getattr(theirs, k) != getattr(mine, k)
                ]
                if differ:
                    raise ValueError(
                        f"stage {stage.name!r} relabels transitions stored in stage "
                        f"{earlier.name!r}, but their reward constants differ: "
                        f"{', '.join(differ)}. Relabelling changes weights only; set the "
                        "same values in both stages, or use entry.replay: clear"
                    )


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
    data, refused = upgraded(data)
    if refused:
        raise ConfigError(
            f"{source}: options removed in issue 45 (unused by every shipped config; "
            f"docs/experiments.md has their probes) are set: {', '.join(refused)}"
        )
    try:
        return RunConfig.model_validate(data)
    except ValidationError as e:
        lines = []
        for err in e.errors():
            # Union/tagged errors carry the model name in loc; drop names that are not keys.
            loc = tuple(x for x in err["loc"] if not (isinstance(x, str) and x[:1].isupper()))
            where = _location(loc, data)
            message = err["msg"].removeprefix("Value error, ")
            if err["type"] == "extra_forbidden":
                message = "unknown key"
                if len(loc) == 3 and loc[0] == "stages" and loc[2] in MOVED_STAGE_KEYS:
                    message += f"; it is {MOVED_STAGE_KEYS[loc[2]]} now"
            value = err.get("input")
            if loc[-1:] == ("hand_over",) and isinstance(value, str):
                message += f"; write hand_over: {{weights: {value}}}"
            shown = "" if isinstance(value, dict | list) else f" (got {value!r})"
            if err["type"] == "missing":
                lines.append(f"{where}: required key missing")
            elif loc:
                lines.append(f"{where}: {message}{shown}")
            else:  # a check across the config's keys: its message names them
                lines.append(message)
        if len(lines) == 1:  # one line: the file, the key and what is allowed
            raise ConfigError(f"{source}: {lines[0]}") from None
        head = f"{source}: {len(lines)} problems in the config:"
        raise ConfigError("\n  - ".join([head, *lines])) from None


def read_yaml(path: str | Path) -> Any:
    """A config file's YAML, unvalidated; :class:`ConfigError` if missing or not YAML."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{path} is a directory, not a config file")
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        return yaml.safe_load(path.read_text())
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a YAML text file (not UTF-8 text)") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read it: {e.strerror}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> RunConfig:
    """Read and validate a YAML run config; ``overrides`` replace top-level keys (e.g. seed)."""
    data = read_yaml(path)
    if isinstance(data, dict) and overrides:
        data = {**data, **overrides}
    return parse_config(data, str(path))


def dump_config(config: RunConfig) -> str:
    """The resolved config (every default filled in) as YAML."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
