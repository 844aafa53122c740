"""Does a gas/brake policy slow for the bends ahead? Its speed on straights against before bends.

    python benchmarks/probes/speed_vs_bends.py runs/full/checkpoints/full_acceleration.pt ...

For each checkpoint of an acceleration stage (its own stage's env, speed commands included):
the noise-free policy drives --episodes of the evaluation tracks from 1e9 (not the test
tracks). Per step it records the hull speed (world units/s) and how much the track turns ahead,
|heading change| 20 plus 40 units ahead, the layout's look-ahead features (the layout must have
them at 20 and 40). It prints the mean speed where the least 30% of the track turns ahead
("straights") and where the most 20% does ("bends"), and the correlation of speed with the turn
ahead: a driver that learned where to slow down has bends < straights and a negative one. The
first 50 steps of each episode (the start from rest) are left out.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from curriculum.runner import Run
from curriculum.stage_env import stage_env_fn
from tasks.evaluation import EVAL_SEED_BASE


def speeds_and_bends(path: Path, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """(speed, turn ahead) per step over the episodes, both shape (steps,)."""
    run = Run.from_checkpoint(path, run_dir=path.parent.parent)
    stage = run.config.stages[run.stage_index]
    layout = run.config.layout
    lookahead = list(layout.lookahead) if layout is not None else []
    if not {20.0, 40.0} <= set(lookahead):
        raise SystemExit(f"{path}: the layout looks {lookahead} ahead; this probe needs 20 and 40")
    env = stage_env_fn(stage, layout)()
    names = env.unwrapped.obs_names
    cols = [names.index(f"heading_change_{d:g}") for d in (20, 40)]
    speed, bend = [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED_BASE + k)
        ended, steps = False, 0
        while not ended:
            obs, _, terminated, truncated, info = env.step(run.agent.act(obs[None], 0.0)[0])
            ended, steps = terminated or truncated, steps + 1
            if steps > 50:
                speed.append(info["speed"])
                bend.append(abs(obs[cols[0]]) + abs(obs[cols[1]]))
    env.close()
    return np.array(speed), np.array(bend)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", type=Path, nargs="+")
    parser.add_argument("--episodes", type=int, default=5)
    args = parser.parse_args()
    for path in args.checkpoints:
        speed, bend = speeds_and_bends(path, args.episodes)
        straight = speed[bend <= np.quantile(bend, 0.3)]
        bends = speed[bend >= np.quantile(bend, 0.8)]
        print(
            f"{path}: speed {speed.mean():.1f} +- {speed.std():.1f} world units/s; straights "
            f"{straight.mean():.1f}, before bends {bends.mean():.1f}; correlation with the "
            f"turn ahead {np.corrcoef(speed, bend)[0, 1]:+.2f}"
        )


if __name__ == "__main__":
    main()
