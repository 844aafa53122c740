"""Whether two run directories wrote the same run: every ``eval/<stage>.json`` and ``state.json``,
exactly, less the wall-clock fields. The check behind "behaviour identical" for a refactor: run a
config at the commit before and after, then compare.

    python benchmarks/compare_runs.py runs/before runs/after
    python benchmarks/compare_runs.py runs/before runs/after --until-stage   # stages both ended

Exits 1 on any difference and lists the first 40 (key path, before, after).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

WALL_CLOCK = {"elapsed_s", "time_s", "collect_s", "learn_s"}


def without_wall_clock(data: Any) -> Any:
    if isinstance(data, dict):
        return {k: without_wall_clock(v) for k, v in data.items() if k not in WALL_CLOCK}
    if isinstance(data, list):
        return [without_wall_clock(v) for v in data]
    return data


def differences(a: Any, b: Any, path: str = "") -> list[str]:
    """Every key path where ``a`` and ``b`` differ, with both values (shortened)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{path}/{k}: only in {'after' if k not in a else 'before'}")
            else:
                out += differences(a[k], b[k], f"{path}/{k}")
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [
            d
            for i, (x, y) in enumerate(zip(a, b, strict=True))
            for d in differences(x, y, f"{path}[{i}]")
        ]
    return [] if a == b else [f"{path}: {str(a)[:80]} != {str(b)[:80]}"]


def read(path: Path) -> Any:
    return without_wall_clock(json.loads(path.read_text()))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument(
        "--until-stage",
        action="store_true",
        help="compare only the stages whose eval JSON both runs wrote, and no state.json",
    )
    args = parser.parse_args()
    names = sorted(p.name for p in (args.before / "eval").glob("*.json"))
    after = sorted(p.name for p in (args.after / "eval").glob("*.json"))
    problems = []
    if args.until_stage:
        names = [n for n in names if n in after]
    elif names != after:
        problems.append(f"eval files differ: {names} against {after}")
    files = [f"eval/{n}" for n in names] + ([] if args.until_stage else ["state.json"])
    for name in files:
        found = differences(read(args.before / name), read(args.after / name))
        print(f"{name}: {'identical' if not found else f'{len(found)} differences'}")
        problems += [f"{name}{d}" for d in found]
    for line in problems[:40]:
        print("  ", line)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
