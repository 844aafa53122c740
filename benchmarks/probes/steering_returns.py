"""What the environment says about steering towards the centre line: paired rollouts.

    python benchmarks/probes/steering_returns.py runs/full_seed6/checkpoints/sampled_speed.pt \
        --stage masked_acceleration

For a checkpoint's deterministic policy on a stage's task: drive each track from its start,
and at a few start steps t0 branch into three rollouts that differ only in the steering of
steps t0..t0+K-1: unchanged, pushed ``delta`` towards the centre line (the side given by the
sign of the CTE at t0), and pushed ``delta`` away from it. The rest of the episode is identical
(same track, same target-speed draws: the env is seeded per track), so the difference of the
discounted returns from t0 is the effect of that steering. Returns are in the reward the
critics learn from: the environment's reward plus the agent's reward shaping, minus the reward
offset, times the reward scale, discounted with the agent's gamma.

This is the ground truth for ``benchmarks/probe_actor.py``'s "critic's best steering": where
the critic prefers steering away from the line and these rollouts say towards, the critic is
wrong, not the reward.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from curriculum.evaluate import EvalTarget
from tasks.rewards import weight_vector


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--stage", help="whose task to drive (default: the checkpoint's stage)")
    p.add_argument("--delta", type=float, default=0.1, help="steering push, action units")
    p.add_argument("--push-steps", type=int, default=10, help="K: steps the push lasts")
    p.add_argument("--horizon", type=int, default=300, help="steps summed from t0")
    p.add_argument("--starts", type=int, nargs="+", default=[150, 350, 550], help="t0 values")
    p.add_argument("--tracks", type=int, default=6, help="tracks from --seed")
    p.add_argument("--seed", type=int, default=None, help="first track (default: eval seed)")
    args = p.parse_args()

    target = EvalTarget.open(args.checkpoint, stage=args.stage)
    config, stage = target.config, target.stage
    env = target.env_fn()
    # The critics' reward, as the trainer builds it: (reward + shaping - offset) * scale,
    # with the offset in force in this stage.
    offset = config.learner_settings(config.stages.index(stage)).reward_offset
    shaping = weight_vector(config.agent.reward_shaping)
    scale, gamma = config.agent.reward_scale, config.agent.gamma
    first = config.eval.seed if args.seed is None else args.seed

    def rollout(track: int, t0: int, push: float) -> tuple[float, float] | None:
        """(discounted return from t0, sign of CTE_n at t0) with steering + push * that sign
        on steps t0..t0+K-1; None if the episode ends before t0."""
        obs, _ = env.reset(seed=track)
        ret, disc, side = 0.0, 1.0, 0.0
        for t in range(t0 + args.horizon):
            action = target.policy(obs[None])[0]
            if t == t0:
                side = float(np.sign(obs[1]))  # CTE_n > 0: left of the line, steer right (+)
            if t0 <= t < t0 + args.push_steps:
                action[0] = np.clip(action[0] + push * side, -1.0, 1.0)
            obs, reward, terminated, truncated, info = env.step(action)
            if t >= t0:
                shaped = reward + float(shaping @ info["raw_reward_terms"])
                ret += disc * (shaped - offset) * scale
                disc *= gamma
            if terminated or truncated:
                return (ret, side) if t >= t0 else None
        return ret, side

    rows = []  # (base, towards, away) per branch point
    for track in range(first, first + args.tracks):
        for t0 in args.starts:
            base = rollout(track, t0, 0.0)
            if base is None or base[1] == 0.0:
                continue
            rows.append(
                (base[0], rollout(track, t0, args.delta)[0], rollout(track, t0, -args.delta)[0])
            )
    env.close()
    r = np.array(rows)
    towards, away = r[:, 1] - r[:, 0], r[:, 2] - r[:, 0]
    print(
        f"{args.checkpoint} on {stage.name}, push {args.delta} for {args.push_steps} steps, "
        f"{len(r)} branch points on {args.tracks} tracks from {first}:\n"
        f"  return change, towards the line: median {np.median(towards):+.2f}, "
        f"mean {towards.mean():+.2f}\n"
        f"  return change, away from it:     median {np.median(away):+.2f}, "
        f"mean {away.mean():+.2f}\n"
        f"  towards beats away at {np.mean(r[:, 1] > r[:, 2]):.0%} of the branch points"
    )


if __name__ == "__main__":
    main()
