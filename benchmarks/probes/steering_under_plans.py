"""How fast a learned steering can be driven: its actor steers, a classical plan drives gas/brake.

    python benchmarks/probes/steering_under_plans.py runs/full/checkpoints/latest.pt
    python benchmarks/probes/steering_under_plans.py CHECKPOINT --speeds 62 66 70 74 78
    python benchmarks/probes/steering_under_plans.py CHECKPOINT --planner-tops 78 82 86

``--planner-tops`` adds the tuned curvature planner with its top speed lowered to each value
(rad/s; its floor no higher than the top): how fast the steering can go when the speed
varies along the lap as a planner's does, at a lower top speed.

For a checkpoint of an acceleration stage: its actor's steering (noise-free) with the
speed-tracking controller of `curriculum eval --controller` on gas and brake, following each
constant target wheel speed (rad/s) and the tuned curvature planner, on the evaluation tracks
from 1e9 (not the test tracks). It answers whether the last stage's lap time is held back by
the steering it inherits (does it leave the road when driven faster?) or by what TD3 learns
for gas and brake. The reward per step is the stage's own.
"""

from __future__ import annotations

import argparse
import dataclasses

from agents.classical import TUNED_SPEED_PLANS, ConstantSpeedPlan
from curriculum.evaluate import EvalTarget, classical_driver
from tasks.evaluation import evaluate
from tasks.metrics import compute_metrics

COLUMNS = ("off_road_episodes", "lap_completion_rate", "mean_lap_time_s", "avg_cte", "max_cte")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--speeds", type=float, nargs="+", default=[62, 66, 70, 74, 78])
    parser.add_argument("--planner-tops", type=float, nargs="*", default=[])
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()

    target = EvalTarget.open(args.checkpoint)
    if target.stage.speed_mode != "acceleration":
        raise SystemExit(f"{args.checkpoint}: not an acceleration stage's checkpoint")
    # row label -> (the anchor whose driver follows the plan, the plan)
    plans = {f"constant {v:g} rad/s": ("constant_speed", ConstantSpeedPlan(v)) for v in args.speeds}
    tuned = TUNED_SPEED_PLANS["curvature_planner"]
    plans["curvature planner (tuned)"] = ("curvature_planner", tuned)
    for top in args.planner_tops:
        plan = dataclasses.replace(tuned, top_speed=top, floor=min(tuned.floor, top))
        plans[f"curvature planner, top {top:g} rad/s"] = ("curvature_planner", plan)
    first = target.config.eval.seed  # the run's evaluation tracks, from 1e9
    seeds = list(range(first, first + args.episodes))
    print(f"| gas/brake | {' | '.join(COLUMNS)} | avg_reward_per_step |")
    print("| --- " * (len(COLUMNS) + 2) + "|")
    for name, (controller, plan) in plans.items():
        _, env_fn, _ = classical_driver(target.stage, target.config.layout, controller, plan)
        m = compute_metrics(evaluate(target.policy, seeds, env_fn))
        cells = " | ".join(f"{m[k]:.3g}" for k in (*COLUMNS, "avg_reward_per_step"))
        print(f"| {name} | {cells} |", flush=True)


if __name__ == "__main__":
    main()
