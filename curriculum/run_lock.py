"""One process at a time trains a run directory: an exclusive lock on ``<run_dir>.lock``.

``curriculum run``, ``resume`` and ``peer`` refuse a run directory another process holds (a run
still training, or one reaching its safe point after Ctrl-C); a sweep's task waits for it. The
lock is an ``fcntl.flock``, which the kernel drops when its holder dies, so a killed run never
leaves it stale. It sits beside the run directory, not in it, so ``--overwrite`` cannot delete
it under its holder. Whoever takes the lock owns the directory, so it also deletes what killed
writers left half done (``checkpoint.remove_partial_writes``; a live writer's file is kept).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Callable, Iterator
from pathlib import Path

from curriculum.checkpoint import remove_partial_writes


class RunDirLocked(RuntimeError):
    """Another process holds the run directory's lock."""


def lock_path(run_dir: Path) -> Path:
    return run_dir.with_name(run_dir.name + ".lock")


@contextlib.contextmanager
def run_lock(
    run_dir: str | Path, wait: bool = True, on_wait: Callable[[], None] | None = None
) -> Iterator[None]:
    """Hold the lock of ``run_dir`` for the block. Held by another process: wait for it
    (calling ``on_wait`` first), or with ``wait=False`` raise :class:`RunDirLocked` naming
    the holder's pid. Once held, leftover temporary files of unfinished writes in ``run_dir``
    are deleted."""
    run_dir = Path(run_dir)
    lock = lock_path(run_dir)
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if not wait:
                fh.seek(0)
                holder = fh.read().strip()
                raise RunDirLocked(
                    f"{run_dir} is in use by another process"
                    + (f" (pid {holder})" if holder else "")
                    + ": a run still training or saving its checkpoint after Ctrl-C. Wait "
                    f"for it to stop, or use another --run-dir (lock: {lock})"
                ) from None
            if on_wait is not None:
                on_wait()
            fcntl.flock(fh, fcntl.LOCK_EX)
        fh.truncate(0)  # the holder's pid, for the message above ("a+" writes at the end)
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        try:
            remove_partial_writes(run_dir)
            yield
        finally:
            fh.truncate(0)
            fcntl.flock(fh, fcntl.LOCK_UN)
