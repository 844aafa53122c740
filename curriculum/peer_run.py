"""``curriculum peer``: a peer library's algorithm (agents/peers.py) trained on the task of a
single-stage config, under the run-directory contract Run writes.

Run directory::

    config.yaml                 the resolved config (its agent section is Run's, unused here)
    peer.json                   {"algo", "library", "settings"}: every non-default setting
    tb/                         eval/<metric> and eval_<stage>/<metric> at the env step, as Run
    state.json                  where the run is, written at every evaluation
    checkpoints/latest.pt       everything to resume (model, replay buffer, RNGs, counters)
    checkpoints/<stage>.best.pt the best evaluation's policy (curriculum.scheduler.selection_score)
    checkpoints/<stage>.pt      the policy handed over at the end (``hand_over``, as Run)
    eval/<stage>.json           the handed-over policy's evaluation

As Run: the stage's training tracks (fresh per episode, TrainingTracks seeded from
(seed, 0, k)), its budget ``max_steps``, evaluation every ``eval.every_steps`` env steps on the
tracks from ``eval.seed``, best checkpoint and hand-over. Unlike Run, a peer runs the whole
budget: the stage's criteria only rank evaluations (as they do for ``hand_over.weights: best``).
"""

from __future__ import annotations

import functools
import json
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from agents.peers import PEER_ALGOS, Peer, PeerError, build_peer, check_algo, load_policy
from agents.peers import library_version as _library_version
from agents.peers import peer_settings as _peer_settings
from curriculum.checkpoint import load_checkpoint, save_checkpoint, write_json
from curriculum.config import ConfigError, RunConfig, dump_config, load_config
from curriculum.evaluate import EvalTarget, _scored_under
from curriculum.runner import log_eval_scalars
from curriculum.scheduler import selection_score
from curriculum.stage_env import stage_env_fn, training_env
from tasks.evaluation import Policy, evaluate
from tasks.metrics import compute_metrics

