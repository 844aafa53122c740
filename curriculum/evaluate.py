"""What ``curriculum eval`` evaluates: a run's stage checkpoint or the classical controller."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from curriculum.checkpoint import load_checkpoint, write_json
from curriculum.config import LayoutConfig, RunConfig, StageConfig, load_config, parse_config
from curriculum.exported import export_sidecar, open_export
from curriculum.run_dir import RunDir
from curriculum.stage_env import build_agent, evaluate_policy, stage_env_fn
from tasks.evaluation import TEST_SEED, Policy, evaluate, make_env
from tasks.metrics import EpisodeRecord

if TYPE_CHECKING:
    from agents.classical import NearLimitRacing, SpeedPlanFn
    from agents.td3 import TD3


def _scored_under(stage: StageConfig, segment_rule: str | None) -> StageConfig:
    """``stage`` with its task's segment rule replaced (None: unchanged)."""
    if segment_rule is None or segment_rule == stage.task_config().segment_rule:
        return stage
    return stage.model_copy(update={"task": {**stage.task, "segment_rule": segment_rule}})


def held_out_tracks(episodes: int, first: int = TEST_SEED) -> list[int]:
    """``episodes`` held-out test tracks from ``first`` (TEST_SEED..): what final_test drives."""
    return list(range(first, first + episodes))


def final_test_name(kind: str, first: int = TEST_SEED) -> str:
    """The JSON a run keeps its ``kind`` ("final" or "entry") test in: ``final_test.json`` on
    the tracks from TEST_SEED, ``final_test_<first>.json`` on another set."""
    return f"{kind}_test.json" if first == TEST_SEED else f"{kind}_test_{first}.json"


CONTROLLERS = ("pid", "constant_speed", "curvature_planner", "near_limit")
"""``curriculum eval --controller`` names: PID steering at the task's own speeds, the two
lap-time anchors of agents/classical.py (TUNED_SPEED_PLANS) driving gas and brake, and the
near-limit racing anchor (TUNED_NEAR_LIMIT), which drives every action itself."""


def tuned_constants(controller: str) -> SpeedPlanFn | NearLimitRacing | None:
    """The tuned speed plan or racing parameters ``controller`` drives with (None: pid, whose
    gains depend on the speed mode); their repr names them in labels and report caches."""
    from agents.classical import TUNED_NEAR_LIMIT, TUNED_SPEED_PLANS

    return TUNED_NEAR_LIMIT if controller == "near_limit" else TUNED_SPEED_PLANS.get(controller)


def classical_driver(
    stage: StageConfig,
    layout: LayoutConfig | None,
    controller: str,
    plan: SpeedPlanFn | NearLimitRacing | None = None,
) -> tuple[Policy, Callable[[], gym.Env], str]:
    """(policy, env factory, label) of a classical controller on ``stage``'s task.

    Under gas/brake physics the PID only steers and the speed-tracking controller drives gas
    and brake, as in a masked_acceleration stage: along the task's target speeds (pid), or
    along a speed plan of each track (the lap-time anchors). The near-limit anchor drives
    steering, gas and brake from the car's own state (tasks.driver.DriverWrapper), so its
    policy is idle. ``plan`` replaces the tuned plan or racing parameters, for tuning. Call
    ``policy.reset``, where it has one, before each evaluation."""
    from agents.classical import PIDSteering, steering_gains
    from tasks.driver import idle_policy

    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; known: {list(CONTROLLERS)}")
    plan = plan or tuned_constants(controller)
    if plan is not None and stage.speed_mode != "acceleration":
        raise ValueError(
            f"controller {controller} drives gas and brake; stage {stage.name!r} is "
            f"{stage.kind}, at a forced wheel speed (pick an acceleration stage)"
        )
    label = f"{controller} controller" + ("" if plan is None else f" {plan}")
    if controller == "near_limit":
        # Nothing masked and no speed commands: the driver sets all three actions.
        task = stage.task_config(layout)
        env_fn = functools.partial(
            make_env, task, max_episode_steps=stage.max_episode_steps, driver=plan
        )
        return idle_policy, env_fn, label
    driven = stage
    if stage.speed_mode == "acceleration":
        # The controller drives the pedals itself, never speed commands.
        driven = stage.model_copy(update={"kind": "masked_acceleration", "speed_command": None})
    env_fn = stage_env_fn(driven, layout, speed_plan=plan)
    env = env_fn()
    act_dim = env.action_space.shape[0]
    env.close()
    pid = PIDSteering(**steering_gains(stage.speed_mode), act_dim=act_dim)
    return pid, env_fn, label


