"""One task of a sweep, as a Ray worker runs it: the run brought to its end as the restart
rules say (skip, evaluate, resume or fresh), then its final test, progress pushed to the board."""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from curriculum.config import ConfigError, load_config
from curriculum.config_diff import config_diff
from curriculum.experiments.sweep_plan import PEERS_HINT, TD3, SweepError, SweepTask
from curriculum.run_dir import RunDir, run_lock

ENDED = ("finished", "stopped")
"""Run statuses after which nothing is left to train."""
PUSH_EVERY_S = 1.0
"""A task sends its progress to the board at most this often (and at every stage change,
evaluation and status change)."""


@dataclass
class TaskResult:
    """What one task did: its final-test metrics, or the one-line reason it failed."""

    label: str
    algo: str
    seed: int
    run_dir: str
    status: str
    """done (finished earlier, skipped), finished / stopped (the run's end), failed."""
    action: str
    """skip, evaluate (final test only), resume (from latest.pt), fresh, or none (failed
    before any)."""
    metrics: dict[str, Any] | None = None
    """final_test.json without per_episode."""
    elapsed_s: float = 0.0
    """Wall-clock of this task in this sweep, seconds."""
    train_elapsed_s: float | None = None
    """The run's training wall-clock over all its resumes (state.json), seconds."""
    error: str | None = None

    @property
    def failed(self) -> bool:
        return self.status == "failed"


def one_line(e: BaseException) -> str:
    """``Type: message`` on one line, for a result or a log line."""
    text = " ".join(line.strip() for line in str(e).splitlines() if line.strip())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


class _Pusher:
    """Run's progress callback inside a task: forwards a compact dict to the progress board
    at most every PUSH_EVERY_S, and at once on a stage change, an evaluation or a status."""

    EVAL_KEYS = ("avg_cte", "avg_reward_per_step", "off_road_episodes", "mean_lap_time_s")

    def __init__(self, board: Any, key: str) -> None:
        self.board, self.key = board, key
        self.sent_at = -float("inf")
        self.seen: tuple[Any, Any] = (None, None)

    def status(self, status: str, **extra: Any) -> None:
        if self.board is not None:
            self.board.push.remote(self.key, {"status": status, **extra})

    def __call__(self, info: dict[str, Any], force: bool = False) -> None:
        ev = info.get("last_eval")
        seen = (info.get("stage"), ev.get("env_steps") if ev else None)
        now = time.monotonic()
        recent = now - self.sent_at < PUSH_EVERY_S and seen == self.seen and not force
        if self.board is None or recent:
            return
        self.sent_at, self.seen = now, seen
        keys = ("stage", "stage_index", "stages", "stage_steps", "stage_budget", "env_steps")
        update = {k: info.get(k) for k in (*keys, "elapsed_s")}
        update["eval"] = {k: ev.get(k) for k in (*self.EVAL_KEYS, "env_steps")} if ev else None
        self.board.push.remote(self.key, {"status": "running", **update})


def _read_state(run_dir: Path) -> dict[str, Any]:
    try:
        return json.loads(RunDir(run_dir).state.read_text())
    except (OSError, ValueError):
        return {}


def _check_run_dir(task: SweepTask, overwrite: bool) -> None:
    """Refuse (or with ``overwrite`` delete) a run directory that holds another config's run,
    or files that are not a run's."""
    run_dir = task.run_dir
    if not run_dir.exists():
        return
    saved_yaml = RunDir(run_dir).config
    if saved_yaml.is_file():
        try:
            saved = load_config(saved_yaml)
        except ConfigError as e:  # e.g. written by a version with other config keys
            saved, problem = None, f"{run_dir} holds a run of a config that no longer loads ({e})"
        if saved == task.config:
            return
        if saved is not None:
            diff = config_diff(saved.model_dump(mode="json"), task.config.model_dump(mode="json"))
            shown = "; ".join(f"{k}: saved {a!r} -> now {b!r}" for k, a, b in diff[:5])
            more = f" (and {len(diff) - 5} more)" if len(diff) > 5 else ""
            problem = f"{run_dir} holds a run of another config ({shown}{more})"
    elif not RunDir(run_dir).holds_a_run():  # never deleted, --overwrite or not
        raise SweepError(
            f"{run_dir} exists but is not a run directory (no config.yaml, state.json or "
            "checkpoints/): move its files away, or use another --sweep-dir"
        )
    elif any(p.is_file() for p in run_dir.rglob("*")):
        problem = f"{run_dir} holds a run without its config.yaml"
    else:
        return  # only empty folders: a run killed while creating its directory
    if not overwrite:
        raise SweepError(f"{problem}; pass --overwrite to retrain it, or use another --sweep-dir")
    shutil.rmtree(run_dir)


