"""The run loop: stages in order, one agent, periodic evaluation, and the hand-over at each
stage's end (docs/architecture.md, "How it works").

Its collaborators each do one job: :class:`~curriculum.stage_entry.StageEntry` enters a stage,
:class:`~curriculum.stage_eval.StageEvaluator` evaluates it (and calls the run's evaluation hooks),
:class:`~curriculum.selection.WeightSelection` keeps the stage's best weights and says which
to hand over, :class:`~curriculum.resume.RunCheckpoints` saves and restores the checkpoint
payload, :class:`~curriculum.logger.RunLogger` writes TensorBoard, and
:class:`~curriculum.run_dir.RunDir` names the run directory's files and writes state.json.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agents.replay import ReplayBuffer
from agents.td3 import TD3
from agents.trainer import Trainer
from curriculum.checkpoint import load_checkpoint
from curriculum.config import RunConfig, StageConfig, dump_config, parse_config
from curriculum.logger import RunLogger
from curriculum.price import priced_shaping
from curriculum.resume import RunCheckpoints, RunError
from curriculum.run_dir import RunDir, completed_stage, describe_progress
from curriculum.scheduler import Decision, StageScheduler
from curriculum.selection import WeightSelection
from curriculum.stage_entry import StageEntry
from curriculum.stage_env import build_agent, stage_env_fn
from curriculum.stage_eval import StageEvaluator
from curriculum.stop import ForcedStop, StopSignals
from tasks.metrics import lap_gain
from tasks.rewards import TERM_NAMES

__all__ = ["TIME_PARTS", "ForcedStop", "Run", "RunError"]

# Where a run's wall-clock time goes (Run.time_spent, state.json's time_s), in seconds:
# entering stages (warm starts, relabelling), collecting transitions, gradient steps, and
# evaluations with their checkpoints.
TIME_PARTS = ("entering_stages", "collecting", "learning", "evaluating")


GAIN_KEYS = (
    "mean_lap_time_s",
    "median_lap_time_s",
    "laps_completed",
    "episodes",
    "avg_cte",
    "off_road_episodes",
    "lap_completion_rate",
    "mean_speed",
)
"""The headline metrics a stage's eval JSON keeps of its entry and its end (``entry.evaluate``)."""


def lap_time_gain(
    entry: dict[str, Any], end: dict[str, Any]
) -> tuple[dict[str, Any], dict[str, Any], float | None]:
    """(entry, end, gain): GAIN_KEYS of the entry evaluation and of the handed-over weights'
    over the same tracks, the evaluation tracks (a best confirmed on more tracks keeps its
    metrics over them as ``evaluation_tracks``), and the lap-time gain 1 - end / entry mean
    lap (0.1: laps 10% faster). None where either did not complete every lap, or where the
    two were not driven on the same number of tracks."""
    end = end.get("evaluation_tracks", end)
    entry = {k: entry.get(k) for k in GAIN_KEYS}
    end = {k: end.get(k) for k in GAIN_KEYS}
    same = entry["episodes"] == end["episodes"]
    return entry, end, lap_gain(entry, end) if same else None


