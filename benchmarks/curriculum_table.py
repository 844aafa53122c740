"""The curriculum against the paper's way (Table 3), over seeds, on fresh held-out tracks.

    python benchmarks/curriculum_table.py configs/full.yaml configs/paper_acceleration.yaml \
        --seeds 0 1 2 --jobs 2

Each (config, seed) is a `curriculum run CONFIG --seed N` into runs/<name>_seed<N> (finished
runs are reused, so an interrupted sweep continues). The final policy (the run's last
checkpoint) is then evaluated on 10 tracks seeded 1_000_001_000.., which neither training nor
the stages' promotion and best-checkpoint choices saw (those used the tracks from 1e9). Per
seed: wall-clock, how each stage ended, and the final policy's metrics; then the median and
range over seeds. The markdown it prints is what docs/results.md shows.

Where the last stage evaluated on entry (configs/full.yaml), its entry weights
(checkpoints/<stage>.entry.pt) are evaluated on the same test tracks, for the stage's lap-time
gain (1 - final / entry mean lap), and the two lap-time anchors of agents/classical.py
(`curriculum eval CONFIG --controller constant_speed|curvature_planner`) are driven on them
as well, with the lap-time goals of issue 16 checked against the best constant speed.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from seed_runs import TEST_SEED, evaluate, fmt, print_table, train

from curriculum.config import load_config

KEYS = [
    ("wall-clock (s)", "elapsed_s", "{:.0f}"),
    ("off-road", "off_road_episodes", "{:.0f}"),
    ("stalled", "stalled_episodes", "{:.0f}"),
    ("laps completed", "lap_completion_rate", "{:.0%}"),
    ("avg CTE", "avg_cte", "{:.3f}"),
    ("CTE variance", "cte_variance", "{:.3f}"),
    ("reward/step", "avg_reward_per_step", "{:.2f}"),
    ("mean speed", "mean_speed", "{:.1f}"),
    ("mean lap (s)", "mean_lap_time_s", "{:.2f}"),
    ("median lap (s)", "median_lap_time_s", "{:.2f}"),
    ("fastest lap (s)", "min_lap_time_s", "{:.1f}"),
    ("slowest lap (s)", "max_lap_time_s", "{:.1f}"),
    ("stage entry lap (s)", "entry_lap_time_s", "{:.2f}"),
    ("gain on entry", "lap_time_gain", "{:.1%}"),
]
ANCHORS = ("constant_speed", "curvature_planner")


def run_seed(config: Path, seed: int) -> dict:
    name = load_config(config).name
    run_dir = Path("runs") / f"{name}_seed{seed}"
    state = train(config, seed, run_dir)
    final = evaluate(run_dir, run_dir / "final_test.json", "--episodes", "10")
    stages = []
    for c in state["completed_stages"]:
        how = "criteria" if c["reason"].startswith("all criteria") else "budget"
        handed = c.get("handed_over", "last")
        handed = "" if handed == "last" else f", handed over its {handed}"
        stages.append(f"{c['stage']}: {how} @ {c['stage_steps']:,}{handed}")
    first = json.loads((run_dir / "eval" / f"{state['completed_stages'][0]['stage']}.json")
                       .read_text())  # fmt: skip
    last = state["completed_stages"][-1]["stage"]
    entry_pt = run_dir / "checkpoints" / f"{last}.entry.pt"
    if entry_pt.is_file():
        entry = evaluate(entry_pt, run_dir / "entry_test.json", "--episodes", "10")
        final["entry_lap_time_s"] = entry["mean_lap_time_s"]
        if entry["mean_lap_time_s"] and final["mean_lap_time_s"]:
            final["lap_time_gain"] = 1.0 - final["mean_lap_time_s"] / entry["mean_lap_time_s"]
    return {
        "config": name,
        "seed": seed,
        "elapsed_s": state["elapsed_s"],
        "stages": "; ".join(stages),
        "first_stage_mean_speed": first["mean_speed"],
        **final,
    }


def anchor(config: Path, name: str) -> dict:
    out = Path("runs") / f"{load_config(config).name}_{name}.json"
    target = ("--controller", name, "--episodes", "10")
    return {"seed": name, **evaluate(config, out, *target)}


def lap_goals(rows: list[dict], constant: dict) -> str:
    """Issue 16's lap-time goals against the best constant speed, in words."""
    import statistics

    laps = [r["mean_lap_time_s"] for r in rows]
    if any(lap is None for lap in laps):
        return "some seed completed no lap: the lap-time goals are not met"
    best = constant["mean_lap_time_s"]
    median, worst = statistics.median(laps), max(laps)
    gains = [r.get("lap_time_gain") for r in rows]
    return (
        f"median seed {median:.2f} s against the best constant speed's {best:.2f} s "
        f"({median / best - 1:+.1%}); slowest seed {worst / best - 1:+.1%} (goal <= +5%); "
        "last stage's gain on entry per seed: "
        + ", ".join("-" if g is None else f"{g:.1%}" for g in gains)
        + " (goal >= 10%)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("configs", type=Path, nargs="+")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--jobs", type=int, default=1, help="runs trained at once")
    args = parser.parse_args()
    jobs = [(c, s) for c in args.configs for s in args.seeds]
    with ThreadPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(lambda job: run_seed(*job), jobs))
    for config in args.configs:
        name = load_config(config).name
        mine = [r for r in rows if r["config"] == name]
        print(f"\n{name}: {len(mine)} seeds, final policy on tracks {TEST_SEED}..+9\n")
        print_table(mine, KEYS)
        anchors = []
        if load_config(config).stages[-1].kind == "full_acceleration":
            anchors = [anchor(config, a) for a in ANCHORS]
            for a in anchors:
                cells = [fmt(f, a.get(k)) if k != "elapsed_s" else "-" for _, k, f in KEYS]
                print(f"| {a['seed']} | " + " | ".join(cells) + " |")
        print()
        if anchors:
            print(f"Lap-time goals: {lap_goals(mine, anchors[0])}\n")
        for r in mine:
            print(f"- seed {r['seed']}: {r['stages']}; first stage's mean speed "
                  f"{r['first_stage_mean_speed']:.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
