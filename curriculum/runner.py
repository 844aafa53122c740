"""The run loop: stages in order, one agent, periodic evaluation, checkpoints, TensorBoard, and
the hand-over at each stage's end. Entering a stage is in curriculum/stage_entry.py, the
checkpoint payload and resume in curriculum/resume.py, the stage's envs in
curriculum/stage_env.py.

Run directory (DESIGN.md)::

    runs/<name>/config.yaml          the resolved config that ran
    runs/<name>/tb/                  TensorBoard event files
    runs/<name>/checkpoints/latest.pt, <stage>.pt
    runs/<name>/eval/<stage>.json    evaluation when the stage ended (curriculum eval's keys)
    runs/<name>/state.json           where the run is now, readable while it runs
"""

from __future__ import annotations

import copy
import shutil
import signal
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agents.replay import ReplayBuffer
from agents.td3 import TD3
from agents.trainer import Trainer
from curriculum.checkpoint import load_checkpoint, write_json
from curriculum.config import RunConfig, StageConfig, dump_config
from curriculum.evaluate import anchor_laps
from curriculum.resume import RunCheckpoints, RunError
from curriculum.scheduler import Decision, StageScheduler, selection_score
from curriculum.stage_entry import StageEntry
from curriculum.stage_env import build_agent, evaluate_agent, stage_env_fn
from tasks.metrics import EpisodeRecord, compute_metrics
from tasks.rewards import TERM_NAMES

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


DRIVES_KEPT = 4  # evaluation drives remembered (Run._drive_eval_tracks)
# Where a run's wall-clock time goes (Run.time_spent, state.json's time_s), in seconds:
# entering stages (warm starts, relabelling), collecting transitions, gradient steps, and
# evaluations with their checkpoints.
TIME_PARTS = ("entering_stages", "collecting", "learning", "evaluating")


def log_eval_scalars(
    writer: Any, metrics: dict[str, Any], stage: str, step: int, overall: bool = True
) -> None:
    """An evaluation's numeric metrics as ``eval/<key>`` (unless not ``overall``) and
    ``eval_<stage>/<key>`` at env step ``step``: the tags `curriculum report` reads from every
    run directory, peers' too."""
    for key, value in metrics.items():
        if isinstance(value, int | float) and not isinstance(value, bool):
            if overall:
                writer.add_scalar(f"eval/{key}", value, step)
            writer.add_scalar(f"eval_{stage}/{key}", value, step)


class ForcedStop(KeyboardInterrupt):
    """A second stop signal before the run reached a safe point: it stops without saving."""