class Run:
    """One training run in ``run_dir``; :meth:`train` goes until the last stage ends.

    Args:
        config: the validated run config.
        run_dir: where everything is written.
        progress: called after each iteration with a dict of where the run stands.
    """

    def __init__(
        self,
        config: RunConfig,
        run_dir: str | Path,
        progress: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.config = config
        self.paths = RunDir(run_dir)
        self.dir = self.paths.root
        self.progress = progress or (lambda info: None)
        torch.set_num_threads(config.torch_threads)
        probe = stage_env_fn(config.stages[0], config.layout)()
        self.agent = build_agent(config, probe)
        self._check_layouts(probe)
        mirror_signs = probe.unwrapped.mirror_signs
        probe.close()
        a = config.agent
        self.buffer = ReplayBuffer(
            a.buffer_size, self.agent.obs_dim, self.agent.act_dim, len(TERM_NAMES), a.device
        )
        self.trainer = Trainer(
            self.agent, self.buffer, a, seed=config.seed, mirror_signs=mirror_signs
        )
        self.logger = RunLogger(self.paths.tb)
        self.selection = WeightSelection(
            self.paths,
            lambda path, metrics, average: self.save(path, metrics, average),
            self.logger,
            config.eval,
            drive=lambda steps, average, seeds: self.evaluator.drive(steps, average, seeds=seeds)[
                1
            ],
            evaluate_average=lambda steps: self.evaluator.evaluate_average(steps),
            average_moved=lambda: self.agent.average_moved(),
        )
        self.entry = StageEntry(self)
        self.evaluator = StageEvaluator(self)
        # Called with (metrics, decision) after each of the stage's evaluations, as rsl-rl's
        # runner calls its logger: watch a run without changing it.
        self.evaluation_hooks: list[Callable[[dict[str, Any], Decision], None]] = []
        self.checkpoints = RunCheckpoints(self)
        self.stop = StopSignals()
        self.stage_index = 0
        self.stage_start = 0  # env steps when the current stage began
        self.next_eval = config.eval.every_steps  # stage steps of the next evaluation
        self.scheduler = StageScheduler(config.stages[0])
        self.last_eval: dict[str, Any] | None = None
        self.status = "new"
        self.elapsed = 0.0  # wall-clock seconds of training, summed over resumes
        self.time_spent = dict.fromkeys(TIME_PARTS, 0.0)  # elapsed's main parts, TIME_PARTS
        self._started: float | None = None  # perf_counter() less elapsed, while training
        self.completed: list[dict[str, Any]] = []  # stages ended so far, with why
        # A run started at a stage from another run's checkpoint (--from-stage, --init): that
        # checkpoint, its stage, and the env steps and seconds its run took to get there.
        self.started_from: dict[str, Any] | None = None
        self.stage_entered = False  # the current stage's entry (mask, replay) has been applied
        self.resumed_env_rngs: list[dict] = []  # training-track RNGs, restored on resume
        self.entry_eval_pending = False  # entry.evaluate, before the stage's first iteration
        # The decision that ended the current stage (Decision's fields), from the evaluation
        # that took it until the stage's end is written: latest.pt holds it in between, so a
        # resume ends the stage as it ended rather than training it on.
        self.ending: dict[str, Any] | None = None

    # ------------------------------------------------------------------ set-up
    def _check_layouts(self, probe: gym.Env) -> None:
        """Every stage must share one observation and action layout (weights carry over)."""
        for stage in self.config.stages[1:]:
            env = stage_env_fn(stage, self.config.layout)()
            if (env.observation_space.shape, env.action_space.shape) != (
                probe.observation_space.shape,
                probe.action_space.shape,
            ):
                raise RunError(
                    f"stage {stage.name!r} has observation {env.observation_space.shape} and "
                    f"action {env.action_space.shape}, the first stage "
                    f"{probe.observation_space.shape} and {probe.action_space.shape}: every "
                    "stage needs the same layout"
                )
            env.close()

    @property
    def stage(self) -> StageConfig:
        """The current stage, at the speed level it is at (StageConfig.at_level), with the
        budget it has in this run (:meth:`budgeted`, which the scheduler was built with)."""
        return self.scheduler.stage.at_level(self.scheduler.level)

    def budgeted(self, index: int) -> StageConfig:
        """Stage ``index`` with its budget in this run: its own, plus what the stages this run
        ended before it left unused where it ``takes_unused_budget``."""
        stage = self.config.stages[index]
        if not stage.takes_unused_budget:
            return stage
        budgets = {s.name: s.max_steps for s in self.config.stages[:index]}
        unused = sum(
            max(0, budgets[c["stage"]] - c["stage_steps"])
            for c in self.completed
            if c["stage"] in budgets
        )
        return stage.with_extra_budget(unused)

    def create(self, overwrite: bool = False) -> None:
        """Make the run directory and write the resolved config; refuse to clobber a run, and
        with ``overwrite`` to delete a non-empty directory that holds no run (RunDir.holds_a_run:
        ``--run-dir ~ --overwrite`` must not delete a home). RunError, in one line, also where
        the directory cannot be made or written."""
        if self.dir.exists() and any(self.dir.iterdir()):
            if not overwrite:
                raise RunError(
                    f"run directory {self.dir} already exists; pass --overwrite to replace it, "
                    f"--run-dir to choose another, or `curriculum resume {self.dir}`"
                )
            if not self.paths.holds_a_run():
                raise RunError(
                    f"--overwrite deletes only a run directory, and {self.dir} holds no run (no "
                    "config.yaml, state.json or checkpoints/) but other files: pass a new or "
                    "empty --run-dir"
                )
        try:
            if self.dir.exists() and any(self.dir.iterdir()):
                shutil.rmtree(self.dir)
            self.paths.checkpoints.mkdir(parents=True)
            self.paths.evals.mkdir()
            self.paths.config.write_text(dump_config(self.config))
        except OSError as e:
            where = f" ({e.filename})" if e.filename else ""
            raise RunError(
                f"cannot create the run directory {self.dir}: {e.strerror or e}{where}"
            ) from None

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        run_dir: str | Path | None = None,
        config: RunConfig | None = None,
    ) -> Run:
        """Rebuild a run (agent, buffer, counters, scheduler) from a checkpoint; ``run_dir``
        defaults to the run directory holding ``path`` (``<run_dir>/checkpoints/<file>``).
        ``config`` (default: the one the checkpoint holds) builds the run, which then takes
        the checkpoint's state; RunError where that state does not fit it."""
        payload = load_checkpoint(path)
        if config is None:
            config = parse_config(payload["config"], f"{path} (embedded config)")
        run = cls(config, run_dir or Path(path).parent.parent)
        run.checkpoints.restore(payload)
        return run

    def init_from(self, checkpoint: str | Path, stage: str) -> None:
        """Start this new run at ``stage`` from a checkpoint's agent and replay buffer
        (RunCheckpoints.init_from)."""
        self.checkpoints.init_from(checkpoint, stage)

    def save(
        self, path: Path, last_eval: dict[str, Any] | None = None, average_as_actor: bool = False
    ) -> None:
        """Write a checkpoint of the run to ``path`` (RunCheckpoints.save)."""
        self.checkpoints.save(path, last_eval, average_as_actor)

    # ------------------------------------------------------------------ training
    def train(self) -> str:
        """Train to the end of the last stage; returns the final status."""
        if self.status not in ("new", "running"):
            raise RunError(f"the run in {self.dir} has {self.status}; nothing to train")
        self.logger.open()
        self.status = "running"
        self._started = time.perf_counter() - self.elapsed
        # SIGTERM (a scheduler, `kill`) and Ctrl-C checkpoint and exit, but only between two
        # iterations: raised inside a replay write, they would save half-written slots.
        with self.stop:
            try:
                while self.status == "running":
                    # A checkpoint taken inside a stage resumes it as it was; one taken between
                    # stages (the next one not yet entered) enters the next stage afresh.
                    self.stop.check()
                    if self.ending is not None:  # resumed between a stage's end and its writes
                        self._end_stage(Decision(**self.ending))
                        continue
                    entering = time.perf_counter()
                    self.entry.enter(resumed=self.stage_entered)
                    self._apply_price()  # a resumed stage's price, from its history
                    self.time_spent["entering_stages"] += time.perf_counter() - entering
                    decision = self._run_stage()
                    self._end_stage(decision)
            except ForcedStop:
                self.status = "interrupted"
                self._write_state(
                    error="stopped by a second signal; latest.pt is the last one saved"
                )
                raise
            except KeyboardInterrupt:
                self.status = "interrupted"
                try:
                    self._save_latest_and_state()
                except OSError as e:  # the save on the way out failed (a full disk): one line
                    message = "interrupted, and saving failed: " + self._write_failed(e)
                    with contextlib.suppress(OSError):
                        self._write_state(error=message)
                    raise RunError(message) from None
                raise
            except FloatingPointError as e:
                self.status = "failed"
                self._write_state(error=str(e))
                raise RunError(
                    f"training stopped: {e}\nThe last good checkpoint, "
                    f"{self.paths.latest}, was left as it was."
                ) from None
            except OSError as e:  # a full disk, mostly: say so, not a traceback through torch
                self.status = "failed"
                message = self._write_failed(e)
                with contextlib.suppress(OSError):  # the disk may hold no state.json either
                    self._write_state(error=message)
                raise RunError(message) from None
            finally:
                if self.trainer.envs is not None:
                    self.trainer.envs.close()
                    self.trainer.envs = None
                self.logger.close()
        return self.status

    def _run_stage(self) -> Decision:
        stage, every = self.stage, self.config.eval.every_steps
        if self.entry_eval_pending:  # the policy the stage starts from competes for best
            self.entry_eval_pending = False
            # Kept, so the stage's gain can be measured on other tracks than its own.
            self.save(self.paths.checkpoint(stage.name, "entry"))
            decision = self._checkpointed_evaluation(self.trainer.env_steps - self.stage_start)
            if decision.action != "continue":
                return decision
        while True:
            self.stop.check()
            self.schedule_lr()
            held = self.trainer.env_steps - self.stage_start < stage.entry.freeze_actor_steps
            self.agent.freeze_actor = held  # EntryConfig.freeze_actor_steps
            stats = self.trainer.iteration()
            self.logger.scalars(self.trainer.take_scalars())
            self.time_spent["collecting"] += stats["collect_s"]
            self.time_spent["learning"] += stats["learn_s"]
            stage_steps = self.trainer.env_steps - self.stage_start
            self.elapsed = time.perf_counter() - self._started
            self.progress(self.progress_info())
            if stage_steps >= self.next_eval or stage_steps >= stage.max_steps:
                self.next_eval = (stage_steps // every + 1) * every
                decision = self._checkpointed_evaluation(stage_steps)
                if decision.action != "continue":
                    return decision

    def schedule_lr(self) -> None:
        """agent.lr_final_fraction: the learning rates fall linearly over the stage's budget.
        A function of the stage's progress alone, so a resumed run needs no extra state
        (torch's LambdaLR counts its own calls, which would have to be checkpointed and
        reset per stage)."""
        final = self.config.learner_settings(self.stage_index).lr_final_fraction
        done = min((self.trainer.env_steps - self.stage_start) / self.stage.max_steps, 1.0)
        self.agent.set_lr_scale(1.0 - (1.0 - final) * done)

    # ------------------------------------------------------------------ evaluation
    def _checkpointed_evaluation(self, stage_steps: int) -> Decision:
        """Evaluate, let the selection judge it (best checkpoint, confirmation, the moving
        average), and write latest.pt and state.json."""
        started = time.perf_counter()
        self.last_eval, decision, episodes = self.evaluator.evaluate(stage_steps)
        self.selection.judge(self.stage, self.scheduler, self.last_eval, episodes, decision)
        # Counted before the save, so latest.pt and state.json hold it; the save's own
        # seconds go uncounted.
        self.time_spent["evaluating"] += time.perf_counter() - started
        if decision.level_up:
            self._advance_level()
        self._apply_price()
        self.ending = None if decision.action == "continue" else dataclasses.asdict(decision)
        self._save_latest_and_state()
        return decision

    def _apply_price(self) -> None:
        """StageConfig.price: the critics' shaping with the price the stage's evaluations so
        far set (curriculum.price), logged as ``curriculum/price``."""
        price = self.stage.price
        if price is None:
            return
        settings = self.config.learner_settings(self.stage_index)
        shaping, weight = priced_shaping(price, settings.reward_shaping, self.scheduler.history)
        self.trainer.set_reward_shaping(shaping)
        self.logger.scalars([("curriculum/price", weight, self.trainer.env_steps)])

    def _advance_level(self) -> None:
        """Up one speed level (StageConfig.speed_levels): training envs at its speeds, and a
        best checkpoint from its evaluations alone."""
        self.scheduler.advance_level()
        self.selection.reset()
        self.entry.build_envs()
        step, level = self.trainer.env_steps, self.scheduler.level
        self.logger.scalars([("curriculum/speed_level", level, step)])
        speeds = self.stage.task["speed_range"]
        self.logger.event(
            f"stage {self.stage.name} moves up to speed level {level + 1} of "
            f"{self.scheduler.levels}: speed_range {list(speeds)}",
            step,
        )

    # ------------------------------------------------------------------ a stage's end
    def _end_stage(self, decision: Decision) -> None:
        stage = self.stage
        self.agent.freeze_actor = False
        handed_over = "last"
        best = self.selection.best_to_hand_over(stage, self.last_eval)
        if best is not None:
            # The weights trained last are kept beside it: how the stage ended, for a probe
            # (the stage's checkpoint and latest.pt hold the handed-over ones).
            self.save(self.paths.checkpoint(stage.name, "last"))
            self._adopt_weights(best["agent"])
            self.last_eval = best["last_eval"]
            handed_over = WeightSelection.handed_over(self.last_eval)
            self.logger.event(
                f"stage {stage.name} hands over its {handed_over}", self.trainer.env_steps
            )
        self.agent.adopt_actor_average()  # HandOverConfig.actor_average: what was judged
        self.save(self.paths.checkpoint(stage.name))
        entry = self._entry_and_end()
        # The reason describes the stage's last evaluation (what the criteria saw); the
        # metrics are those of the weights handed over.
        self.paths.write_eval(
            stage.name,
            {
                **self.last_eval,
                "decision": decision.action,
                "reason": decision.reason,
                "handed_over": handed_over,
                **entry,
            },
        )
        self.logger.event(
            f"stage {stage.name} ended ({decision.action}): {decision.reason}",
            self.trainer.env_steps,
        )
        self.completed.append(
            completed_stage(
                stage.name,
                decision.action,
                decision.reason,
                handed_over,
                self.trainer.env_steps,
                self.trainer.env_steps - self.stage_start,
                self._elapsed_now(),
            )
        )
        if decision.action == "stop":
            self.status = "stopped"
        elif self.stage_index == len(self.config.stages) - 1:
            self.status = "finished"
        else:
            self.stage_index += 1
            self.stage_entered = False
            self.stage_start = self.trainer.env_steps
            self.next_eval = self.config.eval.every_steps
            self.scheduler = StageScheduler(self.budgeted(self.stage_index))
        self.ending = None  # the stage's end is written: latest.pt moves on
        self._save_latest_and_state()

    def _adopt_weights(self, state: dict[str, Any]) -> None:
        """The agent's weights from ``state`` (a checkpoint's ``agent``). The gradient-step
        counter and the random streams stay the run's own, so the next stage draws fresh
        noise rather than replaying what was drawn since that evaluation."""
        updates = self.agent.num_updates
        streams = {n: getattr(self.agent, n).get_state() for n in TD3._GENERATORS}
        self.agent.load_state_dict(state)
        self.agent.num_updates = updates
        for name, stream in streams.items():
            getattr(self.agent, name).set_state(stream)

    def _entry_and_end(self) -> dict[str, Any]:
        """With entry.evaluate: the entry evaluation's headline metrics beside the handed-
        over weights' on the same tracks, and the lap-time gain (:func:`lap_time_gain`),
        logged to TensorBoard and returned for the stage's eval JSON."""
        stage, history = self.stage, self.scheduler.history
        if not (stage.entry.evaluate and history):
            return {}
        entry, end, gain = lap_time_gain(history[0]["metrics"], self.last_eval)
        before, after = entry["mean_lap_time_s"], end["mean_lap_time_s"]
        step = self.trainer.env_steps
        for when, metrics in (("entry", entry), ("end", end)):
            if metrics["mean_lap_time_s"] is not None:
                self.logger.lap_time(stage.name, when, metrics["mean_lap_time_s"], step)
        if gain is not None:
            self.logger.event(
                f"stage {stage.name}: mean lap {before:.2f} s on entry, {after:.2f} s at its "
                f"end ({gain:+.1%} faster)",
                step,
            )
        return {"entry": entry, "end": end, "lap_time_gain": gain}

    # ------------------------------------------------------------------ state
    def progress_info(self) -> dict[str, Any]:
        """Where the run stands (state.json's and the progress display's keys)."""
        t = self.trainer
        return describe_progress(
            self.stage,
            self.stage_index,
            len(self.config.stages),
            stage_steps=t.env_steps - self.stage_start,
            env_steps=t.env_steps,
            episodes=t.episodes,
            gradient_steps=self.agent.num_updates,
            recent_return=float(np.mean(t.recent_returns)) if t.recent_returns else None,
            last_eval=self.last_eval,
            elapsed=self.elapsed,
            time_s=dict(self.time_spent),
        )

    def _elapsed_now(self) -> float:
        """Wall-clock seconds of training so far, summed over resumes."""
        return self.elapsed if self._started is None else time.perf_counter() - self._started

    def _save_latest_and_state(self) -> None:
        """latest.pt, then state.json: a kill between the two leaves state.json behind the
        checkpoint a resume starts from, never ahead of it (naming steps it will train again)."""
        self.elapsed = self._elapsed_now()  # the evaluation just made counts (the run's last, too)
        self.save(self.paths.latest)
        self.selection.commit()  # the best candidate latest.pt records becomes <stage>.best.pt
        self._write_state()

    def _write_failed(self, error: OSError) -> str:
        """What a failed write says: the error, the file and the checkpoint a resume takes."""
        what = "disk full (ENOSPC)" if error.errno == errno.ENOSPC else (error.strerror or error)
        where = f" writing {error.filename}" if error.filename else ""
        latest = self.paths.latest
        last = f"is {latest}" if latest.is_file() else "none: nothing was saved yet"
        return (
            f"{what}{where}; the last complete checkpoint {last} (`curriculum resume "
            f"{self.dir}` continues from it once the disk has room)"
        )

    def _write_state(self, error: str | None = None) -> None:
        self.paths.write_state(
            self.progress_info(),
            self.status,
            self.config.name,
            self.completed,
            self.scheduler.history,  # every evaluation of the current stage
            error,
            **({} if self.started_from is None else {"started_from": self.started_from}),
        )
