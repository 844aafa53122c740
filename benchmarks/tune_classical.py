"""Grid-search the classical controllers of ``agents.classical`` on TRAINING tracks only.

    python benchmarks/tune_classical.py --mode both      # both speed modes, about 3 min on 2 cores
    python benchmarks/tune_classical.py --mode fixed     # speed_mode="fixed" only
    python benchmarks/tune_classical.py --mode sampled   # speed_mode="sampled" only
    python benchmarks/tune_classical.py --heldout        # TUNED_GAINS on the held-out tracks
    python benchmarks/tune_classical.py --mode anchors   # the lap-time anchors' speed plans
    python benchmarks/tune_classical.py --mode racing --workers 1   # the near-limit anchor

``--mode anchors`` tunes TUNED_SPEED_PLANS under configs/full.yaml's last stage (its task and
layout): the best constant target speed, then the curvature planner (two coarse grid rounds, two
that refine around their best; about 20 min on 2 cores), each for the fastest
mean lap with every lap completed and no episode off road on training seeds 0..19 (full
episodes of the stage's step limit), the sampled-speed PID steering.

``--mode racing`` tunes TUNED_NEAR_LIMIT on the same stage and tracks by a coordinate search
over a_lat, a_brake, a_acc, v_max and look_ahead from its current values: each parameter in
turn at (1 - step) and (1 + step) times the best so far (``--step``, 5% by default; values
to 4 significant digits), the best of the three kept, for ``--rounds`` rounds (1). Objective:
the fastest mean lap with every lap completed, none off road, avg |CTE| <= 0.45 and max |CTE|
<= 5 (the last stage's own criteria; without them the fastest laps cut the bends); a point
that misses them ranks by how far it misses. About 3 s a point on one core.

Evaluation tracks are seeded from 1_000_000_000 upwards and are never used here. Each grid point
drives one short episode (``--steps``, 1000 by default) on each training seed 0..N-1 (10 for
fixed speed; 20 for sampled speed, whose per-episode speed is a second thing to cover).
Objective: the lowest average CTE (``compute_metrics``'s ``avg_cte``, world units) among the
gains with no episode off road (if none, the fewest off road). Three rounds: a coarse P grid,
a finer P grid around its best, then integral and derivative gains at the best P gains.
Copy the printed best gains into ``agents.classical.TUNED_GAINS``. ``--heldout`` then measures
those on the evaluation tracks 1_000_000_000 .. +9 (full 2000-step episodes), the only use of
them here.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor

from agents.classical import (
    TUNED_NEAR_LIMIT,
    ConstantSpeedPlan,
    CurvatureSpeedPlan,
    NearLimitRacing,
    PIDSteering,
    SpeedPlanFn,
)
from tasks.evaluation import evaluate, make_env
from tasks.metrics import compute_metrics

ANCHOR_CONFIG = "configs/full.yaml"
# Below 56 rad/s the longest training tracks take more than the 2000-step limit.
CONSTANT_SPEEDS = tuple(range(56, 101, 2))  # rad/s
PLANNER_ROUND1 = {
    "top_speed": (95, 105, 115),
    "slowdown": (20, 35, 50),
    "floor": (50, 60, 70),
}
PLANNER_ROUND2 = {"window": (25, 45, 65), "braking": (1.0, 2.0, 4.0)}
# Rounds 3 and 4 refine around the best: rounds 1 and 2 ended on the grid's edges in top
# speed (95), window (25) and braking (4).
PLANNER_ROUND3 = {"window": (15.0, 20.0, 25.0), "braking": (4.0, 6.0, 8.0)}
PLANNER_ROUND4 = {"top_speed": (-10, -5, 0, 5), "slowdown": (-5, 0, 5), "floor": (-5, 0, 5)}
PLANNER_ROUND4_REPEATS = 4

Gains = tuple[float, float, float, float]  # (k_heading, k_cte, k_cte_i, k_cte_d)

COARSE_HEADING = (1.0, 2.0, 3.0, 4.0, 6.0)
COARSE_CTE = (0.5, 1.0, 2.0, 3.0, 4.0)
REFINE_FACTORS = (0.8, 1.0, 1.25)
INTEGRAL = (0.0, 1.0, 3.0)
# Signed: the heading term already damps the CTE (dc/dt is about -v h / 7), so less damping
# (a negative derivative gain) may be what helps.
DERIVATIVE = (-0.1, -0.05, 0.0, 0.05)
DEFAULT_SEEDS = {"fixed": 10, "sampled": 20}
HELDOUT_SEEDS = tuple(range(1_000_000_000, 1_000_000_010))


def score(gains: Gains, mode: str, seeds: tuple[int, ...], steps: int) -> dict:
    """Metrics of one gain set over the training seeds (runs in a worker process)."""
    k_h, k_c, k_i, k_d = gains
    env_fn = functools.partial(make_env, {"speed_mode": mode}, max_episode_steps=steps)
    metrics = compute_metrics(evaluate(PIDSteering(k_h, k_c, k_i, k_d), seeds, env_fn))
    metrics.pop("per_episode")
    return metrics


def objective(metrics: dict) -> tuple[int, float]:
    """Sort key: no episode off road first, then the lowest average CTE."""
    return metrics["off_road_episodes"], metrics["avg_cte"]


def run_grid(
    pool: ProcessPoolExecutor,
    grid: list[Gains],
    mode: str,
    seeds: tuple[int, ...],
    steps: int,
    results: dict[Gains, dict],
) -> None:
    """Score the gains of ``grid`` not yet in ``results`` and print one row each."""
    todo = [g for g in dict.fromkeys(grid) if g not in results]
    job = functools.partial(score, mode=mode, seeds=seeds, steps=steps)
    for gains, metrics in zip(todo, pool.map(job, todo), strict=True):
        results[gains] = metrics
        print(
            "  ".join(f"{g:>8.3g}" for g in gains)
            + f"  {metrics['avg_cte']:>8.4f}  {metrics['cte_variance']:>8.4f}"
            + f"  {metrics['avg_reward_per_step']:>8.3f}  {metrics['off_road_episodes']:>4d}",
            flush=True,
        )


def tune(mode: str, num_seeds: int, steps: int, workers: int) -> Gains:
    """Three grid rounds for one speed mode; returns the best gains."""
    seeds = tuple(range(num_seeds))
    results: dict[Gains, dict] = {}
    header = "     k_h       k_c     k_c_i     k_c_d   avg_cte   cte_var  rew/step  off"
    print(f"\n== speed_mode={mode}: training seeds 0..{num_seeds - 1}, {steps} steps each")

    def best() -> Gains:
        return min(results, key=lambda g: objective(results[g]))

    with ProcessPoolExecutor(workers) as pool:
        print("-- round 1: coarse proportional grid\n" + header)
        coarse = [(h, c, 0.0, 0.0) for h, c in itertools.product(COARSE_HEADING, COARSE_CTE)]
        run_grid(pool, coarse, mode, seeds, steps, results)
        k_h, k_c, _, _ = best()
        print("-- round 2: finer proportional grid around the best\n" + header)
        fine = [
            (round(k_h * a, 3), round(k_c * b, 3), 0.0, 0.0)
            for a, b in itertools.product(REFINE_FACTORS, REFINE_FACTORS)
        ]
        run_grid(pool, fine, mode, seeds, steps, results)
        k_h, k_c, _, _ = best()
        print("-- round 3: integral and derivative gains at the best P gains\n" + header)
        pid = [(k_h, k_c, i, d) for i, d in itertools.product(INTEGRAL, DERIVATIVE)]
        run_grid(pool, pid, mode, seeds, steps, results)
    gains = best()
    m = results[gains]
    print(
        f"best for {mode}: k_heading={gains[0]:g} k_cte={gains[1]:g} k_cte_i={gains[2]:g} "
        f"k_cte_d={gains[3]:g}  avg_cte={m['avg_cte']:.4f} off_road={m['off_road_episodes']}"
    )
    return gains


def heldout(modes: tuple[str, ...]) -> None:
    """Print every metric of the tuned gains on the held-out evaluation tracks."""
    for mode in modes:
        env_fn = functools.partial(make_env, {"speed_mode": mode}, max_episode_steps=2000)
        pid = PIDSteering.tuned(mode)
        metrics = compute_metrics(evaluate(pid, HELDOUT_SEEDS, env_fn))
        print(f"\n== held-out seeds {HELDOUT_SEEDS[0]}..{HELDOUT_SEEDS[-1]}, {mode}: {pid!r}")
        for key, value in metrics.items():
            if key != "per_episode":
                print(f"  {key:<22}{value}")
        print("  seed        steps  avg_cte  mean_speed  off_road  lap  tiles")
        for row in metrics["per_episode"]:
            print(
                f"  {row['seed']:<10}  {row['steps']:>5}  {row['avg_cte']:>7.4f}"
                f"  {row['mean_speed']:>10.2f}  {row['off_road']!s:>8}  {row['lap_complete']!s:>5}"
                f"  {row['tiles_visited']}/{row['num_tiles']}"
            )


def anchor_score(
    plan: SpeedPlanFn | NearLimitRacing, seeds: tuple[int, ...], controller: str = "constant_speed"
) -> dict:
    """Metrics of a lap-time anchor with ``plan`` (a speed plan, or the near-limit racing
    parameters with ``controller="near_limit"``) on the training seeds under the anchor
    config's last stage (runs in a worker process)."""
    from curriculum.config import load_config
    from curriculum.evaluate import classical_driver

    config = load_config(ANCHOR_CONFIG)
    policy, env_fn, _ = classical_driver(config.stages[-1], config.layout, controller, plan)
    metrics = compute_metrics(evaluate(policy, seeds, env_fn))
    metrics.pop("per_episode")
    return metrics


