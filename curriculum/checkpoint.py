"""Atomic checkpoints and small JSON files: a crash at any moment leaves the last complete one.

Hand-written because neither torch nor the standard library offers an atomic save: write a
temporary file in the same directory, flush and fsync it, ``os.replace`` it over the target
(atomic on POSIX), then fsync the directory so the rename itself survives a power cut.
"""

from __future__ import annotations

import json
import os
import tempfile
import threading
from pathlib import Path
from typing import Any

FORMAT = 2
"""The checkpoints' layout version. 2: the run payload of curriculum/resume.py (RUN_STATE,
COMPONENTS; issue 45); 1: the layout before it. A checkpoint of another format is refused by
:func:`load_checkpoint`, the one place that reads them."""


class UnreadableCheckpoint(ValueError):
    """A file torch cannot load: truncated (a crash or a full disk outside the atomic write),
    damaged, or no checkpoint at all."""


def remove_partial_writes(directory: str | Path) -> None:
    """Delete the temporary files of writes a killed process never finished (``_atomic_write``'s
    ``.<name>.<pid>.*.tmp``) in ``directory`` and below. A file whose writer is still alive is
    kept: ``curriculum eval --json`` and ``curriculum report`` write into a run directory
    without its lock (``RunDir.locked``), and a run taking the lock must not delete their write in
    progress. Files without a pid (older versions) are removed."""
    for tmp in Path(directory).rglob(".*.tmp"):
        if not _writer_alive(tmp.name):
            tmp.unlink(missing_ok=True)


def _writer_alive(name: str) -> bool:
    """Whether the process that named temporary file ``name`` is still running."""
    parts = name[: -len(".tmp")].rsplit(".", 2)  # [".<name>", "<pid>", "<mkstemp's random>"]
    if len(parts) != 3 or not parts[1].isdigit():
        return False
    try:
        os.kill(int(parts[1]), 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    """The process's umask (reading it means setting it, so other threads wait)."""
    with _UMASK_LOCK:
        mask = os.umask(0o077)
        os.umask(mask)
    return mask


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{path.name}.{os.getpid()}."  # remove_partial_writes tells live writers by it
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file 0600; the renamed file gets the mode any new file would.
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        if e.filename is not None:
            raise
        # torch.save and the file's write name no file: the one meant is ``path``.
        raise OSError(e.errno, e.strerror or str(e), str(path)) from e
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_rename(source: str | Path, target: str | Path) -> None:
    """``os.replace`` ``source`` over ``target`` (atomic on POSIX), then fsync the directory so
    the rename survives a power cut."""
    os.replace(source, target)
    _fsync_dir(Path(target).parent)


def _fsync_dir(directory: Path) -> None:
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """``torch.save`` ``payload`` (plain containers and tensors) atomically."""
    import torch  # here, not at the top: the CLI imports this module before it can catch Ctrl-C

    _atomic_write(Path(path), lambda f: torch.save({"format": FORMAT, **payload}, f))


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`; clear errors when it cannot be."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for truncated or foreign files
        raise UnreadableCheckpoint(f"{path} is not a readable checkpoint: {e}") from None
    if not isinstance(payload, dict) or "format" not in payload:
        raise ValueError(f"{path} is not a checkpoint of this project (format {FORMAT})")
    if payload["format"] != FORMAT:
        raise ValueError(
            f"{path} was written in checkpoint format {payload['format']} by "
            f"{'an older' if payload['format'] < FORMAT else 'a newer'} version of this project; "
            f"this one reads format {FORMAT}. Use the version that wrote it (format 1: before "
            "issue 45's refactor) to evaluate or resume it, or train the run again"
        )
    return payload


def write_json(path: str | Path, data: Any) -> None:
    """Write JSON atomically (readers such as ``watch cat state.json`` never see half a file)."""
    text = json.dumps(data, indent=2, default=float).encode()
    _atomic_write(Path(path), lambda f: f.write(text))
