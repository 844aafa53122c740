"""``curriculum peer``: a peer library's algorithm (agents/peers.py) trained on the task of a
single-stage config, in a run directory like a curriculum run's (curriculum/run_dir.py), so
sweeps, `curriculum eval` and reports treat it as one.

Run directory::

    config.yaml                 the resolved config (its agent section is Run's, unused here)
    peer.json                   {"algo", "library", "settings"}: every non-default setting
    tb/                         eval/<metric> and eval_<stage>/<metric> at the env step
    state.json                  where the run is, written at every evaluation
    checkpoints/latest.pt       everything to resume (model, replay buffer, RNGs, counters)
    checkpoints/<stage>.best.pt the best evaluation's policy (curriculum/selection.py)
    checkpoints/<stage>.pt      the policy handed over at the end (``hand_over``)
    eval/<stage>.json           the handed-over policy's evaluation

Shared with the curriculum's runs: the stage's training tracks (fresh per episode,
TrainingTracks seeded from (seed, 0, k)), its budget ``max_steps``, evaluation every
``eval.every_steps`` env steps on the tracks from ``eval.seed``, the choice of weights
(WeightSelection, without confirmations or moving averages), the stop signals, state.json and
TensorBoard. Unlike a curriculum run, a peer runs the whole budget: the stage's criteria only
rank evaluations (as they do for ``hand_over.weights: best``).
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from agents.peers import PEER_ALGOS, Peer, PeerError, build_peer, check_algo
from agents.peers import library_version as _library_version
from agents.peers import peer_settings as _peer_settings
from curriculum.checkpoint import write_json
from curriculum.config import ConfigError, RunConfig, dump_config, load_config
from curriculum.logger import RunLogger
from curriculum.run_dir import RunDir, completed_stage, describe_progress, without_episodes
from curriculum.selection import WeightSelection
from curriculum.stage_env import evaluate_policy, stage_env_fn, training_env
from curriculum.stop import StopSignals
from tasks.evaluation import Policy

__all__ = ["PEER_ALGOS", "PeerError", "train_peer"]


def _check_single_stage(config: RunConfig) -> None:
    if len(config.stages) != 1:
        names = [s.name for s in config.stages]
        raise PeerError(
            f"config {config.name!r} has {len(config.stages)} stages ({', '.join(names)}); a peer "
            "trains on one stage's task: pick a single-stage config such as "
            "configs/fixed_speed.yaml or configs/sampled_speed.yaml"
        )


def _peer_training_env(config: RunConfig, k: int):
    """Training env ``k``: Run's first stage's env k (the same training-track seeds)."""
    return training_env(config.stages[0], config.layout, (config.seed, 0, k))


def train_peer(
    algo: str,
    config: RunConfig,
    run_dir: str | Path,
    progress: Callable[[dict[str, Any]], None] | None = None,
    *,
    overrides: dict[str, Any] | None = None,
) -> str:
    """Train peer ``algo`` on ``config``'s one stage in ``run_dir``; returns the status
    ("finished", or "interrupted" after SIGTERM/SIGINT, with a checkpoint to resume from).

    Resumes from ``run_dir/checkpoints/latest.pt`` if there is one (of the same algorithm,
    settings and config; a finished run is returned as it is). ``progress`` gets Run's
    progress dicts. ``overrides`` (tests only) replace library defaults and are recorded
    in peer.json. Raises PeerError for a multi-stage config, an unknown algorithm, a missing
    library or a run directory holding another run.
    """
    check_algo(algo)
    _check_single_stage(config)
    paths = RunDir(run_dir)
    info = {
        "algo": algo,
        "library": _library_version(algo),
        "settings": _peer_settings(algo, config.seed, overrides),
    }
    saved = _resumable(paths, algo, config, info) if paths.latest.is_file() else None
    if saved is not None and saved["status"] == "finished":
        return "finished"
    if saved is None:
        paths.checkpoints.mkdir(parents=True, exist_ok=True)
        paths.config.write_text(dump_config(config))
        write_json(paths.peer_info, info)
    torch.set_num_threads(config.torch_threads)
    session = _PeerRun(algo, config, paths, info, progress, saved)
    return session.train(overrides)


def _resumable(paths: RunDir, algo: str, config: RunConfig, info: dict[str, Any]) -> dict[str, Any]:
    """The latest checkpoint, if it is this peer's on this config; else a PeerError."""
    from curriculum.checkpoint import UnreadableCheckpoint

    run_dir = paths.root
    try:
        payload = paths.load(paths.latest)
    except UnreadableCheckpoint as e:
        raise PeerError(paths.unreadable_latest(e)) from None
    if "peer" not in payload:
        raise PeerError(f"{run_dir} holds a run that is not a peer's; pass another --run-dir")
    try:
        saved_config = load_config(paths.config)
    except ConfigError as e:
        raise PeerError(f"cannot resume {run_dir}: {e}") from None
    saved_info = json.loads(paths.peer_info.read_text())
    if saved_info["algo"] != algo or saved_config != config:
        raise PeerError(
            f"{run_dir} holds a {saved_info['algo']} run of another config or algorithm than "
            f"{algo} on {config.name!r} (seed {config.seed}); pass another --run-dir to start "
            "a new run, or the same algorithm and config to resume this one"
        )
    if saved_info["settings"] != info["settings"]:
        raise PeerError(
            f"{run_dir} was trained with settings {saved_info['settings']}, not "
            f"{info['settings']}; pass another --run-dir"
        )
    return payload