def lap_objective(metrics: dict) -> tuple[float, float]:
    """Sort key: every lap completed and none off road first, then the fastest mean lap."""
    failed = metrics["off_road_episodes"] + (1.0 - metrics["lap_completion_rate"])
    return failed, metrics["mean_lap_time_s"] or float("inf")


def planner_grid(
    base: CurvatureSpeedPlan, values: dict[str, tuple[float, ...]], offsets: bool = False
) -> list[CurvatureSpeedPlan]:
    """``base`` with each combination of ``values`` (added to base's own with ``offsets``), in
    itertools.product order, leaving out plans whose floor is not below their top speed."""
    plans = []
    for combo in itertools.product(*values.values()):
        change = {
            key: getattr(base, key) + value if offsets else value
            for key, value in zip(values, combo, strict=True)
        }
        plan = dataclasses.replace(base, **change)
        if plan.floor < plan.top_speed:
            plans.append(plan)
    return plans


def tune_anchors(num_seeds: int, workers: int) -> None:
    """The best constant speed, then the curvature planner in two grid rounds."""
    seeds = tuple(range(num_seeds))
    job = functools.partial(anchor_score, seeds=seeds)

    def show(plan: SpeedPlanFn, m: dict) -> None:
        lap = m["mean_lap_time_s"]
        print(
            f"  {plan}: lap {'-' if lap is None else f'{lap:.2f} s'}, off road "
            f"{m['off_road_episodes']}, laps {m['lap_completion_rate']:.0%}, "
            f"CTE {m['avg_cte']:.3f}",
            flush=True,
        )

    def search(pool: ProcessPoolExecutor, plans: list[SpeedPlanFn]) -> SpeedPlanFn:
        scored = list(zip(plans, pool.map(job, plans), strict=True))
        for plan, m in scored:
            show(plan, m)
        return min(scored, key=lambda pm: lap_objective(pm[1]))[0]

    print(f"== lap-time anchors: {ANCHOR_CONFIG}'s last stage, training seeds 0..{num_seeds - 1}")
    with ProcessPoolExecutor(workers) as pool:
        print("-- constant target speed")
        constant = search(pool, [ConstantSpeedPlan(float(v)) for v in CONSTANT_SPEEDS])
        print("-- curvature planner, round 1: top speed, slowdown, floor")
        best = search(pool, planner_grid(CurvatureSpeedPlan(), PLANNER_ROUND1))
        print("-- curvature planner, round 2: window and braking at the best")
        best = search(pool, planner_grid(best, PLANNER_ROUND2))
        print("-- curvature planner, round 3: shorter windows, harder braking, at the best")
        best = search(pool, planner_grid(best, PLANNER_ROUND3))
        # Round 4 again around each new best, until the best is the centre it searched around.
        for sweep in range(1, PLANNER_ROUND4_REPEATS + 1):
            print(f"-- curvature planner, round 4.{sweep}: top speed, slowdown, floor, at {best}")
            centre, best = best, search(pool, planner_grid(best, PLANNER_ROUND4, offsets=True))
            if best == centre:
                break
        planner = best
    print(f"\nTUNED_SPEED_PLANS:\n    constant_speed: {constant}\n    curvature_planner: {planner}")