def anchor_laps(stage: StageConfig, layout: LayoutConfig | None, seed: int) -> dict:
    """The lap-time anchors' episodes on track ``seed`` under ``stage``'s task, the near-limit
    one included, positions recorded: {controller name: EpisodeRecord}."""
    from agents.classical import TUNED_SPEED_PLANS

    laps = {}
    for name in (*TUNED_SPEED_PLANS, "near_limit"):
        policy, env_fn, _ = classical_driver(stage, layout, name)
        if hasattr(policy, "reset"):
            policy.reset(1)
        laps[name] = evaluate(policy, [seed], env_fn, record_positions=True)[0]
    return laps


class _RunCheckpoints:
    """A run directory's config and checkpoints for :meth:`EvalTarget.open`: each checkpoint
    loaded once. The config is config.yaml's where it can be read (only to find the stages:
    the policy is evaluated on its checkpoint's config), else latest.pt's."""

    def __init__(self, paths: RunDir) -> None:
        self.paths = paths
        self._loaded: dict[Path, dict[str, Any]] = {}
        self._yaml: RunConfig | None = None
        if paths.config.is_file():
            self._yaml = load_config(paths.config)

    def load(self, path: Path) -> dict[str, Any]:
        if path not in self._loaded:
            self._loaded[path] = load_checkpoint(path)
        return self._loaded[path]

    def config(self) -> RunConfig:
        if self._yaml is not None:
            return self._yaml
        latest = self.paths.latest
        if not latest.is_file():
            raise FileNotFoundError(
                f"{self.paths.root}: neither {self.paths.config.name} nor {latest} to evaluate"
            )
        return parse_config(self.load(latest)["config"], f"{latest} (embedded config)")

    def differs(self, stored: RunConfig, checkpoint: Path) -> list[str]:
        """One warning line where config.yaml differs from the config ``checkpoint`` stored;
        [] where it agrees or is missing."""
        from curriculum.config_diff import config_diff

        if self._yaml is None or self._yaml == stored:
            return []
        keys = [
            k
            for k, _, _ in config_diff(
                stored.model_dump(mode="json"), self._yaml.model_dump(mode="json")
            )
        ]
        shown = ", ".join(keys[:5]) + (f" and {len(keys) - 5} more" if len(keys) > 5 else "")
        return [
            f"{self.paths.config} differs from the config {checkpoint.name} stored ({shown}): "
            "evaluated on the checkpoint's, the one the stage trained on"
        ]


def _read_target(
    target: Path, controller: str | None
) -> tuple[RunConfig, dict | None, _RunCheckpoints | None]:
    """The run config of a run directory, a checkpoint or (with ``controller``) a config file;
    the checkpoint's payload where ``target`` is one; the run directory's checkpoints (each
    loaded once) where it is one."""
    if target.is_dir():  # config.yaml's stages (only to find the stage), else latest.pt's
        run = _RunCheckpoints(RunDir(target))
        return run.config(), None, run
    if target.suffix == ".pt":
        payload = load_checkpoint(target)
        return parse_config(payload["config"], f"{target} (embedded config)"), payload, None
    if target.suffix in (".yaml", ".yml"):
        if controller is None:
            raise ValueError(f"{target} is a config: evaluate a run dir or pass --controller")
        return load_config(target), None, None
    raise ValueError(f"{target}: expected a run directory, a .pt checkpoint or a .yaml")


def _stage_named(config: RunConfig, stage: str | None, target: Path) -> StageConfig:
    """The stage called ``stage`` (None: the last one); ValueError naming the stages."""
    names = [s.name for s in config.stages]
    if stage is not None and stage not in names:
        raise ValueError(f"no stage {stage!r} in {target}; stages: {names}")
    return config.stages[names.index(stage)] if stage else config.stages[-1]