def _train(task: SweepTask, overwrite: bool, pusher: _Pusher) -> tuple[str, str]:
    """Bring the run to its end as the restart rules say; returns (action, run status)."""
    run_dir = task.run_dir
    _check_run_dir(task, overwrite)
    status = _read_state(run_dir).get("status")
    if status in ENDED:
        from curriculum.evaluate import held_out_tracks, saved_final_test

        saved = saved_final_test(run_dir, held_out_tracks(task.config.eval.episodes))
        return ("skip" if saved else "evaluate"), status
    latest = RunDir(run_dir).latest
    if task.algo != TD3:
        try:
            from curriculum.experiments.peers import train_peer
        except ImportError as e:
            raise SweepError(f"peer {task.algo} cannot run here ({e}); {PEERS_HINT}") from None
        action = "resume" if latest.is_file() else "fresh"
        pusher.status("resuming" if action == "resume" else "starting")
        return action, _ended(train_peer(task.algo, task.config, run_dir, progress=pusher))

    from curriculum.runner import Run

    if latest.is_file():
        from curriculum.checkpoint import UnreadableCheckpoint

        try:
            run = Run.from_checkpoint(latest, run_dir)
        except UnreadableCheckpoint as e:
            raise SweepError(RunDir(run_dir).unreadable_latest(e)) from None
        if run.config != task.config:
            raise SweepError(f"{latest} was saved by another config than {RunDir(run_dir).config}")
        if run.status in ENDED:  # killed between latest.pt and state.json
            return "evaluate", run.status
        run.progress, action = pusher, "resume"
    else:
        run = Run(task.config, run_dir, progress=pusher)
        run.create(overwrite=True)  # at most empty folders or a config.yaml are there
        action = "fresh"
    pusher.status("resuming" if action == "resume" else "starting")
    status = run.train()
    pusher(run.progress_info(), force=True)  # where it ended, past the throttle
    return action, _ended(status)


def _ended(status: str) -> str:
    """A training's returned status, which must be an end (a peer stopped by a signal returns
    "interrupted"): no final test of a run that has not ended."""
    if status not in ENDED:
        raise SweepError(f"training returned {status!r}; run the sweep again to resume it")
    return status


def run_task(
    task: SweepTask, overwrite: bool = False, board: Any = None, key: str | None = None
) -> TaskResult:
    """Train (or resume, or skip) one task and run its final test; never raises for a
    failure of the task itself (the result says failed, with a one-line error).

    Runs inside a Ray task in a sweep; callable directly too. ``board`` is the progress
    board actor (or None), ``key`` the task's name on it."""
    from curriculum.evaluate import final_test, final_test_name

    start = time.perf_counter()
    pusher = _Pusher(board, key or str(task.run_dir))
    result = TaskResult(task.label, task.algo, task.seed, str(task.run_dir), "failed", "none")
    try:
        with run_lock(task.run_dir, on_wait=lambda: pusher.status("waiting for lock")):
            result.action, result.status = _train(task, overwrite, pusher)
            if result.action == "skip":
                result.status = "done"
                metrics = json.loads((task.run_dir / final_test_name("final")).read_text())
            else:
                pusher.status("testing")
                metrics = final_test(task.run_dir)
        result.metrics = {k: v for k, v in metrics.items() if k != "per_episode"}
        result.train_elapsed_s = _read_state(task.run_dir).get("elapsed_s")
    except Exception as e:  # reported per task; the sweep goes on
        result.status, result.error = "failed", one_line(e)
    result.elapsed_s = time.perf_counter() - start
    pusher.status(result.status, error=result.error, metrics=result.metrics)
    return result


def stopped_task_line(task: SweepTask, cut_off: bool) -> str:
    """What a task a stopped sweep left unfinished has on disk, read once it stopped: one
    line such as ``smoke seed 5: checkpointed at 1,200 env steps (.../latest.pt); ...``.
    ``cut_off``: it was killed before reaching a safe point."""
    head = f"{task.label} seed {task.seed}"
    run_dir = RunDir(task.run_dir)
    state = _read_state(task.run_dir)
    status, steps = state.get("status"), state.get("env_steps")
    at = f"{steps:,} env steps" if isinstance(steps, int) else "unknown env steps"
    if status in ENDED:
        from curriculum.evaluate import held_out_tracks, saved_final_test

        if saved_final_test(task.run_dir, held_out_tracks(task.config.eval.episodes)):
            return f"{head}: {status}, final test written"
        return f"{head}: training {status} at {at}; its final test was stopped and runs next time"
    if status == "interrupted" and not cut_off:
        return f"{head}: checkpointed at {at} ({run_dir.latest}); it resumes from there"
    if run_dir.latest.is_file():
        how = "cut off before its next safe point" if cut_off else f"stopped ({status})"
        return (
            f"{head}: {how}; it resumes from its last checkpoint, {run_dir.latest} at {at} "
            "(state.json), and trains again what it did since"
        )
    if cut_off or run_dir.config.is_file():
        return f"{head}: stopped before its first checkpoint; it starts afresh"
    return f"{head}: not started"
