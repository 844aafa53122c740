"""Steps per second of PathFollowing-v0 against gymnasium's stock CarRacing-v3, side by side.

    python benchmarks/env_speed.py            # about a minute on 2 cores
    python benchmarks/env_speed.py --quick    # fewer steps, for a smoke check

PathFollowing-v0 is driven by a proportional steering law (so episodes are full laps, resets
included); CarRacing-v3 by zero actions (its cost is the 96x96 frame it draws every step).
Each measurement is repeated and interleaved; medians are printed.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import tasks  # noqa: F401  (registers PathFollowing-v0)


def steer(obs: np.ndarray) -> np.ndarray:
    """Proportional steering on [heading, cte] (batched or not); keeps the car on the road.
    Clipped with the ufuncs themselves: np.clip's Python wrapper costs more than the law."""
    return np.minimum(np.maximum(-2.0 * obs[..., :1] + 2.0 * obs[..., 1:2], -1.0), 1.0)


def single_env_rate(env_id: str, steps: int, seed: int) -> float:
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    path_following = env_id.startswith("PathFollowing")
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    start = time.perf_counter()
    for _ in range(steps):
        action = steer(obs) if path_following else zero  # about 1 us of the step
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def async_rate(num_envs: int, steps: int, seed: int) -> float:
    """Total environment steps per second (summed over envs) of an AsyncVectorEnv."""
    envs = gym.vector.AsyncVectorEnv([lambda: gym.make("PathFollowing-v0")] * num_envs)
    obs, _ = envs.reset(seed=[seed + k for k in range(num_envs)])
    start = time.perf_counter()
    for _ in range(steps // num_envs):
        obs, *_ = envs.step(steer(obs))
    rate = (steps // num_envs) * num_envs / (time.perf_counter() - start)
    envs.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps and repeats")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    repeats = 1 if args.quick else args.repeats
    ours_steps, stock_steps, vec_steps = (4000, 300, 4000) if args.quick else (20000, 1000, 12000)

    rates: dict[str, list[float]] = {"PathFollowing-v0": [], "CarRacing-v3": []}
    rates.update({f"AsyncVectorEnv x{n}": [] for n in (2, 3)})
    for r in range(repeats):
        rates["PathFollowing-v0"].append(single_env_rate("PathFollowing-v0", ours_steps, r))
        rates["CarRacing-v3"].append(single_env_rate("CarRacing-v3", stock_steps, r))
        for n in (2, 3):
            rates[f"AsyncVectorEnv x{n}"].append(async_rate(n, vec_steps, r))

    median = {k: statistics.median(v) for k, v in rates.items()}
    print(f"{'environment':<22}{'steps/s (median)':>18}   runs")
    for name, value in median.items():
        runs = ", ".join(f"{x:,.0f}" for x in rates[name])
        print(f"{name:<22}{value:>18,.0f}   {runs}")
    ratio = median["PathFollowing-v0"] / median["CarRacing-v3"]
    print(f"ratio PathFollowing-v0 / CarRacing-v3: {ratio:.1f}x")


if __name__ == "__main__":
    main()