@dataclass
class Checkpoint:
    """A learned policy's checkpoint with its run config and the stage it trained in (its
    ``task``, without the ``eval_task`` its evaluations add)."""

    config: RunConfig
    stage: StageConfig
    path: Path
    payload: dict[str, Any]
    notes: list[str] = field(default_factory=list)
    """One line where the run's config.yaml differs from the config the checkpoint stored."""

    def agent(self) -> TD3:
        """The checkpoint's TD3, its weights loaded."""
        env = stage_env_fn(self.stage, self.config.layout)()
        agent = build_agent(self.config, env)
        env.close()
        agent.load_state_dict(self.payload["agent"])
        return agent


def _chosen_checkpoint(
    target: Path,
    config: RunConfig,
    payload: dict | None,
    run: _RunCheckpoints | None,
    stage: str | None,
    best: bool,
) -> Checkpoint:
    """:meth:`EvalTarget.open`'s choice of checkpoint in a run directory (``run``, from
    :func:`_read_target`), or the checkpoint file ``target`` (its ``payload``). The policy is
    judged on the config its checkpoint stored, not on the editable config.yaml, which only
    names the stages."""
    chosen = _stage_named(config, stage, target)
    if run is None:
        names = [s.name for s in config.stages]
        if stage is None:
            chosen = config.stages[names.index(payload["stage_name"])]
        return Checkpoint(config, chosen, target, payload)
    paths = run.paths
    if best:
        path = paths.checkpoint(chosen.name, "best")
    else:
        path = paths.checkpoint(chosen.name)
        if not path.is_file():  # the stage has not ended: latest.pt, if it is in that stage
            latest = paths.latest
            if stage is not None and stage != run.load(latest)["stage_name"]:
                raise FileNotFoundError(f"stage {stage!r} has not ended yet: no {path}")
            path = latest
    payload = run.load(path)
    stored = parse_config(payload["config"], f"{path} (embedded config)")
    names = [s.name for s in stored.stages]
    name = payload["stage_name"] if path == paths.latest else chosen.name
    if name not in names:
        raise ValueError(f"no stage {name!r} in {path}'s config; stages: {names}")
    return Checkpoint(
        stored, stored.stages[names.index(name)], path, payload, run.differs(stored, path)
    )


def open_checkpoint(target: str | Path, stage: str | None = None, best: bool = False) -> Checkpoint:
    """The checkpoint :meth:`EvalTarget.open` evaluates for a run directory or a checkpoint
    file (``curriculum export`` exports it). FileNotFoundError or ValueError, in one line, where
    there is none: no such stage, a peer's run, a config file."""
    target = Path(target)
    if not target.exists():
        raise FileNotFoundError(f"nothing at {target}")
    if target.is_dir() and RunDir(target).peer_info.is_file():
        raise ValueError(f"{target} is a peer library's run; only this project's TD3 runs export")
    config, payload, run = _read_target(target, None)
    return _chosen_checkpoint(target, config, payload, run, stage, best)