RACING_PARAMETERS = ("a_lat", "a_brake", "a_acc", "v_max", "look_ahead")
RACING_LIMITS = {"avg_cte": 0.45, "max_cte": 5.0}  # world units, the last stage's criteria


def racing_objective(metrics: dict) -> tuple[float, float]:
    """Sort key: within every constraint first (else the sum of the misses: episodes off
    road, the fraction of laps not completed, world units of CTE over each limit), then the
    fastest mean lap."""
    missed = metrics["off_road_episodes"] + (1.0 - metrics["lap_completion_rate"])
    missed += sum(max(metrics[k] - limit, 0.0) for k, limit in RACING_LIMITS.items())
    return missed, metrics["mean_lap_time_s"] or float("inf")


def _significant(x: float, digits: int = 4) -> float:
    """``x`` rounded to ``digits`` significant digits."""
    return round(x, digits - 1 - math.floor(math.log10(abs(x)))) if x else 0.0


def tune_racing(num_seeds: int, workers: int, step: float, rounds: int) -> NearLimitRacing:
    """Coordinate search over RACING_PARAMETERS from TUNED_NEAR_LIMIT; returns the best."""
    seeds = tuple(range(num_seeds))
    job = functools.partial(anchor_score, seeds=seeds, controller="near_limit")
    scores: dict[NearLimitRacing, dict] = {}

    def show(params: NearLimitRacing, m: dict) -> None:
        lap = m["mean_lap_time_s"]
        values = "  ".join(f"{getattr(params, k):>9.4g}" for k in RACING_PARAMETERS)
        print(
            f"{values}  {'-' if lap is None else f'{lap:.3f}':>7}  {m['lap_completion_rate']:>5.0%}"
            f"  {m['off_road_episodes']:>3d}  {m['avg_cte']:.3f}  {m['max_cte']:>5.2f}",
            flush=True,
        )

    def score_all(pool: ProcessPoolExecutor, todo: list[NearLimitRacing]) -> None:
        todo = [p for p in dict.fromkeys(todo) if p not in scores]
        for params, m in zip(todo, pool.map(job, todo), strict=True):
            scores[params] = m
            show(params, m)

    print(
        f"== near-limit anchor: {ANCHOR_CONFIG}'s last stage, training seeds 0..{num_seeds - 1},"
        f" steps of {step:.0%}, {rounds} round(s)\n"
        + "  ".join(f"{k:>9}" for k in RACING_PARAMETERS)
        + "      lap   laps  off  avg_cte  max_cte"
    )
    start = time.perf_counter()
    best = TUNED_NEAR_LIMIT
    with ProcessPoolExecutor(workers) as pool:
        score_all(pool, [best])
        for round_ in range(1, rounds + 1):
            print(f"-- round {round_}")
            for key in RACING_PARAMETERS:
                value = getattr(best, key)
                tries = [
                    dataclasses.replace(best, **{key: _significant(value * f)})
                    for f in (1.0 - step, 1.0 + step)
                ]
                score_all(pool, tries)
                best = min([best, *tries], key=lambda p: racing_objective(scores[p]))
    m = scores[best]
    print(f"\nbest ({len(scores)} points, {time.perf_counter() - start:.0f} s):")
    show(best, m)
    missed, _ = racing_objective(m)
    if missed:
        print("  (misses a constraint: widen the search)")
    print(f"TUNED_NEAR_LIMIT = {best!r}")
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--mode", choices=("fixed", "sampled", "both", "anchors", "racing"), default="both"
    )
    parser.add_argument("--seeds", type=int, default=None, help="training seeds 0..N-1")
    parser.add_argument("--steps", type=int, default=1000, help="max steps per episode")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument(
        "--heldout", action="store_true", help="only measure TUNED_GAINS on held-out tracks"
    )
    parser.add_argument("--step", type=float, default=0.05, help="racing: relative step")
    parser.add_argument("--rounds", type=int, default=1, help="racing: coordinate rounds")
    args = parser.parse_args()
    if args.mode == "racing":
        tune_racing(args.seeds or 20, args.workers, args.step, args.rounds)
        return
    if args.mode == "anchors":
        tune_anchors(args.seeds or 20, args.workers)
        return
    modes = ("fixed", "sampled") if args.mode == "both" else (args.mode,)
    if args.heldout:
        heldout(modes)
        return
    start = time.perf_counter()
    tuned = {
        mode: tune(mode, args.seeds or DEFAULT_SEEDS[mode], args.steps, args.workers)
        for mode in modes
    }
    print(f"\nTUNED_GAINS (took {time.perf_counter() - start:.0f} s):")
    for mode, (k_h, k_c, k_i, k_d) in tuned.items():
        print(
            f'    "{mode}": {{"k_heading": {k_h:g}, "k_cte": {k_c:g}, '
            f'"k_cte_i": {k_i:g}, "k_cte_d": {k_d:g}}},'
        )


if __name__ == "__main__":
    main()
