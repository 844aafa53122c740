"""Where does a final policy run wide on unseen tracks, and is it a slide?

    python benchmarks/probes/slides.py RUN_DIR/checkpoints/full_acceleration.pt --first 1000026000

Per track of the set: the largest |CTE| (world units), the step, the car's speed there
(units/s) and the largest |heading error| (rad) in the 30 steps before it. A heading error of
0.8 rad or more out of a bend is the rear stepping out: the car turned further than the track.
With --trace K, track K's steps around its largest |CTE|: CTE, speed, heading error, the
look-ahead heading changes and the actions. The noise-free policy, in the env its stage's
evaluations drive.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from curriculum.runner import Run
from curriculum.stage_env import stage_env_fn


def drive(run: Run, track: int) -> tuple[np.ndarray, list[str], bool]:
    """Per step [cte, speed, heading error, observation..., action...], the names, off road."""
    stage = run.config.stages[run.stage_index].evaluated()  # as its evaluations drive
    env = stage_env_fn(stage, run.config.layout)()
    obs, _ = env.reset(seed=track)
    rows, done = [], False
    while not done:
        action = run.agent.act(obs[None], 0.0)[0]
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        rows.append([info["cte"], info["speed"], info["heading_error"], *obs, *action])
    names = ["cte", "speed", "heading_error", *env.unwrapped.obs_names, "steer", "cmd_1", "cmd_2"]
    env.close()
    return np.array(rows), names, bool(info["off_road"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--first", type=int, required=True, help="the set's first track seed")
    parser.add_argument("--tracks", type=int, default=10)
    parser.add_argument("--trace", type=int, default=None, help="track index to print")
    args = parser.parse_args()
    run = Run.from_checkpoint(args.checkpoint, run_dir=args.checkpoint.parent.parent)
    for k in range(args.tracks):
        rows, names, off_road = drive(run, args.first + k)
        cte, heading = np.abs(rows[:, 0]), np.abs(rows[:, 2])
        i = int(cte.argmax())
        print(
            f"track {k}: max |cte| {cte[i]:.2f} at step {i}, {rows[i, 1]:.1f} units/s, "
            f"max |heading error| before it {heading[max(0, i - 30) : i + 1].max():.2f} rad"
            + (", off road" if off_road else "")
        )
        if k == args.trace:
            np.set_printoptions(precision=2, suppress=True, linewidth=160)
            print("step", *names)
            steps = np.arange(len(rows))[:, None]
            print(np.hstack([steps, rows])[max(0, i - 60) : i + 10 : 4])


if __name__ == "__main__":
    main()