@dataclass
class EvalTarget:
    """A policy with the run config and stage whose task it is evaluated on."""

    config: RunConfig
    stage: StageConfig
    policy: Policy
    label: str
    env_fn: Callable[[], gym.Env]
    reset: Any = None  # called before each evaluation (stateful controllers)
    notes: list[str] = field(default_factory=list)
    """Warnings for the user, one line each (a run's config.yaml that differs from the
    config its checkpoint stored)."""
    legend: str | None = None
    """A short name for plot legends (a checkpoint's path is too long there); None: label."""

    @classmethod
    def open(
        cls,
        target: str | Path,
        stage: str | None = None,
        controller: str | None = None,
        best: bool = False,
        segment_rule: str | None = None,
    ) -> EvalTarget:
        """Resolve a run directory, a checkpoint file or (with ``controller``) a config file.

        For a run directory the stage's checkpoint ``checkpoints/<stage>.pt`` is used, the last
        stage's by default, falling back to ``latest.pt`` while that stage has not ended;
        ``best`` takes the stage's best evaluation instead, ``checkpoints/<stage>.best.pt``.
        ``segment_rule`` scores the policy under that ``TaskConfig.segment_rule`` instead of
        the one its stage trained on. A peer's run directory (with peer.json) gives the
        policy its stage handed over, or its best (:meth:`peer`); an exported policy's
        directory or file (``curriculum export``) that policy (:meth:`exported`).
        """
        target = Path(target)
        if not target.exists():
            raise FileNotFoundError(f"nothing to evaluate at {target}")
        paths = RunDir(target)
        if target.is_dir() and controller is None and paths.peer_info.is_file():
            return cls.peer(target, stage, best, segment_rule)
        if controller is None and export_sidecar(target) is not None:
            return cls.exported(target, stage, best, segment_rule)
        config, payload, run = _read_target(target, controller)
        chosen = _stage_named(config, stage, target)
        if controller is not None:
            return cls._classical(
                config, _scored_under(chosen.evaluated(), segment_rule), controller
            )
        checkpoint = _chosen_checkpoint(target, config, payload, run, stage, best)
        # With the stage's eval_task, as its evaluations ran.
        evaluated = checkpoint.stage.evaluated()
        scored = _scored_under(evaluated, segment_rule)
        label = str(checkpoint.path)
        label += "" if scored is evaluated else f" (segment_rule {segment_rule})"
        learned = cls._learned(checkpoint.config, scored, checkpoint.agent(), label)
        learned.notes = checkpoint.notes
        learned.legend = f"learned: {checkpoint.config.name}, seed {checkpoint.config.seed}"
        return learned

    @classmethod
    def peer(
        cls,
        run_dir: str | Path,
        stage: str | None = None,
        best: bool = False,
        segment_rule: str | None = None,
    ) -> EvalTarget:
        """A peer run's policy (a peer library's: SB3, rsl-rl): the one its stage handed
        over (``checkpoints/<stage>.pt``), or while the run has not finished, or with
        ``best``, its best evaluation's (``<stage>.best.pt``)."""
        from agents.peers import PeerError, load_policy

        paths = RunDir(run_dir)
        config = load_config(paths.config)
        chosen = config.stages[0]
        if stage is not None and stage != chosen.name:
            raise ValueError(f"no stage {stage!r} in {paths.root}; stages: {[chosen.name]}")
        path = paths.checkpoint(chosen.name)
        if best or not path.is_file():
            path = paths.checkpoint(chosen.name, "best")
        if not path.is_file():
            raise FileNotFoundError(f"{paths.root}: no evaluation saved yet, so no policy ({path})")
        payload = load_checkpoint(path)
        try:
            policy = load_policy(payload["policy"])
        except PeerError as e:
            raise ValueError(str(e)) from None
        evaluated = chosen.evaluated()
        scored = _scored_under(evaluated, segment_rule)
        peer = json.loads(paths.peer_info.read_text())
        label = f"{path} ({peer['algo']}, {peer['library']})"
        if scored is not evaluated:
            label += f" (segment_rule {segment_rule})"
        env_fn = stage_env_fn(scored, config.layout)
        return cls(config, scored, policy, f"{label} [{scored.name}]", env_fn)

    @classmethod
    def exported(
        cls,
        target: str | Path,
        stage: str | None = None,
        best: bool = False,
        segment_rule: str | None = None,
    ) -> EvalTarget:
        """A policy ``curriculum export`` wrote (its directory, or its ONNX or TorchScript
        file), driven through the stage's own env wrappers (masked pedals, speed commands), so
        it is scored as its checkpoint was."""
        exported = open_export(target)
        config = exported.config
        chosen = _stage_named(config, exported.stage, exported.path)
        if stage is not None and stage != chosen.name:
            raise ValueError(f"{exported.path} holds stage {chosen.name!r}'s policy, not {stage!r}")
        if best:
            raise ValueError(f"{exported.path} is one exported policy: --best picks a run's")
        evaluated = chosen.evaluated()
        scored = _scored_under(evaluated, segment_rule)
        label = f"{exported.path} ({exported.format})"
        label += "" if scored is evaluated else f" (segment_rule {segment_rule})"
        env_fn = stage_env_fn(scored, config.layout)
        return cls(config, scored, exported.policy, f"{label} [{scored.name}]", env_fn)

    @classmethod
    def _learned(cls, config: RunConfig, stage: StageConfig, agent: TD3, label: str):
        env_fn = stage_env_fn(stage, config.layout)
        return cls(config, stage, agent.evaluate_act, f"{label} [{stage.name}]", env_fn)

    @classmethod
    def _classical(cls, config: RunConfig, stage: StageConfig, controller: str):
        policy, env_fn, label = classical_driver(stage, config.layout, controller)
        reset = getattr(policy, "reset", None)
        return cls(config, stage, policy, f"{label} [{stage.name}]", env_fn, reset=reset)

    def evaluate(
        self, seeds: list[int], record_positions: bool = False
    ) -> tuple[dict[str, Any], list[EpisodeRecord]]:
        if self.reset is not None:
            self.reset(len(seeds))
        return evaluate_policy(self.policy, seeds, self.env_fn, record_positions)

    def plot(self, episodes: list[EpisodeRecord], path: str | Path, color_by: str = "cte") -> None:
        from tasks.plotting import plot_episodes

        plot_episodes(episodes, [e.track for e in episodes], path, color_by=color_by)

    def plot_speed_profile(self, episode: EpisodeRecord, path: str | Path) -> None:
        """``episode``'s speed profile beside the lap-time anchors' on its track."""
        from tasks.speed_profile import plot_speed_profile

        if self.stage.speed_mode != "acceleration":
            raise ValueError(
                f"a speed profile compares gas/brake driving; stage {self.stage.name!r} is "
                f"{self.stage.kind}, at a forced wheel speed"
            )
        anchors = anchor_laps(self.stage, self.config.layout, episode.seed)
        profiles = {self.legend or self.label: episode, **anchors}
        title = f"{self.stage.name}: track {episode.seed}"
        plot_speed_profile(profiles, episode.track, path, title=title)