__all__ = ["PEER_ALGOS", "PeerError", "peer_target", "train_peer"]

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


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
    run_dir = Path(run_dir)
    info = {
        "algo": algo,
        "library": _library_version(algo),
        "settings": _peer_settings(algo, config.seed, overrides),
    }
    latest = run_dir / "checkpoints" / "latest.pt"
    saved = _resumable(run_dir, latest, algo, config, info) if latest.is_file() else None
    if saved is not None and saved["status"] == "finished":
        return "finished"
    if saved is None:
        (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
        (run_dir / "config.yaml").write_text(dump_config(config))
        write_json(run_dir / "peer.json", info)
    torch.set_num_threads(config.torch_threads)
    session = _PeerRun(algo, config, run_dir, info, progress, saved)
    return session.train(overrides)


def _resumable(
    run_dir: Path, latest: Path, algo: str, config: RunConfig, info: dict[str, Any]
) -> dict[str, Any]:
    """The latest checkpoint, if it is this peer's on this config; else a PeerError."""
    payload = load_checkpoint(latest)
    if "peer" not in payload:
        raise PeerError(f"{run_dir} holds a run that is not a peer's; pass another --run-dir")
    try:
        saved_config = load_config(run_dir / "config.yaml")
    except ConfigError as e:
        raise PeerError(f"cannot resume {run_dir}: {e}") from None
    saved_info = json.loads((run_dir / "peer.json").read_text())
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
        run_dir: Path,
        info: dict[str, Any],
        progress: Callable[[dict[str, Any]], None] | None,
        saved: dict[str, Any] | None,
    ) -> None:
        self.algo, self.config, self.dir, self.info = algo, config, run_dir, info
        self.stage = config.stages[0]
        self.progress = progress or (lambda info: None)
        self.saved = saved
        self.status = "running"
        self.elapsed = saved["elapsed"] if saved else 0.0
        self.last_eval = saved["last_eval"] if saved else None
        self.history = saved["history"] if saved else []
        self.best_score = saved["best_score"] if saved else None
        self.completed: list[dict[str, Any]] = []
        self.peer: Peer | None = None
        self.writer = None
        self._stop_signal: int | None = None
        ev = config.eval
        self.seeds = list(range(ev.seed, ev.seed + ev.episodes))
        self.eval_env = stage_env_fn(self.stage.evaluated(), config.layout)
        self.ckpt = run_dir / "checkpoints"

    # ------------------------------------------------------------------ training
    def train(self, overrides: dict[str, Any] | None) -> str:
        from torch.utils.tensorboard import SummaryWriter  # import cost only when training

        self.start = time.perf_counter() - self.elapsed
        env_fn = functools.partial(_peer_training_env, self.config)
        state = self.saved["peer"] if self.saved else None
        self.peer = build_peer(self.algo, env_fn, self.config.seed, overrides, state)
        self.writer = SummaryWriter(str(self.dir / "tb"))
        # SIGTERM (a scheduler, `kill`) and Ctrl-C checkpoint and stop at the peer's next safe
        # point; a second signal stops at once. Handlers only work in the main thread (a Ray
        # worker's task may run elsewhere; Ray's cancel raises KeyboardInterrupt there).
        handlers = threading.current_thread() is threading.main_thread()
        previous = {s: signal.signal(s, self._defer_stop) for s in STOP_SIGNALS} if handlers else {}
        try:
            used = self.peer.train(
                self.stage.max_steps,
                self.config.eval.every_steps,
                self._evaluate,
                self._checkpoint,
                progress=lambda peer: self.progress(self.progress_info()),
                should_stop=lambda: self._stop_signal is not None,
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
            for s, handler in previous.items():
                signal.signal(s, handler)
            self.peer.close()
            self.writer.close()
        return self.status

    def _defer_stop(self, signum: int, frame: Any) -> None:
        if self._stop_signal is not None:
            raise KeyboardInterrupt
        self._stop_signal = signum

    def _evaluate(self, policy: Policy) -> dict[str, Any]:
        """The deterministic policy on the evaluation tracks, as Run's evaluate_agent."""
        episodes = evaluate(
            policy, self.seeds, self.eval_env, record_positions=self.config.eval.plot
        )
        metrics = compute_metrics(episodes)
        self._lap = episodes[0]
        return metrics

    def _checkpoint(self, peer: Peer, metrics: dict[str, Any] | None) -> None:
        """After an evaluation (or before a stop, ``metrics`` None): TensorBoard, the best
        checkpoint, latest.pt and state.json, in Run's order."""
        step = peer.env_steps
        if metrics is not None:
            metrics = {**metrics, "stage": self.stage.name, "env_steps": step, "stage_steps": step}
            self.last_eval = metrics
            self.history.append({"stage_steps": step, "metrics": _without_episodes(metrics)})
            self._log(metrics, step)
            score = selection_score(metrics, self.stage)
            if self.best_score is None or score > self.best_score:
                # Chosen on the evaluation tracks: report it on others (final_test).
                self.best_score = score
                save_checkpoint(self.ckpt / f"{self.stage.name}.best.pt", self._policy(metrics))
        self._save_latest_and_state()

    def _log(self, metrics: dict[str, Any], step: int) -> None:
        log_eval_scalars(self.writer, metrics, self.stage.name, step)
        if self.config.eval.plot:
            from tasks.plotting import plot_episode

            image = plot_episode(self._lap, self._lap.track)
            self.writer.add_image("eval/lap", image, step, dataformats="HWC")
        self.writer.flush()

    def _finish(self) -> None:
        """Hand over the best or the last evaluation's policy, as Run's _end_stage."""
        stage, handed_over = self.stage, "last"
        payload = self._policy(self.last_eval)
        best = self.ckpt / f"{stage.name}.best.pt"
        if stage.hand_over.weights == "best" and best.is_file():
            saved = load_checkpoint(best)
            if selection_score(saved["last_eval"], stage) > selection_score(self.last_eval, stage):
                payload = saved
                handed_over = f"best evaluation, stage step {saved['last_eval']['stage_steps']:,}"
                self.last_eval = saved["last_eval"]
                self.writer.add_text(
                    "curriculum/events",
                    f"stage {stage.name} hands over its {handed_over}",
                    self.peer.env_steps,
                )
        payload["handed_over"] = handed_over
        save_checkpoint(self.ckpt / f"{stage.name}.pt", payload)
        # A peer runs its whole budget: the decision Run takes there (its criteria only
        # rank evaluations here).
        decision, reason = stage.on_budget_exhausted, f"budget of {stage.max_steps} steps used"
        write_json(
            self.dir / "eval" / f"{stage.name}.json",
            {**self.last_eval, "decision": decision, "reason": reason, "handed_over": handed_over},
        )
        self.status = "finished"
        self.completed = [
            {
                "stage": stage.name,
                "action": decision,
                "reason": reason,
                "handed_over": handed_over,
                "env_steps": self.peer.env_steps,
                "stage_steps": self.peer.env_steps,
            }
        ]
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
            "best_score": self.best_score,
            "peer": self.peer.state_dict(),
        }

    def progress_info(self) -> dict[str, Any]:
        """Run.progress_info's keys."""
        counters = self.peer.counters()
        return {
            "stage": self.stage.name,
            "stage_index": 0,
            "stages": 1,
            "stage_steps": counters["env_steps"],
            "stage_budget": self.stage.max_steps,
            "env_steps": counters["env_steps"],
            "episodes": counters["episodes"],
            "gradient_steps": counters["gradient_steps"],
            "recent_return": counters["recent_return"],
            "last_eval": self.last_eval,
            "elapsed_s": time.perf_counter() - self.start,
        }

    def _save_latest_and_state(self) -> None:
        """latest.pt, then state.json with the same elapsed time: a kill between the two leaves
        state.json behind the checkpoint a resume starts from, never ahead of it."""
        self.elapsed = time.perf_counter() - self.start
        save_checkpoint(self.ckpt / "latest.pt", self._latest())
        self._write_state(elapsed=self.elapsed)

    def _write_state(self, error: str | None = None, elapsed: float | None = None) -> None:
        info = self.progress_info()
        if elapsed is not None:
            info["elapsed_s"] = elapsed
        self.elapsed = info["elapsed_s"]  # wall-clock seconds of training, summed over resumes
        if info["last_eval"] is not None:
            info["last_eval"] = _without_episodes(info["last_eval"])
        info.update(
            status=self.status,
            run=self.config.name,
            algo=self.algo,
            library=self.info["library"],
            completed_stages=self.completed,
            history=self.history,
        )
        if error:
            info["error"] = error
        write_json(self.dir / "state.json", info)


