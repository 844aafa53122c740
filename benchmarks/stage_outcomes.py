"""Seed-by-seed table of finished curriculum runs: how the masked and last stages ended, and the
final policy on the test tracks, for runs whose configs today's loader refuses (so that
`curriculum report` cannot read them), such as the learner review's "before" runs.

    python benchmarks/stage_outcomes.py before=/work/before19/runs after=/work/sweep2/runs \
        --name full --seeds 0-4

Reads ``<dir>/<name>_seed<N>/state.json`` and ``final_test.json`` (what `curriculum eval
--json` wrote for the test tracks) and prints a markdown table, with a median row per label.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from curriculum.scheduler import CRITERIA_HELD
from tasks.metrics import dnf


def stage_end(state: dict, stage: str) -> str:
    """'criteria @ N' or 'budget @ N' (stage steps) for ``stage`` of a finished run."""
    for done in state["completed_stages"]:
        if done["stage"] == stage:
            how = "criteria" if done.get("reason", "").startswith(CRITERIA_HELD) else "budget"
            return f"{how} @ {done['stage_steps']:,}"
    return "-"


def lap_cell(final: dict) -> str:
    """The mean lap, or DNF (k/n) where not every lap was completed."""
    lap = final["mean_lap_time_s"]
    return dnf(final) if lap is None else f"{lap:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("groups", nargs="+", metavar="LABEL=DIR", help="runs' parent folder")
    parser.add_argument("--name", default="full", help="the config's name (run dirs NAME_seedN)")
    parser.add_argument("--seeds", default="0-4", help="first-last, inclusive")
    parser.add_argument("--stages", nargs=2, default=["masked_acceleration", "full_acceleration"])
    args = parser.parse_args()
    first, last = (int(x) for x in args.seeds.split("-"))
    groups = [g.split("=", 1) for g in args.groups]
    if any(len(g) != 2 for g in groups):
        parser.error("each group is LABEL=DIR")
    cols = ["avg_cte", "cte_variance", "off_road_episodes", "lap_completion_rate"]
    print(
        f"| seed | version | {args.stages[0]} ended | {args.stages[1]} ended | avg CTE | "
        "CTE variance | off road | laps | mean lap (s) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    finals: dict[str, list[dict]] = {label: [] for label, _ in groups}
    for seed in range(first, last + 1):
        for label, root in groups:
            run = Path(root) / f"{args.name}_seed{seed}"
            state = json.loads((run / "state.json").read_text())
            final = json.loads((run / "final_test.json").read_text())
            finals[label].append(final)
            values = [final[c] for c in cols]
            print(
                f"| {seed} | {label} | {stage_end(state, args.stages[0])} | "
                f"{stage_end(state, args.stages[1])} | {values[0]:.3f} | {values[1]:.3f} | "
                f"{values[2]} | {values[3]:.0%} | {lap_cell(final)} |"
            )
    for label, rows in finals.items():
        med = {c: statistics.median(r[c] for r in rows) for c in cols}
        laps = [r["mean_lap_time_s"] for r in rows]
        dnfs = sum(lap is None for lap in laps)  # a DNF is no time: no median over it
        lap = f"{statistics.median(laps):.2f}" if not dnfs else f"DNF ({dnfs} seeds)"
        print(
            f"| median | {label} | | | {med['avg_cte']:.3f} | {med['cte_variance']:.3f} | "
            f"{med['off_road_episodes']:.0f} | {med['lap_completion_rate']:.0%} | {lap} |"
        )


if __name__ == "__main__":
    main()