def saved_final_test(
    run_dir: str | Path, seeds: list[int] | None = None, first: int = TEST_SEED
) -> dict[str, Any] | None:
    """``run_dir/final_test.json`` (``final_test_name``: the set from ``first``) while it still
    describes the final policy: newer than every checkpoint and on the tracks ``seeds`` (None:
    any consecutive tracks from ``first``). None where it is missing, stale, unreadable or on
    other tracks."""
    out = Path(run_dir) / final_test_name("final", first)
    if not out.is_file():
        return None
    checkpoints = RunDir(run_dir).checkpoints.glob("*")
    if out.stat().st_mtime < max((p.stat().st_mtime for p in checkpoints), default=0.0):
        return None
    try:
        saved = json.loads(out.read_text())
    except ValueError:
        return None
    tracks = saved.get("seeds") or []
    if seeds is None:
        seeds = held_out_tracks(len(tracks), first) if tracks else [first]
    return saved if tracks == seeds else None


def final_test(
    run_dir: str | Path, episodes: int | None = None, first: int = TEST_SEED
) -> dict[str, Any]:
    """The run's final policy on the held-out test tracks from ``first`` (TEST_SEED..),
    written to ``run_dir/final_test.json`` (``final_test_name``) and returned (metrics,
    ``source`` and ``seeds``).

    ``episodes`` defaults to the run's ``eval.episodes``. The JSON is reused while
    :func:`saved_final_test` accepts it for those tracks."""
    run_dir = Path(run_dir)
    if episodes is None:
        episodes = _RunCheckpoints(RunDir(run_dir)).config().eval.episodes
    seeds = held_out_tracks(episodes, first)
    saved = saved_final_test(run_dir, seeds, first)
    if saved is not None:
        return saved
    target = EvalTarget.open(run_dir)  # loads the policy only when it must drive
    metrics, _ = target.evaluate(seeds)
    result = {**metrics, "source": target.label, "seeds": seeds}
    write_json(run_dir / final_test_name("final", first), result)
    return result
