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
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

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


def run_seed(config: Path, name: str, seed: int) -> dict:
    run_dir = Path("runs") / f"{name}_seed{seed}"
    state_file = run_dir / "state.json"
    done = state_file.is_file() and json.loads(state_file.read_text())["status"] == "finished"
    if not done:
        cmd = [
            sys.executable,
            "-m",
            "curriculum.cli",
            "run",
            str(config),
            "--seed",
            str(seed),
            "--run-dir",
            str(run_dir),
            "--overwrite",
        ]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    state = json.loads(state_file.read_text())
    stage = state["stage"]
    final = json.loads((run_dir / "eval" / f"{stage}.json").read_text())
    first = first_threshold_step(run_dir / "tb")
    best = evaluate_checkpoint(run_dir, best=True)
    row = {"seed": seed, "steps_to_threshold": first, "elapsed_s": state["elapsed_s"], **final}
    return row, {"seed": seed, **best}


TEST_SEED = 1_000_001_000  # fresh held-out tracks: the best checkpoint was chosen on 1e9..


def evaluate_checkpoint(run_dir: Path, best: bool) -> dict:
    out = run_dir / ("best_test.json" if best else "final_test.json")
    cmd = [
        sys.executable,
        "-m",
        "curriculum.cli",
        "eval",
        str(run_dir),
        "--seed",
        str(TEST_SEED),
        "--json",
        str(out),
    ] + (["--best"] if best else [])
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())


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
    cmd = [
        sys.executable,
        "-m",
        "curriculum.cli",
        "eval",
        str(config),
        "--controller",
        "pid",
        "--json",
        str(out),
    ]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())


def print_rows(rows: list[dict], keys) -> None:
    print("| seed | " + " | ".join(label for label, _, _ in keys) + " |")
    print("|" + "---|" * (len(keys) + 1))
    for r in rows:
        print(f"| {r['seed']} | " + " | ".join(fmt(f, r.get(k)) for _, k, f in keys) + " |")
    medians = [statistics.median(r[k] for r in rows) for _, k, _ in keys]
    print(
        "| median | "
        + " | ".join(fmt(f, m) for (_, _, f), m in zip(keys, medians, strict=True))
        + " |"
    )


def fmt(key_fmt: str, value) -> str:
    return "-" if value is None else key_fmt.format(value)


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
    print("| seed | " + " | ".join(label for label, _, _ in KEYS) + " |")
    print("|" + "---|" * (len(KEYS) + 1))
    for r in rows:
        print(f"| {r['seed']} | " + " | ".join(fmt(f, r.get(k)) for _, k, f in KEYS) + " |")
    summary = []
    for _, key, f in KEYS:
        if key == "steps_to_threshold":  # a seed that never got there counts as infinitely slow
            steps = sorted(r[key] if r[key] is not None else float("inf") for r in rows)
            med = statistics.median(steps)
            summary.append(
                f"{fmt(f, med) if med != float('inf') else 'never'} "
                f"({fmt(f, steps[0]) if steps[0] != float('inf') else 'never'}-"
                f"{fmt(f, steps[-1]) if steps[-1] != float('inf') else 'never'})"
            )
            continue
        values = [r[key] for r in rows if r.get(key) is not None]
        if not values:
            summary.append("-")
            continue
        med = statistics.median(values)
        summary.append(f"{fmt(f, med)} ({fmt(f, min(values))}-{fmt(f, max(values))})")
    print("| median (range) | " + " | ".join(summary) + " |")
    print(
        "| PID controller | - | - | "
        + " | ".join(fmt(f, pid.get(k)) for _, k, f in KEYS[2:])
        + " |"
    )
    print(
        f"\nEach seed's best checkpoint (chosen on the evaluation tracks) on fresh tracks "
        f"{TEST_SEED}..{TEST_SEED + 9}:\n"
    )
    print_rows(best_rows, KEYS[2:])
    reached = sum(r["steps_to_threshold"] is not None for r in rows)
    print(
        f"\n{reached}/{len(rows)} seeds reached the threshold; seeds with an off-road episode "
        f"at the end: {sum(r['off_road_episodes'] > 0 for r in rows)}"
    )


if __name__ == "__main__":
    main()
