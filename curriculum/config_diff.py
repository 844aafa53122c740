"""Where two configs differ, key path by key path, for the messages that refuse a changed one."""

from __future__ import annotations

from typing import Any


def config_diff(a: Any, b: Any, path: str = "") -> list[tuple[str, Any, Any]]:
    """``[(key path, value in a, value in b), ...]`` where the plain data ``a`` and ``b`` (a
    config's ``model_dump(mode="json")``) differ: mappings key by key, equally long lists item
    by item (``stages[0].max_steps``), anything else as a whole; [] when they are equal."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in dict.fromkeys([*a, *b]):
            out += config_diff(a.get(key), b.get(key), f"{path}.{key}" if path else key)
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [
            d
            for i, (x, y) in enumerate(zip(a, b, strict=True))
            for d in config_diff(x, y, f"{path}[{i}]")
        ]
    return [] if a == b else [(path, a, b)]
