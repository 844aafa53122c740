"""The run directory's layout: every path of a run, named once.

::

    <root>/config.yaml                 the resolved config that ran
    <root>/tb/                         TensorBoard event files
    <root>/checkpoints/latest.pt       where a resume starts
    <root>/checkpoints/<stage>.pt      written when the stage ended (the weights handed over)
    <root>/checkpoints/<stage>.<kind>.pt   best, last or entry weights of the stage
    <root>/eval/<stage>.json           evaluation when the stage ended (curriculum eval's keys)
    <root>/state.json                  where the run is now, readable while it runs
    <root>.lock                        beside the directory: one process trains it at a time
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

CheckpointKind = Literal["", "best", "last", "entry"]


@dataclass(frozen=True)
class RunDir:
    """The paths of the run directory ``root``; builds no directory and reads no file."""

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

    @property
    def lock(self) -> Path:
        return self.root.with_name(self.root.name + ".lock")

    def checkpoint(self, stage: str, kind: CheckpointKind = "") -> Path:
        """``checkpoints/<stage>.pt`` (kind ""), or ``checkpoints/<stage>.<kind>.pt``."""
        return self.checkpoints / (f"{stage}.{kind}.pt" if kind else f"{stage}.pt")

    def eval_json(self, stage: str) -> Path:
        return self.evals / f"{stage}.json"
