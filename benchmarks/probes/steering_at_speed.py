"""How well a masked-stage actor steers at one constant target speed, or at targets drawn
from a range as its stage draws them.

    python benchmarks/probes/steering_at_speed.py runs/full/checkpoints/masked_acceleration.pt \
        --speed 85
    python benchmarks/probes/steering_at_speed.py <masked_acceleration.pt> --speed-range 70 80 \
        --episodes 10

For each checkpoint of a masked_acceleration stage: the noise-free actor steers while that
stage's speed controller holds --speed rad/s (no target changes), or follows targets drawn
from --speed-range and redrawn at the stage's ``speed_change_prob`` (what the masked stage's
``eval_task: {speed_range: ...}`` evaluates), on --episodes of the
evaluation tracks from 1e9 (not the test tracks). It prints the average and largest |CTE|
(world units), the episodes off road and the mean lap. The last stage starts from this
steering and drives faster than the masked stage did, so this is the steering it inherits
there (why a masked stage at 50-85 rad/s was tried; 2026-12-17).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from curriculum.evaluate import EvalTarget
from curriculum.stage_env import stage_env_fn
from tasks.evaluation import EVAL_SEED_BASE


def probe(path: Path, speeds: tuple[float, float], episodes: int, redrawn: bool) -> str:
    target = EvalTarget.open(path)  # the checkpoint's agent and its own stage
    stage = target.stage
    if stage.kind != "masked_acceleration":
        raise SystemExit(f"{path}: a {stage.kind} checkpoint; this probe needs masked_acceleration")
    task = {**stage.task, "speed_range": list(speeds)}
    if not redrawn:
        task["speed_change_prob"] = 0.0
    held = stage.model_copy(update={"task": task})
    target = dataclasses.replace(target, env_fn=stage_env_fn(held, target.config.layout))
    m, _ = target.evaluate(list(range(EVAL_SEED_BASE, EVAL_SEED_BASE + episodes)))
    lap = m["mean_lap_time_s"]
    return (
        f"{path} at {'-'.join(f'{v:g}' for v in dict.fromkeys(speeds))} rad/s: "
        f"avg CTE {m['avg_cte']:.3f}, max {m['max_cte']:.2f}, "
        f"reward per step {m['avg_reward_per_step']:.3f}, "
        f"off road {m['off_road_episodes']} of {episodes}, mean lap "
        + ("-" if lap is None else f"{lap:.2f} s")
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", type=Path, nargs="+")
    speed = parser.add_mutually_exclusive_group()
    speed.add_argument("--speed", type=float, default=85.0, help="target wheel speed, rad/s")
    speed.add_argument(
        "--speed-range", type=float, nargs=2, metavar=("LO", "HI"),
        help="targets drawn from [LO, HI] rad/s, redrawn as the stage redraws them",
    )  # fmt: skip
    parser.add_argument("--episodes", type=int, default=4)
    args = parser.parse_args()
    speeds = tuple(args.speed_range) if args.speed_range else (args.speed, args.speed)
    for path in args.checkpoints:
        print(probe(path, speeds, args.episodes, args.speed_range is not None), flush=True)


if __name__ == "__main__":
    main()