def _without_episodes(metrics: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in metrics.items() if k != "per_episode"}


# ---------------------------------------------------------------------------------- eval
def peer_target(
    run_dir: str | Path,
    stage: str | None = None,
    best: bool = False,
    segment_rule: str | None = None,
) -> EvalTarget:
    """An EvalTarget of a peer run: the policy its stage handed over
    (``checkpoints/<stage>.pt``), or while the run has not finished, or with ``best``, its
    best evaluation's (``<stage>.best.pt``)."""
    run_dir = Path(run_dir)
    config = load_config(run_dir / "config.yaml")
    chosen = config.stages[0]
    if stage is not None and stage != chosen.name:
        raise ValueError(f"no stage {stage!r} in {run_dir}; stages: {[chosen.name]}")
    path = run_dir / "checkpoints" / f"{chosen.name}.pt"
    if best or not path.is_file():
        path = path.with_suffix(".best.pt")
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir}: no evaluation saved yet, so no policy ({path})")
    payload = load_checkpoint(path)
    try:
        policy = load_policy(payload["policy"])
    except PeerError as e:
        raise ValueError(str(e)) from None
    evaluated = chosen.evaluated()
    scored = _scored_under(evaluated, segment_rule)
    peer = json.loads((run_dir / "peer.json").read_text())
    label = f"{path} ({peer['algo']}, {peer['library']})"
    if scored is not evaluated:
        label += f" (segment_rule {segment_rule})"
    return EvalTarget(
        config, scored, policy, f"{label} [{scored.name}]", stage_env_fn(scored, config.layout)
    )
