"""The run directory: every path of a run named once, its lock, state.json and checkpoints.

::

    <root>/config.yaml                 the resolved config that ran
    <root>/tb/                         TensorBoard event files (curriculum/logger.py)
    <root>/checkpoints/latest.pt       where a resume starts
    <root>/checkpoints/<stage>.pt      written when the stage ended (the weights handed over)
    <root>/checkpoints/<stage>.<kind>.pt   best, last or entry weights of the stage
    <root>/checkpoints/<stage>.best.<env steps>.pending   a best before latest.pt records it
    <root>/eval/<stage>.json           evaluation when the stage ended (curriculum eval's keys)
    <root>/state.json                  where the run is now, readable while it runs
    <root>/peer.json                   a peer run's algorithm, library and settings
    <root>.lock                        beside the directory: one process trains it at a time

The lock is an ``fcntl.flock`` on ``<root>.lock``: ``curriculum run``, ``resume`` and ``peer``
refuse a run directory another process holds (a run still training, or one reaching its safe
point after Ctrl-C); a sweep's task waits for it. The kernel drops it when its holder dies,
so a killed run never leaves it stale, and its holder deletes the file as it lets go.
It is taken on the path resolved (symlinks, ``..``), so every alias of a directory shares
one lock. It sits beside the directory, not in it, so
``--overwrite`` cannot delete it under its holder. Whoever takes it owns the directory, so it
also deletes what killed writers left half done (``checkpoint.remove_partial_writes``; a live
writer's file is kept).
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from curriculum.checkpoint import (
    load_checkpoint,
    remove_partial_writes,
    save_checkpoint,
    write_json,
)

if TYPE_CHECKING:
    from curriculum.config import StageConfig

CheckpointKind = Literal["", "best", "last", "entry"]


def without_episodes(metrics: dict[str, Any]) -> dict[str, Any]:
    """``metrics`` without its ``per_episode`` list: what state.json and the scheduler's
    history keep of an evaluation."""
    return {k: v for k, v in metrics.items() if k != "per_episode"}


def describe_progress(
    stage: StageConfig,
    stage_index: int,
    stages: int,
    *,
    stage_steps: int,
    env_steps: int,
    episodes: int,
    gradient_steps: int,
    recent_return: float | None,
    last_eval: dict[str, Any] | None,
    elapsed: float,
    time_s: dict[str, float] | None = None,
) -> dict[str, Any]:
    """Where a run stands, the keys of state.json and of the progress callback (a peer's
    too): steps counted in env steps, ``elapsed`` in wall-clock seconds of training summed
    over resumes, ``time_s`` its parts (the curriculum's runs only)."""
    info = {
        "stage": stage.name,
        "stage_index": stage_index,
        "stages": stages,
        "stage_steps": stage_steps,
        "stage_budget": stage.max_steps,
        "env_steps": env_steps,
        "episodes": episodes,
        "gradient_steps": gradient_steps,
        "recent_return": recent_return,
        "last_eval": last_eval,
        "elapsed_s": elapsed,
    }
    if time_s is not None:
        info["time_s"] = time_s
    return info


def completed_stage(
    stage: str,
    action: str,
    reason: str,
    handed_over: str,
    env_steps: int,
    stage_steps: int,
    elapsed_s: float | None = None,
) -> dict[str, Any]:
    """state.json's record of a stage that ended (``completed_stages``): the decision that
    ended it (``action``: promote, stop), why, which weights it handed over, and the step
    counters and (where kept) the run's wall-clock seconds of training then."""
    record = {
        "stage": stage,
        "action": action,
        "reason": reason,
        "handed_over": handed_over,
        "env_steps": env_steps,
        "stage_steps": stage_steps,
    }
    if elapsed_s is not None:
        record["elapsed_s"] = elapsed_s
    return record


class RunDirLocked(RuntimeError):
    """Another process holds the run directory's lock."""


@dataclass(frozen=True)
class RunDir:
    """The run directory ``root``: its paths (which build no directory and read no file),
    its lock, state.json and checkpoints."""

    root: Path

    def __init__(self, root: str | Path) -> None:
        object.__setattr__(self, "root", Path(root))

    @property
    def config(self) -> Path:
        return self.root / "config.yaml"

    @property
    def state(self) -> Path:
        return self.root / "state.json"

    @property
    def tb(self) -> Path:
        return self.root / "tb"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def evals(self) -> Path:
        return self.root / "eval"

    @property
    def latest(self) -> Path:
        return self.checkpoints / "latest.pt"

    def holds_a_run(self) -> bool:
        """Whether the directory holds a run (its config.yaml, state.json or checkpoints/), or
        only empty folders: the only directories ``--overwrite`` may delete."""
        if self.config.is_file() or self.state.is_file() or self.checkpoints.is_dir():
            return True
        return not any(p.is_file() or p.is_symlink() for p in self.root.rglob("*"))

    def unreadable_latest(self, error: Exception) -> str:
        """What a resume says of a latest.pt torch cannot load (``error``, an
        UnreadableCheckpoint), and what remains to go on from."""
        latest = self.latest
        kept = sorted(p.name for p in self.checkpoints.glob("*.pt") if p != latest)
        why = str(error).splitlines()[0].removeprefix(f"{latest} is not a readable checkpoint: ")
        remains = (
            f"the run's other checkpoints remain ({', '.join(kept)}): start a new run from one "
            "with `curriculum run CONFIG --run-dir NEW --from-stage STAGE --init CHECKPOINT`, or"
            if kept
            else "no other checkpoint remains:"
        )
        return (
            f"{latest} is truncated or damaged ({why}); {remains} train this run again with "
            f"`curriculum run CONFIG --run-dir {self.root} --overwrite`"
        )

    @property
    def peer_info(self) -> Path:
        """A peer run's ``peer.json``: its algorithm, library and settings."""
        return self.root / "peer.json"

    @property
    def lock(self) -> Path:
        """``<root>.lock`` beside the directory the path names, whatever the path typed (a
        symlink, ``..``, relative): one directory, one lock."""
        root = self.root.resolve()
        return root.with_name(root.name + ".lock")

    def checkpoint(self, stage: str, kind: CheckpointKind = "") -> Path:
        """``checkpoints/<stage>.pt`` (kind ""), or ``checkpoints/<stage>.<kind>.pt``."""
        return self.checkpoints / (f"{stage}.{kind}.pt" if kind else f"{stage}.pt")

    def best_candidate(self, stage: str, env_steps: int | str) -> Path:
        """``checkpoints/<stage>.best.<env_steps>.pending``: a new best checkpoint until the
        latest.pt that records it is written (WeightSelection.commit)."""
        return self.checkpoints / f"{stage}.best.{env_steps}.pending"

    def eval_json(self, stage: str) -> Path:
        return self.evals / f"{stage}.json"

    # ------------------------------------------------------------------ files
    def write_state(
        self,
        progress: dict[str, Any],
        status: str,
        run: str,
        completed: list[dict[str, Any]],
        history: list[dict[str, Any]],
        error: str | None = None,
        **extra: Any,
    ) -> None:
        """state.json: the run's ``progress`` (its last evaluation without the per-episode
        list), ``status``, the run's name, ``extra`` keys, the stages ``completed`` and the
        current stage's evaluation ``history``; ``error`` where it failed or stopped at once."""
        info = dict(progress)
        if info["last_eval"] is not None:
            info["last_eval"] = without_episodes(info["last_eval"])
        info.update(status=status, run=run, **extra, completed_stages=completed, history=history)
        if error:
            info["error"] = error
        write_json(self.state, info)

    def write_eval(self, stage: str, data: dict[str, Any]) -> None:
        write_json(self.eval_json(stage), data)

    def save(self, path: Path, payload: dict[str, Any]) -> None:
        """Write checkpoint ``path`` (one of this directory's) atomically."""
        save_checkpoint(path, payload)

    def load(self, path: Path) -> dict[str, Any]:
        """Checkpoint ``path``; ValueError where it is unreadable or of another format."""
        return load_checkpoint(path)

    # ------------------------------------------------------------------ lock
    @contextlib.contextmanager
    def locked(
        self, wait: bool = True, on_wait: Callable[[], None] | None = None
    ) -> Iterator[None]:
        """Hold the directory's lock for the block. Held by another process: wait for it
        (calling ``on_wait`` first), or with ``wait=False`` raise :class:`RunDirLocked` naming
        the holder's pid. Once held, leftover temporary files of unfinished writes in the
        directory are deleted."""
        lock = self.lock
        lock.parent.mkdir(parents=True, exist_ok=True)
        fh = self._take(lock, wait, on_wait)
        try:
            fh.truncate(0)  # the holder's pid, for the message above ("a+" writes at the end)
            fh.write(f"{os.getpid()}\n")
            fh.flush()
            remove_partial_writes(self.root)
            yield
        finally:
            # Deleted while still held: a process waiting on this file then finds it gone
            # from the path and takes the lock of a new one (_take).
            lock.unlink(missing_ok=True)
            fcntl.flock(fh, fcntl.LOCK_UN)
            fh.close()

    def _take(self, lock: Path, wait: bool, on_wait: Callable[[], None] | None) -> io.TextIOWrapper:
        """The lock file ``lock``, open and flock-ed, still at its path once held."""
        while True:
            fh = open(lock, "a+")  # noqa: SIM115 (closed by locked(), or below)
            try:
                try:
                    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    if not wait:
                        fh.seek(0)
                        holder = fh.read().strip()
                        raise RunDirLocked(
                            f"{self.root} is in use by another process"
                            + (f" (pid {holder})" if holder else "")
                            + ": a run still training or saving its checkpoint after Ctrl-C. "
                            f"Wait for it to stop, or use another --run-dir (lock: {lock})"
                        ) from None
                    if on_wait is not None:
                        on_wait()
                        on_wait = None
                    fcntl.flock(fh, fcntl.LOCK_EX)
                held = os.fstat(fh.fileno())
                current = os.stat(lock)
            except FileNotFoundError:  # deleted by its last holder between open and stat
                fh.close()
                continue
            except BaseException:
                fh.close()
                raise
            if (held.st_dev, held.st_ino) == (current.st_dev, current.st_ino):
                return fh
            fh.close()  # a file its holder deleted as it let go: take the one there now


def run_lock(
    run_dir: str | Path, wait: bool = True, on_wait: Callable[[], None] | None = None
) -> contextlib.AbstractContextManager[None]:
    """``RunDir(run_dir).locked(wait, on_wait)``: the lock for callers holding a path."""
    return RunDir(run_dir).locked(wait, on_wait)
