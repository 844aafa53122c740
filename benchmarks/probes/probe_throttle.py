"""Which way a gas/brake policy's critic pulls it, at the states the policy drives through.

    python benchmarks/probes/probe_throttle.py runs/full/checkpoints/full_acceleration.last.pt

For each checkpoint (one with gas and brake unmasked, and its replay buffer): at --states
states sampled from the buffer, the actor's gas and brake and the gradient of the second
critic (the one the actor loss follows) with respect to them at the actor's action, grouped
by the normalised speed feature. dQ/dgas > 0 asks for more gas; a critic that wants the car
faster asks for more gas and less brake. The gradients are in the critics' units (reward
minus offset, times scale) per unit of action.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from curriculum.runner import Run

SPEED_BINS = (0.0, 0.28, 0.34, 0.40, 0.46, float("inf"))


def probe(path: Path, states: int) -> list[str]:
    run = Run.from_checkpoint(path, run_dir=path.parent.parent)
    agent, stored = run.agent, run.buffer.stored()
    if agent.act_dim < 3 or not agent.learn_mask[1]:
        raise SystemExit(f"{path}: gas and brake are not the agent's here")
    idx = torch.randint(len(stored.obs), (states,), generator=torch.Generator().manual_seed(0))
    obs = stored.obs[idx]
    with torch.no_grad():
        action = agent.act(obs.numpy(), 0.0)
    action = torch.as_tensor(action, dtype=torch.float32).requires_grad_(True)
    q = agent.critic2(torch.cat([obs, action], dim=-1)).sum()
    (grad,) = torch.autograd.grad(q, action)
    speed = obs[:, 2]  # the layout's [heading, cte, speed, ...]
    lines = []
    for lo, hi in zip(SPEED_BINS[:-1], SPEED_BINS[1:], strict=True):
        m = (speed >= lo) & (speed < hi)
        if m.sum() < 20:
            continue
        lines.append(
            f"{path}  speed_n [{lo:.2f}, {hi:.2f}): {int(m.sum()):5d} states, gas "
            f"{action[m, 1].mean():.3f} brake {action[m, 2].mean():.3f}, dQ/dgas "
            f"{grad[m, 1].mean():+8.2f} dQ/dbrake {grad[m, 2].mean():+8.2f}, "
            f"{(grad[m, 1] > 0).float().mean():.0%} want more gas"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", type=Path, nargs="+")
    parser.add_argument("--states", type=int, default=4000, help="buffer states sampled")
    args = parser.parse_args()
    for path in args.checkpoints:
        print("\n".join(probe(path, args.states)))


if __name__ == "__main__":
    main()
