"""Checks of the command line's values, as argparse ``type=`` functions: argparse refuses a bad
value with one line naming the argument, before any run is built, trained or evaluated."""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path

from curriculum.run_dir import RunDir

PLOT_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tga")
"""What ``pygame.image.save`` writes (``--plot``)."""
FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff")
"""What matplotlib's ``savefig`` writes (``--speed-profile``); also ``.webp`` with pillow."""


class Parser(argparse.ArgumentParser):
    """argparse's parser, refusing in one line: the usage block is for ``-h``."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (usage: {self.prog} -h)\n")


def integer(minimum: int) -> Callable[[str], int]:
    """An int at least ``minimum``."""

    def check(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    return check


def number(low: float, high: float = math.inf, low_open: bool = True) -> Callable[[str], float]:
    """A finite float in (low, high], or [low, high] with ``low_open=False``."""

    def check(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        above = value > low if low_open else value >= low
        if not (math.isfinite(value) and above and value <= high):
            span = f"in {'(' if low_open else '['}{low:g}, {high:g}]"
            if math.isinf(high):
                span = f"{'above' if low_open else 'at least'} {low:g}"
            raise argparse.ArgumentTypeError(f"must be {span}, got {text}")
        return value

    return check


def output_file(suffixes: tuple[str, ...] = ()) -> Callable[[str], str]:
    """A file to write: in an existing, writable folder, not itself a folder, and ending in one
    of ``suffixes`` (any ending where none are given). Checked now, not after the evaluation
    whose result it would hold."""

    def check(text: str) -> str:
        path = Path(text)
        if suffixes and path.suffix.lower() not in suffixes:
            raise argparse.ArgumentTypeError(f"{text}: give a file ending in {', '.join(suffixes)}")
        if path.is_dir():
            raise argparse.ArgumentTypeError(f"{text} is a directory; give a file name")
        folder = path.parent
        if not folder.is_dir():
            problem = "is not a directory" if folder.exists() else "does not exist"
            raise argparse.ArgumentTypeError(f"{text}: the folder {folder} {problem}")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise argparse.ArgumentTypeError(f"{text}: the folder {folder} is not writable")
        return text

    return check


def run_dir(text: str) -> Path:
    """A run directory, resolved: ``.`` is the directory it names (its lock, ``<dir>.lock``,
    sits beside it), and a symlink the directory it points to."""
    path = Path(text).expanduser().resolve()
    if not path.name:
        raise argparse.ArgumentTypeError(f"{text} is the filesystem root; give a directory in it")
    return path


def holds_cwd(path: Path) -> bool:
    """Whether ``path`` is the current directory or one above it (``--overwrite`` would delete
    the directory the user stands in)."""
    cwd = Path.cwd().resolve()
    return path == cwd or path in cwd.parents


_BEFORE_FIRST_CHECKPOINT = {
    getattr(RunDir("."), name).name for name in ("config", "checkpoints", "evals", "tb", "state")
}
"""What a run directory holds until the first latest.pt (Run.create, then Run.train)."""
_REWRITTEN = (".entry.pt", ".pending")
"""Checkpoints a stage writes before latest.pt (its entry weights, a best not yet recorded by a
latest.pt): a fresh start writes them again, the same."""


def never_checkpointed(run_dir: RunDir) -> bool:
    """Whether ``run_dir`` holds only what a run writes before its first latest.pt (killed
    there): its config.yaml, TensorBoard events, a stage's entry weights or pending best, and no
    stage's end. Starting it afresh loses nothing, and gives what it would have given."""
    if not run_dir.config.is_file() or run_dir.latest.exists():
        return False

    def written(folder: Path) -> list[str]:  # less unfinished writes' temporary files
        return [p.name for p in folder.iterdir() if not p.name.endswith(".tmp")]

    if not set(written(run_dir.root)) <= _BEFORE_FIRST_CHECKPOINT:
        return False
    kept = written(run_dir.checkpoints) if run_dir.checkpoints.is_dir() else []
    ended = written(run_dir.evals) if run_dir.evals.is_dir() else []
    return not ended and all(name.endswith(_REWRITTEN) for name in kept)
