"""Tables 1 and 2 of the paper, re-run over seeds, with the classical controller beside them.

    python benchmarks/paper_tables.py configs/paper_fixed_speed.yaml --seeds 0 1 2 3 4
    python benchmarks/paper_tables.py configs/paper_sampled_speed.yaml --seeds 0 1 2 3 4 --jobs 2

Each seed is a separate `curriculum run CONFIG --seed N` into runs/<name>_seed<N> (existing
finished runs are reused, so an interrupted sweep continues). Reported per seed: environment
steps until an evaluation first reached reward per step >= 9.8 with no episode off road (the
paper's log: about 24,000 at fixed speed), wall-clock, and the final policy's metrics on the
config's held-out evaluation tracks; then the median and range over seeds, and the tuned PID
controller on the same tracks. The markdown table it prints is what docs/results.md shows.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from seed_runs import TEST_SEED, cli, evaluate, fmt, print_table, train

from curriculum.config import load_config

KEYS = [
    ("steps to threshold", "steps_to_threshold", "{:,.0f}"),
    ("wall-clock (s)", "elapsed_s", "{:.0f}"),
    ("CTE variance", "cte_variance", "{:.3f}"),
    ("avg reward", "avg_reward", "{:.0f}"),
    ("reward/step", "avg_reward_per_step", "{:.3f}"),
    ("tile reward", "avg_tile_reward", "{:.2f}"),
    ("avg CTE", "avg_cte", "{:.3f}"),
    ("off-road episodes", "off_road_episodes", "{:.0f}"),
    ("lap completion", "lap_completion_rate", "{:.0%}"),
]


def run_seed(config: Path, name: str, seed: int) -> tuple[dict, dict]:
    run_dir = Path("runs") / f"{name}_seed{seed}"
    state = train(config, seed, run_dir)
    final = json.loads((run_dir / "eval" / f"{state['stage']}.json").read_text())
    first = first_threshold_step(run_dir / "tb")
    best = evaluate(run_dir, run_dir / "best_test.json", "--best")
    row = {"seed": seed, "steps_to_threshold": first, "elapsed_s": state["elapsed_s"], **final}
    return row, {"seed": seed, **best}


def first_threshold_step(tb_dir: Path) -> int | None:
    """Env steps of the first evaluation with reward/step >= 9.8 and no episode off road."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0})
    events.Reload()
    reward = {e.step: e.value for e in events.Scalars("eval/avg_reward_per_step")}
    off_road = {e.step: e.value for e in events.Scalars("eval/off_road_episodes")}
    passed = [s for s in sorted(reward) if reward[s] >= 9.8 and off_road.get(s, 1) == 0]
    return passed[0] if passed else None


def classical(config: Path) -> dict:
    out = Path("runs") / f"{config.stem}_pid.json"
    cli("eval", str(config), "--controller", "pid", "--json", str(out))
    return json.loads(out.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", type=Path)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--jobs", type=int, default=1, help="seeds trained at once")
    args = parser.parse_args()
    name = load_config(args.config).name
    with ThreadPoolExecutor(args.jobs) as pool:
        pairs = list(pool.map(lambda s: run_seed(args.config, name, s), args.seeds))
    rows, best_rows = [r for r, _ in pairs], [b for _, b in pairs]
    pid = classical(args.config)

    print(f"\n{name}: {len(rows)} seeds, held-out tracks, this machine\n")
    print_table(rows, KEYS, never=("steps_to_threshold",))
    print(
        "| PID controller | - | - | "
        + " | ".join(fmt(f, pid.get(k)) for _, k, f in KEYS[2:])
        + " |"
    )
    print(
        f"\nEach seed's best checkpoint (chosen on the evaluation tracks) on fresh tracks "
        f"{TEST_SEED}..{TEST_SEED + 9}:\n"
    )
    print_table(best_rows, KEYS[2:], ranges=False)
    reached = sum(r["steps_to_threshold"] is not None for r in rows)
    print(
        f"\n{reached}/{len(rows)} seeds reached the threshold; seeds with an off-road episode "
        f"at the end: {sum(r['off_road_episodes'] > 0 for r in rows)}"
    )


if __name__ == "__main__":
    main()
