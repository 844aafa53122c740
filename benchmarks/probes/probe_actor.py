"""What a trained steering policy does on the centre line, and whether its critic agrees.

    python benchmarks/probes/probe_actor.py runs/fixed_speed_seed0/checkpoints/latest.pt ...

For each checkpoint: the actor's steering at zero heading error and zero CTE (the other
observation features at the values given by --rest), its steering slightly off the line, and
the steering that maximises the second critic (the one the actor loss follows) at that state,
on a grid of 401 values, and the local gains: a least-squares fit of
steer = b + k_heading * heading + k_cte * cte over |heading| <= 0.1, |cte| <= 0.3 (normalised
observations), for the actor and for the critic's best steering at those states (where the
actor will go). A policy without bias steers about 0 on the line; k_cte > 0 steers back
towards it. For scale, the tuned PID
steers with k_heading -2.5 and k_cte +3.75 in these units (agents/classical.py).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from curriculum.runner import Run


@torch.no_grad()
def probe(path: Path, rest: list[float]) -> str:
    agent = Run.from_checkpoint(path, run_dir=path.parent.parent).agent
    lo, hi = float(agent.action_low[0]), float(agent.action_high[0])

    def steer(heading: float, cte: float) -> float:
        obs = [[heading, cte, *rest[: agent.obs_dim - 2]]]
        return float(agent.act(obs, 0.0)[0, 0])

    grid = torch.linspace(lo, hi, 401)
    h, c = np.meshgrid(np.linspace(-0.1, 0.1, 21), np.linspace(-0.3, 0.3, 31))
    near = np.stack([h.ravel(), c.ravel()], axis=1)
    obs = np.concatenate([near, np.tile(rest[: agent.obs_dim - 2], (len(near), 1))], axis=1)
    design = np.concatenate([np.ones((len(near), 1)), near], axis=1)
    actions = agent.act(obs, 0.0)
    _, k_heading, k_cte = np.linalg.lstsq(design, actions[:, 0], rcond=None)[0]

    # The steering the critic prefers at each of those states: Q2 (the one the actor loss
    # follows) on every grid steering. Action dimensions a speed controller drives (masked:
    # not in the agent's learn mask) take 0, the controller's usual gas and brake, since the
    # critic never saw the actor's untrained outputs there.
    # (states x grid) rows in one batch: 651 x 401 forward passes of a 100-unit MLP.
    s = torch.as_tensor(obs, dtype=torch.float32).repeat_interleave(len(grid), dim=0)
    a = torch.as_tensor(actions, dtype=torch.float32).repeat_interleave(len(grid), dim=0)
    a[:, ~torch.as_tensor(np.array(agent.learn_mask))] = 0.0
    a[:, 0] = grid.repeat(len(obs))
    q = agent.critic2(torch.cat([s, a], dim=1)).reshape(len(obs), len(grid))
    preferred = grid[q.argmax(dim=1)].numpy()
    centre = int(np.flatnonzero((near == 0).all(axis=1))[0])
    _, q_heading, q_cte = np.linalg.lstsq(design, preferred, rcond=None)[0]
    return (
        f"{path}: steer at (0, 0) {steer(0, 0):+.2f}; at CTE_n +-0.05 {steer(0, 0.05):+.2f} / "
        f"{steer(0, -0.05):+.2f}; critic's best steer at (0, 0) {preferred[centre]:+.2f}; "
        f"gains k_heading {k_heading:+.2f}, k_cte {k_cte:+.2f}; the critic's best steering "
        f"fitted the same way: k_heading {q_heading:+.2f}, k_cte {q_cte:+.2f}"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", type=Path, nargs="+")
    p.add_argument("--rest", type=float, nargs="*", default=[0.3385, 0, 0, 0, 0],
                   help="values of the features after [heading, cte] (default: speed 50 rad/s "
                   "on the 0-150 scale, zero look-ahead)")  # fmt: skip
    args = p.parse_args()
    for path in args.checkpoints:
        print(probe(path, args.rest))


if __name__ == "__main__":
    main()
