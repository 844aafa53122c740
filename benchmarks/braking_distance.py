"""How far ahead the car must see to brake in time: braking distances under CarRacing's physics.

    python benchmarks/braking_distance.py

The car drives a straight stretch of a track (PID steering, the speed-tracking controller)
up to a wheel speed, then brakes at the controller's cap (0.8; Car locks its wheels from 0.9)
until the car's ground speed is down to what it has at a lower wheel speed (braking wheels
slow far faster than the car: the wheel speed alone would say the car stops in a few units).
Printed: the distance along the centre line
(world units) and the time it took, per pair of speeds, and the distance covered per step at
each start speed. The look-ahead distances of configs/full.yaml are chosen from this table.
"""

from __future__ import annotations

import numpy as np

from agents.classical import PIDSteering
from tasks.action_mask import SpeedTrackingController
from tasks.evaluation import make_env

START = (80.0, 90.0, 100.0, 110.0)  # wheel speeds, rad/s
END = (50.0, 60.0, 70.0)
BRAKE = 0.8


def braking_run(seed: int, start: float, end: float) -> tuple[float, float, float] | None:
    """(distance, seconds, world units per step at ``start``), or None if the car left the
    road or met a bend first."""
    env = make_env({"speed_mode": "acceleration", "stall_timeout": None}, max_episode_steps=4000)
    pid, speed = PIDSteering.tuned("sampled", act_dim=3), SpeedTrackingController()
    obs, info = env.reset(seed=seed)
    geometry = env.unwrapped.geometry
    braking, arc0, steps, per_step = False, 0.0, 0, 0.0
    for _ in range(4000):
        action = pid(obs)
        if not braking:
            action[1:] = speed.gas_brake(np.float64(info["wheel_speed"]), start + 1.0)
            if info["wheel_speed"] >= start:
                braking, arc0, per_step = True, info["arc_length"], info["speed"] / 50.0
                ratio = info["speed"] / info["wheel_speed"]  # ground speed per wheel speed
        else:
            action[1:] = (0.0, BRAKE)
            steps += 1
            if info["speed"] <= end * ratio:
                env.close()
                return geometry.advance(arc0, info["arc_length"]), steps / 50.0, per_step
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    env.close()
    return None


def main() -> None:
    seeds = range(10)  # training tracks; the median is over the runs that stayed on the road
    print("| from (rad/s) | units/step | " + " | ".join(f"to {e:.0f}" for e in END) + " |")
    print("|---|---|" + "---|" * len(END))
    for start in START:
        cells, rates = [], []
        for end in END:
            runs = [r for s in seeds if (r := braking_run(s, start, end)) is not None]
            rates += [r[2] for r in runs]
            d = np.median([r[0] for r in runs]) if runs else float("nan")
            t = np.median([r[1] for r in runs]) if runs else float("nan")
            cells.append(f"{d:.1f} units, {t:.2f} s ({len(runs)}/10)")
        print(f"| {start:.0f} | {np.median(rates):.2f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
