"""Shared by the seed-sweep benchmarks: train-or-reuse a run, evaluate it, print the table.

The benchmarks are scripts (``python benchmarks/<name>.py``), so this module is imported as a
sibling, from the script's own directory.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
from pathlib import Path

from curriculum.config import load_config

TEST_SEED = 1_000_001_000
"""First of the fresh test tracks: training used seeds below 1e9, promotion and best-checkpoint
choices the tracks from 1e9, so results are reported from here."""

Key = tuple[str, str, str]  # (column label, metrics key, format)


def cli(*args: str) -> None:
    """``curriculum ARGS...`` in a subprocess, its output dropped; raises if it fails."""
    cmd = [sys.executable, "-m", "curriculum.cli", *args]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def train(config: Path, seed: int, run_dir: Path) -> dict:
    """``curriculum run CONFIG --seed N`` into ``run_dir`` unless it already finished there with
    the same resolved config (so an interrupted sweep continues, and an edited config is
    re-run rather than reported from stale runs); returns its state.json."""
    state_file = run_dir / "state.json"
    done = (
        state_file.is_file()
        and json.loads(state_file.read_text())["status"] == "finished"
        and load_config(run_dir / "config.yaml") == load_config(config, {"seed": seed})
    )
    if not done:
        cli("run", str(config), "--seed", str(seed), "--run-dir", str(run_dir), "--overwrite")
    return json.loads(state_file.read_text())


def evaluate(target: Path, out: Path, *args: str) -> dict:
    """``curriculum eval TARGET --seed TEST_SEED --json OUT ARGS...``; returns the JSON."""
    cli("eval", str(target), "--seed", str(TEST_SEED), "--json", str(out), *args)
    return json.loads(out.read_text())


def fmt(key_fmt: str, value: float | None) -> str:
    return "-" if value is None else key_fmt.format(value)


def median_range(values: list[float | None], key_fmt: str, never: bool = False) -> str:
    """ "median (min-max)" of the values. None values are left out, or with ``never`` count as
    infinitely large and print as 'never' (a seed that never reached a threshold)."""
    if never:
        values = [float("inf") if v is None else v for v in values]
    values = sorted(v for v in values if v is not None)
    if not values:
        return "-"

    def cell(v: float) -> str:
        return "never" if v == float("inf") else fmt(key_fmt, v)

    return f"{cell(statistics.median(values))} ({cell(values[0])}-{cell(values[-1])})"


def print_table(
    rows: list[dict], keys: list[Key], never: tuple[str, ...] = (), ranges: bool = True
) -> None:
    """A markdown table, one row per seed, then the median with its range (``ranges``) or the
    median alone. Keys in ``never`` treat None as 'never' (see :func:`median_range`)."""
    print("| seed | " + " | ".join(label for label, _, _ in keys) + " |")
    print("|" + "---|" * (len(keys) + 1))
    for r in rows:
        print(f"| {r['seed']} | " + " | ".join(fmt(f, r.get(k)) for _, k, f in keys) + " |")
    if ranges:
        cells = [median_range([r.get(k) for r in rows], f, k in never) for _, k, f in keys]
        print("| median (range) | " + " | ".join(cells) + " |")
        return
    medians = [statistics.median(r[k] for r in rows) for _, k, _ in keys]
    print(
        "| median | "
        + " | ".join(fmt(f, m) for (_, _, f), m in zip(keys, medians, strict=True))
        + " |"
    )
