"""The commands' terminal: messages on stderr, tables on stdout, and a number's table cell."""

from __future__ import annotations

import sys
from typing import Any

from rich.console import Console

console = Console(stderr=True)
"""Messages, progress bars and live tables: on stderr, so stdout carries only the results."""


def stdout() -> Console:
    """Tables go to stdout, wide enough not to cut names when piped to a file."""
    return Console() if sys.stdout.isatty() else Console(width=120)


def cell(value: Any, fmt: str) -> str:
    """``fmt.format(value)``; "-" where there is no value."""
    return "-" if value is None else fmt.format(value)
