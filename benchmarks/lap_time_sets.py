"""Lap-time runs on several sets of held-out test tracks, seed by seed, against issue 16's goals.

For each set: every run's final policy (mean lap over completed laps, the gain over its last
stage's entry weights, average CTE, episodes off road), the median seed, the two classical
anchors on the same tracks, and which goals hold.

    python benchmarks/lap_time_sets.py runs/full_last_seed* \
        --sets 1000005000 1000001000 1000002000 1000003000 1000004000

Each run's tests are cached in its directory as `curriculum report --test-seed` keeps them
(``final_test_<seed>.json``, ``entry_test_<seed>.json``; ``final_test.json`` for the default set),
the anchors' under ``--out``/controllers, so a second call drives nothing again.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from curriculum.experiments.report import controller_rows
from curriculum.experiments.run_groups import collect_runs
from tasks.metrics import dnf


def goals(
    rows: list[dict], constant: float | None, planner: float | None
) -> list[tuple[str, bool, str]]:
    """(goal, held, figures) for one set; ``rows`` one dict per seed (lap, gain, cte, off, laps).
    A lap time is None where not every lap was completed (a DNF): it meets no time goal, and an
    anchor's DNF leaves the goals against it unmet."""
    laps = [r["lap"] for r in rows]
    done = [lap for lap in laps if lap is not None]
    median = statistics.median(done) if len(done) == len(laps) else None
    worst_off = max(r["off"] for r in rows)
    slowest = max(done) if len(done) == len(laps) else None
    gains = [r["gain"] for r in rows]

    def s(value: float | None) -> str:
        return "DNF" if value is None else f"{value:.2f} s"

    def at_most(a: float | None, b: float | None) -> bool:
        return a is not None and b is not None and a <= b

    return [
        (
            "0 off road, every lap, every seed",
            worst_off == 0 and all(r["laps"] == 1.0 for r in rows),
            ", ".join(f"seed {r['seed']}: {r['off']} off" for r in rows if r["off"]) or "none off",
        ),
        (
            "average CTE <= 0.5, every seed",
            max(r["cte"] for r in rows) <= 0.5,
            f"{min(r['cte'] for r in rows):.3f} to {max(r['cte'] for r in rows):.3f}",
        ),
        (
            "median seed at or below the constant speed",
            at_most(median, constant),
            f"{s(median)} against {s(constant)}",
        ),
        (
            "no seed over 5% slower than the constant speed",
            at_most(slowest, None if constant is None else 1.05 * constant),
            f"slowest {s(slowest)} against {s(None if constant is None else 1.05 * constant)}",
        ),
        (
            "moonshot: median at or below the curvature planner",
            at_most(median, planner),
            f"{s(median)} against {s(planner)}",
        ),
        (
            "the last stage >= 10% faster than its entry, every seed",
            all(g is not None and g >= 0.10 for g in gains),
            "from " + (f"{min(gains):+.1%}" if None not in gains else "a DNF (no gain)"),
        ),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="finished lap-time run directories")
    parser.add_argument("--sets", nargs="+", type=int, required=True, help="first track of each")
    parser.add_argument("--out", type=Path, default=Path("reports/lap_time_sets"))
    args = parser.parse_args()
    groups = collect_runs(args.runs)
    if len(groups) != 1:
        raise SystemExit(f"give the runs of one config; these are {', '.join(groups)}")
    ((label, runs),) = groups.items()
    header = ["seed", *(f"set from {s}" for s in args.sets)]
    table: dict[str, list[str]] = {str(r.seed): [] for r in runs}
    anchors: dict[str, list[str]] = {"constant speed": [], "curvature planner": []}
    medians, verdicts = [], []
    for first in args.sets:
        rows = []
        runs = collect_runs(args.runs)[label]  # fresh records: each caches its own test
        for run in runs:
            run.test_seed = first
            final = run.final_test()
            row = {
                "seed": run.seed,
                "lap": final["mean_lap_time_s"],
                "gain": run.lap_time_gain(),
                "cte": final["avg_cte"],
                "off": final["off_road_episodes"],
                "laps": final["lap_completion_rate"],
            }
            rows.append(row)
            lap = dnf(final) if row["lap"] is None else f"{row['lap']:.2f} s"
            gain = "-" if row["gain"] is None else f"{row['gain']:+.1%}"
            off = f", **{row['off']} off road**" if row["off"] else ""
            table[str(run.seed)].append(f"{lap}, {gain}, {row['cte']:.3f}{off}")
        tracks = runs[0].final_test()["seeds"]
        beside = controller_rows({label: runs}, args.out, {label: tracks})[label]
        by_name = {name.split(" ")[0]: m for name, m in beside.items()}
        constant = by_name["constant_speed"]["mean_lap_time_s"]
        planner = by_name["curvature_planner"]["mean_lap_time_s"]
        for key, name in (
            ("constant speed", "constant_speed"),
            ("curvature planner", "curvature_planner"),
        ):
            m = by_name[name]
            off = f", **{m['off_road_episodes']} off road**" if m["off_road_episodes"] else ""
            lap = dnf(m) if m["mean_lap_time_s"] is None else f"{m['mean_lap_time_s']:.2f} s"
            anchors[key].append(f"{lap}, {m['avg_cte']:.3f}{off}")
        # A median over the seeds only where every seed completed every lap: a DNF is no time.
        done = [r["lap"] for r in rows if r["lap"] is not None]
        dnfs = len(rows) - len(done)
        medians.append(f"{statistics.median(done):.2f} s" if not dnfs else f"DNF ({dnfs} seeds)")
        verdicts.append((tracks, goals(rows, constant, planner)))
    print(
        f"{label}, {len(runs)} seeds: mean lap (only where every lap was completed, else DNF "
        "with the count), gain over the entry (same tracks), avg CTE\n"
    )
    print("| " + " | ".join(header) + " |")
    print("|" + " --- |" * len(header))
    for seed, cells in table.items():
        print(f"| {seed} | " + " | ".join(cells) + " |")
    print("| median | " + " | ".join(medians) + " |")
    for key, cells in anchors.items():
        print(f"| {key} | " + " | ".join(cells) + " |")
    for tracks, held in verdicts:
        print(f"\nGoals on tracks {tracks[0]}..{tracks[-1]}:\n")
        print("| goal | held | figures |\n| --- | --- | --- |")
        for goal, ok, figures in held:
            print(f"| {goal} | {'**met**' if ok else '**not met**'} | {figures} |")


if __name__ == "__main__":
    main()