class Run(StageEntry, RunCheckpoints):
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
        self.dir = Path(run_dir)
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
        self.writer = None
        self.trainer = Trainer(
            self.agent, self.buffer, a, seed=config.seed, mirror_signs=mirror_signs
        )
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
        self.best_score: list[float] | None = None  # selection_score of the stage's best eval
        self.last_score: list[float] | None = None  # the last evaluation's, as _keep_if_best judged
        self.stage_entered = False  # the current stage's entry (mask, replay) has been applied
        self._env_rng_states: list[dict] = []  # training-track RNGs, restored on resume
        self._entry_eval_pending = False  # entry.evaluate, before the stage's first iteration
        self._anchors: dict[tuple[str, int], dict[str, EpisodeRecord]] = {}  # _anchor_laps
        # _drive_eval_tracks: the last few drives, by policy
        self._driven: OrderedDict[tuple, tuple[dict[str, Any], list[EpisodeRecord]]] = OrderedDict()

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
        return self.config.stages[self.stage_index]

    def create(self, overwrite: bool = False) -> None:
        """Make the run directory and write the resolved config; refuse to clobber a run."""
        if self.dir.exists() and any(self.dir.iterdir()):
            if not overwrite:
                raise RunError(
                    f"run directory {self.dir} already exists; pass --overwrite to replace it, "
                    f"--run-dir to choose another, or `curriculum resume {self.dir}`"
                )
            shutil.rmtree(self.dir)
        (self.dir / "checkpoints").mkdir(parents=True)
        (self.dir / "eval").mkdir()
        (self.dir / "config.yaml").write_text(dump_config(self.config))

    # ------------------------------------------------------------------ training
    def train(self) -> str:
        """Train to the end of the last stage; returns the final status."""
        from torch.utils.tensorboard import SummaryWriter  # import cost only when training

        self.writer = SummaryWriter(str(self.dir / "tb"))
        self.trainer.writer = self.writer
        if self.status not in ("new", "running"):
            raise RunError(f"the run in {self.dir} has {self.status}; nothing to train")
        self.status = "running"
        self._started = time.perf_counter() - self.elapsed
        # SIGTERM (a scheduler, `kill`) and Ctrl-C checkpoint and exit, but only between two
        # iterations: raised inside a replay write, they would save half-written slots.
        self._stop_signal: int | None = None
        previous = {s: signal.signal(s, self._defer_stop) for s in STOP_SIGNALS}
        try:
            while self.status == "running":
                # A checkpoint taken inside a stage resumes it as it was; one taken between
                # stages (the next one not yet entered) enters the next stage afresh.
                self._stop_point()
                entering = time.perf_counter()
                self._enter_stage(resumed=self.stage_entered)
                self.time_spent["entering_stages"] += time.perf_counter() - entering
                decision = self._run_stage()
                self._end_stage(decision)
        except ForcedStop:
            self.status = "interrupted"
            self._write_state(error="stopped by a second signal; latest.pt is the last one saved")
            raise
        except KeyboardInterrupt:
            self.status = "interrupted"
            self._save_latest_and_state()
            raise
        except FloatingPointError as e:
            self.status = "failed"
            self._write_state(error=str(e))
            raise RunError(
                f"training stopped: {e}\nThe last good checkpoint, "
                f"{self.dir / 'checkpoints' / 'latest.pt'}, was left as it was."
            ) from None
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
            if self.trainer.envs is not None:
                self.trainer.envs.close()
                self.trainer.envs = None
            self.writer.close()
        return self.status

    def _defer_stop(self, signum: int, frame: Any) -> None:
        """Signal handler: stop at the next safe point; a second signal stops at once."""
        if self._stop_signal is not None:
            raise ForcedStop
        self._stop_signal = signum

    def _stop_point(self) -> None:
        """A safe point: nothing half-written. Stop here if a signal asked for it."""
        if self._stop_signal is not None:
            raise KeyboardInterrupt

    def _run_stage(self) -> Decision:
        stage, every = self.stage, self.config.eval.every_steps
        if self._entry_eval_pending:  # the policy the stage starts from competes for best
            self._entry_eval_pending = False
            # Kept, so the stage's gain can be measured on other tracks than its own.
            self.save(self.dir / "checkpoints" / f"{stage.name}.entry.pt")
            decision = self._checkpointed_evaluation(self.trainer.env_steps - self.stage_start)
            if decision.action != "continue":
                return decision
        while True:
            self._stop_point()
            self._schedule_lr()
            held = self.trainer.env_steps - self.stage_start < stage.entry.freeze_actor_steps
            self.agent.freeze_actor = held  # EntryConfig.freeze_actor_steps
            stats = self.trainer.iteration()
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

    def _schedule_lr(self) -> None:
        """agent.lr_final_fraction: the learning rates fall linearly over the stage's budget.
        A function of the stage's progress alone, so a resumed run needs no extra state
        (torch's LambdaLR counts its own calls, which would have to be checkpointed and
        reset per stage)."""
        final = self.config.learner_settings(self.stage_index).lr_final_fraction
        done = min((self.trainer.env_steps - self.stage_start) / self.stage.max_steps, 1.0)
        self.agent.set_lr_scale(1.0 - (1.0 - final) * done)

    def _checkpointed_evaluation(self, stage_steps: int) -> Decision:
        """Evaluate, write latest.pt and state.json, and keep the stage's best checkpoint."""
        started = time.perf_counter()
        decision, episodes = self._evaluate(stage_steps)
        self.last_score = self._keep_if_best(self.last_eval, episodes)
        missed = not all(c["held"] for c in decision.checks)
        if (
            self.stage.hand_over.average_role == "fallback"
            and missed
            and self.agent.average_moved()
        ):
            self._keep_if_best(*self._evaluate_average(stage_steps), average=True)
        # Counted before the save, so latest.pt and state.json hold it; the save's own
        # seconds go uncounted.
        self.time_spent["evaluating"] += time.perf_counter() - started
        self._save_latest_and_state()
        return decision

    def _keep_if_best(
        self, metrics: dict[str, Any], episodes: list[EpisodeRecord], average: bool = False
    ) -> list[float]:
        """Save the stage's best checkpoint if ``metrics`` (of the actor, or of its moving
        average, over ``episodes``) score above the best so far, confirmed on more tracks
        first with HandOverConfig.confirm_episodes. Returns the score it was judged by."""
        score = selection_score(metrics, self.stage)
        if not self._beats_best(score):
            return score
        if self.stage.hand_over.confirm_episodes:
            metrics = self._confirm(metrics, episodes, average)
            score = selection_score(metrics, self.stage)
            kept = self._beats_best(score)
            verdict = "kept as the stage's best" if kept else "not kept, the best scores higher"
            reason = f"over {metrics['episodes']} tracks: {verdict}"
            self.scheduler.note(metrics, metrics["stage_steps"], "confirmation", reason)
            if not kept:
                return score
        # The stage's best policy so far. It is chosen on the evaluation tracks, so
        # report it on other tracks (`curriculum eval --best --seed ...`). Saved before
        # latest.pt, and best_score with it: a resume from latest.pt knows this best.
        self.best_score = score
        path = self.dir / "checkpoints" / f"{self.stage.name}.best.pt"
        self.save(path, last_eval=metrics, average_as_actor=average)
        return score

    def _beats_best(self, score: list[float]) -> bool:
        return self.best_score is None or score > self.best_score

    def _confirm(
        self, metrics: dict[str, Any], episodes: list[EpisodeRecord], average: bool
    ) -> dict[str, Any]:
        """HandOverConfig.confirm_episodes: the same policy on the next evaluation tracks; the
        metrics over these and ``episodes`` together, logged as ``eval_<stage>_confirmed/<key>``."""
        ev, stage_steps = self.config.eval, metrics["stage_steps"]
        first = ev.seed + ev.episodes
        seeds = list(range(first, first + self.stage.hand_over.confirm_episodes))
        _, more = self._drive_eval_tracks(stage_steps, average, seeds=seeds)
        confirmed = compute_metrics(episodes + more)
        confirmed.update({k: metrics[k] for k in ("stage", "env_steps", "stage_steps")})
        if average:
            confirmed["policy"] = "actor_average"
        step = self.trainer.env_steps
        log_eval_scalars(self.writer, confirmed, f"{self.stage.name}_confirmed", step, False)
        return confirmed

    def _drive_eval_tracks(
        self,
        stage_steps: int,
        average: bool = False,
        record_positions: bool = False,
        seeds: list[int] | None = None,
    ) -> tuple[dict[str, Any], list[EpisodeRecord]]:
        """The agent's evaluation policy (``average``: its actor's moving average) on ``seeds``
        (None: the stage's evaluation tracks): (metrics stamped with the stage and step
        counters, episodes).

        Evaluation is deterministic, so weights already driven on these tracks in this stage
        (a held actor's, evaluation after evaluation) are not driven again: the result is the
        same, and the drive is the costliest part of an evaluation. Kept for the last few
        drives only; a resumed run drives afresh."""
        ev = self.config.eval
        if seeds is None:
            seeds = list(range(ev.seed, ev.seed + ev.episodes))
        evaluated = self.stage.evaluated()
        key = (
            evaluated.model_dump_json(),
            self.agent.policy_digest(average),
            tuple(seeds),
            record_positions,
        )
        if key in self._driven:
            self._driven.move_to_end(key)
            metrics, episodes = self._driven[key]
            metrics = copy.deepcopy(metrics)
        else:
            policy = self.agent.average_act if average else None
            metrics, episodes = evaluate_agent(
                self.agent, evaluated, self.config.layout, seeds, policy, record_positions
            )
            self._driven[key] = (copy.deepcopy(metrics), episodes)
            while len(self._driven) > DRIVES_KEPT:
                self._driven.popitem(last=False)
        metrics.update(
            stage=self.stage.name, env_steps=self.trainer.env_steps, stage_steps=stage_steps
        )
        return metrics, episodes

    def _evaluate_average(self, stage_steps: int) -> tuple[dict[str, Any], list[EpisodeRecord]]:
        """HandOverConfig.average_role fallback: the actor's moving average on the evaluation
        tracks the actor just drove, logged as ``eval_<stage>_average/<key>``; decides nothing.
        (metrics, episodes)."""
        metrics, episodes = self._drive_eval_tracks(stage_steps, average=True)
        metrics["policy"] = "actor_average"
        self.scheduler.note(metrics, stage_steps)
        step = self.trainer.env_steps
        log_eval_scalars(self.writer, metrics, f"{self.stage.name}_average", step, overall=False)
        return metrics, episodes

    def _evaluate(self, stage_steps: int) -> tuple[Decision, list[EpisodeRecord]]:
        ev = self.config.eval
        metrics, episodes = self._drive_eval_tracks(stage_steps, record_positions=ev.plot)
        self.last_eval = metrics
        decision = self.scheduler.observe(metrics, stage_steps)
        step = self.trainer.env_steps
        log_eval_scalars(self.writer, metrics, self.stage.name, step)
        for c in decision.checks:
            if c["value"] is not None:
                self.writer.add_scalar(f"criteria/{c['metric']}/value", c["value"], step)
            self.writer.add_scalar(f"criteria/{c['metric']}/threshold", c["threshold"], step)
            self.writer.add_scalar(f"criteria/{c['metric']}/held", float(c["held"]), step)
        self.writer.add_text("curriculum/decision", f"{decision.action}: {decision.reason}", step)
        if ev.plot:
            self._log_lap_image(episodes[0], step)
        return decision, episodes

    def _log_lap_image(self, episode: EpisodeRecord, step: int) -> None:
        """The first evaluation track's lap by |CTE|; under gas and brake also by speed, and
        the speed profile beside the classical anchors' on the same track."""
        from tasks.plotting import plot_episode

        image = plot_episode(episode, episode.track)
        self.writer.add_image("eval/lap", image, step, dataformats="HWC")
        if self.stage.speed_mode != "acceleration":
            return
        image = plot_episode(episode, episode.track, color_by="speed")
        self.writer.add_image("eval/lap_speed", image, step, dataformats="HWC")
        from tasks.speed_profile import plot_speed_profile

        profiles = {f"TD3, step {step:,}": episode, **self._anchor_laps(episode.seed)}
        title = f"{self.stage.name}: track {episode.seed}"
        image = plot_speed_profile(profiles, episode.track, title=title)
        self.writer.add_image("eval/speed_profile", image, step, dataformats="HWC")

    def _anchor_laps(self, seed: int) -> dict[str, EpisodeRecord]:
        """The lap-time anchors on track ``seed``, driven once per stage (they do not learn)."""
        key = (self.stage.name, seed)
        if key not in self._anchors:
            self._anchors = {key: anchor_laps(self.stage, self.config.layout, seed)}
        return self._anchors[key]

    def _end_stage(self, decision: Decision) -> None:
        stage = self.stage
        self.agent.freeze_actor = False
        best = self.dir / "checkpoints" / f"{stage.name}.best.pt"
        handed_over = "last"
        if stage.hand_over.weights == "best" and best.is_file():
            payload = load_checkpoint(best)
            best_score = selection_score(payload["last_eval"], stage)
            # The last evaluation's score as it was judged (over its confirmation's tracks,
            # with hand_over.confirm_episodes), not over its evaluation tracks alone.
            last_score = self.last_score
            if last_score is None:
                last_score = selection_score(self.last_eval, stage)
            if best_score > last_score:
                # The weights trained last are kept beside it: how the stage ended, for a
                # probe (the stage's checkpoint and latest.pt hold the handed-over ones).
                self.save(self.dir / "checkpoints" / f"{stage.name}.last.pt")
                # The weights are the best evaluation's; the gradient-step counter and the
                # random streams stay the run's own, so the next stage draws fresh noise
                # rather than replaying what was drawn since that evaluation.
                updates = self.agent.num_updates
                streams = {n: getattr(self.agent, n).get_state() for n in TD3._GENERATORS}
                self.agent.load_state_dict(payload["agent"])
                self.agent.num_updates = updates
                for name, state in streams.items():
                    getattr(self.agent, name).set_state(state)
                self.last_eval = payload["last_eval"]
                handed_over = f"best evaluation, stage step {self.last_eval['stage_steps']:,}"
                if self.last_eval.get("policy") == "actor_average":
                    handed_over += " (the actor's moving average)"
                self.writer.add_text(
                    "curriculum/events",
                    f"stage {stage.name} hands over its {handed_over}",
                    self.trainer.env_steps,
                )
        self.agent.adopt_actor_average()  # HandOverConfig.actor_average: what was judged
        self.save(self.dir / "checkpoints" / f"{stage.name}.pt")
        entry = self._entry_and_end()
        # The reason describes the stage's last evaluation (what the criteria saw); the
        # metrics are those of the weights handed over.
        write_json(
            self.dir / "eval" / f"{stage.name}.json",
            {
                **self.last_eval,
                "decision": decision.action,
                "reason": decision.reason,
                "handed_over": handed_over,
                **entry,
            },
        )
        self.writer.add_text(
            "curriculum/events",
            f"stage {stage.name} ended ({decision.action}): {decision.reason}",
            self.trainer.env_steps,
        )
        self.completed.append(
            {
                "stage": stage.name,
                "action": decision.action,
                "reason": decision.reason,
                "handed_over": handed_over,
                "env_steps": self.trainer.env_steps,
                "stage_steps": self.trainer.env_steps - self.stage_start,
            }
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
            self.scheduler = StageScheduler(self.stage)
        self._save_latest_and_state()

    def _entry_and_end(self) -> dict[str, Any]:
        """With entry.evaluate: the entry evaluation's headline metrics beside the handed-
        over weights', and the lap-time gain (1 - end / entry; 0.1 is a lap 10% faster),
        logged to TensorBoard and returned for the stage's eval JSON."""
        stage, history = self.stage, self.scheduler.history
        if not (stage.entry.evaluate and history):
            return {}
        keys = (
            "mean_lap_time_s",
            "median_lap_time_s",
            "avg_cte",
            "off_road_episodes",
            "lap_completion_rate",
            "mean_speed",
        )
        entry = {k: history[0]["metrics"].get(k) for k in keys}
        end = {k: self.last_eval.get(k) for k in keys}
        before, after = entry["mean_lap_time_s"], end["mean_lap_time_s"]
        gain = None if before is None or after is None else 1.0 - after / before
        step = self.trainer.env_steps
        for when, metrics in (("entry", entry), ("end", end)):
            if metrics["mean_lap_time_s"] is not None:
                tag = f"curriculum/{stage.name}/{when}_lap_time_s"
                self.writer.add_scalar(tag, metrics["mean_lap_time_s"], step)
        if gain is not None:
            self.writer.add_text(
                "curriculum/events",
                f"stage {stage.name}: mean lap {before:.2f} s on entry, {after:.2f} s at its "
                f"end ({gain:+.1%} faster)",
                step,
            )
        return {"entry": entry, "end": end, "lap_time_gain": gain}

    # ------------------------------------------------------------------ state
    def progress_info(self) -> dict[str, Any]:
        t = self.trainer
        return {
            "stage": self.stage.name,
            "stage_index": self.stage_index,
            "stages": len(self.config.stages),
            "stage_steps": t.env_steps - self.stage_start,
            "stage_budget": self.stage.max_steps,
            "env_steps": t.env_steps,
            "episodes": t.episodes,
            "gradient_steps": self.agent.num_updates,
            "recent_return": float(np.mean(t.recent_returns)) if t.recent_returns else None,
            "last_eval": self.last_eval,
            "elapsed_s": self.elapsed,
            "time_s": dict(self.time_spent),
        }

    def _save_latest_and_state(self) -> None:
        """latest.pt, then state.json: a kill between the two leaves state.json behind the
        checkpoint a resume starts from, never ahead of it (naming steps it will train again)."""
        if self._started is not None:  # the evaluation just made counts (the run's last, too)
            self.elapsed = time.perf_counter() - self._started
        self.save(self.dir / "checkpoints" / "latest.pt")
        self._write_state()

    def _write_state(self, error: str | None = None) -> None:
        info = self.progress_info()
        if info["last_eval"] is not None:
            info["last_eval"] = {k: v for k, v in info["last_eval"].items() if k != "per_episode"}
        info.update(
            status=self.status,
            run=self.config.name,
            completed_stages=self.completed,
            history=self.scheduler.history,  # every evaluation of the current stage
        )
        if error:
            info["error"] = error
        write_json(self.dir / "state.json", info)