class _PeerRun:
    """One train_peer call: the peer, its evaluation, TensorBoard, state.json, checkpoints."""

    def __init__(
        self,
        algo: str,
        config: RunConfig,
        paths: RunDir,
        info: dict[str, Any],
        progress: Callable[[dict[str, Any]], None] | None,
        saved: dict[str, Any] | None,
    ) -> None:
        self.algo, self.config, self.paths, self.info = algo, config, paths, info
        self.stage = config.stages[0]
        self.progress = progress or (lambda info: None)
        self.saved = saved
        self.status = "running"
        self.elapsed = saved["elapsed"] if saved else 0.0
        self.last_eval = saved["last_eval"] if saved else None
        self.history = saved["history"] if saved else []
        self.completed: list[dict[str, Any]] = []
        self.peer: Peer | None = None
        self.logger = RunLogger(paths.tb)
        self.selection = WeightSelection(
            paths,
            lambda path, metrics, average: paths.save(path, self._policy(metrics)),
            self.logger,
            config.eval,
        )
        if saved:
            self.selection.load_state_dict(saved)
        ev = config.eval
        self.seeds = list(range(ev.seed, ev.seed + ev.episodes))
        self.eval_env = stage_env_fn(self.stage.evaluated(), config.layout)

    # ------------------------------------------------------------------ training
    def train(self, overrides: dict[str, Any] | None) -> str:
        self.start = time.perf_counter() - self.elapsed
        env_fn = functools.partial(_peer_training_env, self.config)
        state = self.saved["peer"] if self.saved else None
        self.peer = build_peer(self.algo, env_fn, self.config.seed, overrides, state)
        self.logger.open()
        # SIGTERM (a scheduler, `kill`) and Ctrl-C checkpoint and stop at the peer's next safe
        # point; a second signal stops at once.
        with StopSignals() as stop:
            try:
                used = self.peer.train(
                    self.stage.max_steps,
                    self.config.eval.every_steps,
                    self._evaluate,
                    self._checkpoint,
                    progress=lambda peer: self.progress(self.progress_info()),
                    should_stop=lambda: stop.requested,
                )
                if used:
                    self._finish()
                else:
                    self.status = "interrupted"
                    self._write_state()
            except KeyboardInterrupt:
                self.status = "interrupted"
                self._write_state(error="stopped at once; latest.pt is the last checkpoint saved")
            except Exception as e:
                self.status = "failed"
                self._write_state(error=f"{type(e).__name__}: {e}")
                raise
            finally:
                self.peer.close()
                self.logger.close()
        return self.status

    def _evaluate(self, policy: Policy) -> dict[str, Any]:
        """The deterministic policy on the evaluation tracks, as a curriculum run's."""
        record = self.config.eval.plot
        metrics, episodes = evaluate_policy(policy, self.seeds, self.eval_env, record)
        self._lap = episodes[0]
        return metrics

    def _checkpoint(self, peer: Peer, metrics: dict[str, Any] | None) -> None:
        """After an evaluation (or before a stop, ``metrics`` None): TensorBoard, the best
        checkpoint, latest.pt and state.json, in a curriculum run's order."""
        step = peer.env_steps
        if metrics is not None:
            metrics = {**metrics, "stage": self.stage.name, "env_steps": step, "stage_steps": step}
            self.last_eval = metrics
            self.history.append({"stage_steps": step, "metrics": without_episodes(metrics)})
            self.logger.eval_scalars(metrics, self.stage.name, step)
            if self.config.eval.plot:
                self.logger.lap(self._lap, step)
            self.logger.flush()
            self.selection.judge(self.stage, None, metrics, [])
        self._save_latest_and_state()

    def _finish(self) -> None:
        """Hand over the best or the last evaluation's policy, as a curriculum stage ends."""
        stage, handed_over = self.stage, "last"
        payload = self._policy(self.last_eval)
        best = self.selection.best_to_hand_over(stage, self.last_eval)
        if best is not None:
            payload = best
            handed_over = WeightSelection.handed_over(best["last_eval"])
            self.last_eval = best["last_eval"]
            self.logger.event(
                f"stage {stage.name} hands over its {handed_over}", self.peer.env_steps
            )
        payload["handed_over"] = handed_over
        self.paths.save(self.paths.checkpoint(stage.name), payload)
        # A peer runs its whole budget: the decision a curriculum run takes there (its
        # criteria only rank evaluations here).
        decision, reason = stage.on_budget_exhausted, f"budget of {stage.max_steps} steps used"
        self.paths.write_eval(
            stage.name,
            {**self.last_eval, "decision": decision, "reason": reason, "handed_over": handed_over},
        )
        self.status = "finished"
        steps = self.peer.env_steps
        self.completed = [completed_stage(stage.name, decision, reason, handed_over, steps, steps)]
        self._save_latest_and_state()

    # ------------------------------------------------------------------ state
    def _policy(self, metrics: dict[str, Any]) -> dict[str, Any]:
        return {
            "algo": self.algo,
            "env_steps": self.peer.env_steps,
            "last_eval": metrics,
            "policy": self.peer.policy_state(),
        }

    def _latest(self) -> dict[str, Any]:
        return {
            "algo": self.algo,
            "status": self.status,
            "elapsed": self.elapsed,
            "last_eval": self.last_eval,
            "history": self.history,
            **self.selection.state_dict(),
            "peer": self.peer.state_dict(),
        }

    def progress_info(self) -> dict[str, Any]:
        """A curriculum run's progress keys (without its time_s)."""
        counters = self.peer.counters()
        return describe_progress(
            self.stage,
            0,
            1,
            stage_steps=counters["env_steps"],
            env_steps=counters["env_steps"],
            episodes=counters["episodes"],
            gradient_steps=counters["gradient_steps"],
            recent_return=counters["recent_return"],
            last_eval=self.last_eval,
            elapsed=time.perf_counter() - self.start,
        )

    def _save_latest_and_state(self) -> None:
        """latest.pt, then state.json with the same elapsed time: a kill between the two leaves
        state.json behind the checkpoint a resume starts from, never ahead of it."""
        self.elapsed = time.perf_counter() - self.start
        self.paths.save(self.paths.latest, self._latest())
        self._write_state(elapsed=self.elapsed)

    def _write_state(self, error: str | None = None, elapsed: float | None = None) -> None:
        info = self.progress_info()
        if elapsed is not None:
            info["elapsed_s"] = elapsed
        self.elapsed = info["elapsed_s"]  # wall-clock seconds of training, summed over resumes
        self.paths.write_state(
            info,
            self.status,
            self.config.name,
            self.completed,
            self.history,
            error,
            algo=self.algo,
            library=self.info["library"],
        )
