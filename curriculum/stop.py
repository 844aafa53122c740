"""Stop signals of a training process: SIGTERM (a scheduler, ``kill``) and Ctrl-C stop a run at
its next safe point, where a checkpoint holds nothing half-written; a second signal stops at
once. Shared by the curriculum's runs and the peers' (docs/architecture.md, "What a resume
restores, and what it cannot")."""

from __future__ import annotations

import signal
import threading
from types import TracebackType
from typing import Any

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class ForcedStop(KeyboardInterrupt):
    """A second stop signal before the run reached a safe point: it stops without saving."""


class StopSignals:
    """A context manager that defers :data:`STOP_SIGNALS` for its block: the first sets
    :attr:`requested`, a second raises :class:`ForcedStop` at once. Outside the main thread
    (a Ray worker's task may run there, and Ray's cancel raises KeyboardInterrupt in it)
    Python allows no handlers, so none are installed and the block runs as it is."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def check(self) -> None:
        """A safe point: raise KeyboardInterrupt if a signal asked to stop."""
        if self.signum is not None:
            raise KeyboardInterrupt

    def _defer(self, signum: int, frame: Any) -> None:
        if self.signum is not None:
            raise ForcedStop
        self.signum = signum

    def __enter__(self) -> StopSignals:
        self.signum = None
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._defer) for s in STOP_SIGNALS}
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}
