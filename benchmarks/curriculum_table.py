"""The curriculum against the paper's way (Table 3), over seeds, on fresh held-out tracks.

    python benchmarks/curriculum_table.py configs/full.yaml configs/paper_acceleration.yaml \
        --seeds 0 1 2 --jobs 2

Each (config, seed) is a `curriculum run CONFIG --seed N` into runs/<name>_seed<N> (finished
runs are reused, so an interrupted sweep continues). The final policy (the run's last
checkpoint) is then evaluated on 10 tracks seeded 1_000_001_000.., which neither training nor
the stages' promotion and best-checkpoint choices saw (those used the tracks from 1e9). Per
seed: wall-clock, how each stage ended, and the final policy's metrics; then the median and
range over seeds. The markdown it prints is what docs/results.md shows.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from seed_runs import TEST_SEED, evaluate, print_table, train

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
    ("lap time (s)", "mean_lap_time_s", "{:.1f}"),
]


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
    return {
        "config": name,
        "seed": seed,
        "elapsed_s": state["elapsed_s"],
        "stages": "; ".join(stages),
        "first_stage_mean_speed": first["mean_speed"],
        **final,
    }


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
        print()
        for r in mine:
            print(f"- seed {r['seed']}: {r['stages']}; first stage's mean speed "
                  f"{r['first_stage_mean_speed']:.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
