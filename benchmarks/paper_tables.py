"""Tables 1 and 2 of the paper, re-run over seeds, with the classical controller beside them.

    python benchmarks/paper_tables.py configs/paper_fixed_speed.yaml --seeds 0 1 2 3 4
    python benchmarks/paper_tables.py configs/paper_sampled_speed.yaml --seeds 0 1 2 3 4 --jobs 2

Each seed is a separate `curriculum run CONFIG --seed N` into runs/<name>_seed<N> (existing
finished runs are reused, so an interrupted sweep continues). Reported per seed: environment
steps until an evaluation first reached reward per step >= 9.8 with no episode off road (the
paper's log: about 24,000 at fixed speed), wall-clock, and the final policy's metrics on 10
fresh tracks seeded 1_000_001_000.., which neither training (seeds below 1e9) nor the run's
evaluations (the tracks from 1e9, on which a `hand_over: best` stage picks the weights it
ends with) saw; then the median and range over seeds, and the tuned PID controller on the
same tracks. Beside it, the last evaluation during training (on the tracks from 1e9), which
shows how far the last weights had drifted from the ones handed over. The markdown tables it
prints are what docs/results.md shows.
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
LAST_KEYS = [
    ("env steps", "steps", "{:,.0f}"),
    ("avg CTE", "avg_cte", "{:.3f}"),
    ("CTE variance", "cte_variance", "{:.3f}"),
    ("reward/step", "avg_reward_per_step", "{:.3f}"),
    ("off-road episodes", "off_road_episodes", "{:.0f}"),
]


def run_seed(config: Path, name: str, seed: int) -> tuple[dict, dict]:
    run_dir = Path("runs") / f"{name}_seed{seed}"
    state = train(config, seed, run_dir)
    final = evaluate(run_dir, run_dir / "final_test.json")
    scalars = eval_log(run_dir / "tb")
    reward, off_road = scalars["avg_reward_per_step"], scalars["off_road_episodes"]
    passed = [s for s in sorted(reward) if reward[s] >= 9.8 and off_road.get(s, 1) == 0]
    last = max(reward)
    row = {
        "seed": seed,
        "steps_to_threshold": passed[0] if passed else None,
        "elapsed_s": state["elapsed_s"],
        **final,
    }
    last_row = {
        "seed": seed,
        "steps": last,
        "handed_over": state["completed_stages"][-1].get("handed_over", "last"),
        **{k: v[last] for k, v in scalars.items()},
    }
    return row, last_row


def eval_log(tb_dir: Path) -> dict[str, dict[int, float]]:
    """The run's evaluations from TensorBoard: {metric: {env step: value}}."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0})
    events.Reload()
    keys = ("avg_reward_per_step", "off_road_episodes", "avg_cte", "cte_variance")
    return {k: {e.step: e.value for e in events.Scalars(f"eval/{k}")} for k in keys}


def classical(config: Path) -> dict:
    out = Path("runs") / f"{config.stem}_pid.json"
    cli("eval", str(config), "--controller", "pid", "--seed", str(TEST_SEED), "--json", str(out))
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
    rows, last_rows = [r for r, _ in pairs], [b for _, b in pairs]
    pid = classical(args.config)

    print(f"\n{name}: {len(rows)} seeds, final policy on tracks {TEST_SEED}..+9, this machine\n")
    print_table(rows, KEYS, never=("steps_to_threshold",))
    print(
        "| PID controller | - | - | "
        + " | ".join(fmt(f, pid.get(k)) for _, k, f in KEYS[2:])
        + " |"
    )
    print("\nThe last evaluation during training (tracks from 1e9) and what the run handed over:\n")
    print_table(last_rows, LAST_KEYS)
    print()
    for r in last_rows:
        print(f"- seed {r['seed']}: handed over its {r['handed_over']}")
    reached = sum(r["steps_to_threshold"] is not None for r in rows)
    print(
        f"\n{reached}/{len(rows)} seeds reached the threshold; seeds with an off-road episode "
        f"at the end: {sum(r['off_road_episodes'] > 0 for r in rows)}"
    )


if __name__ == "__main__":
    main()
