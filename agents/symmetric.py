"""Networks that are exactly mirror-symmetric, by averaging with their own mirror image.

The car, the road and the reward are left/right symmetric: mirroring the world flips the sign
of every left/right quantity (steering, heading error, CTE, look-ahead bends) and keeps the
rest (the task's ``mirror_signs``). An optimal steering policy then satisfies
``pi(M s) = A pi(s)`` and an optimal critic ``Q(M s, A a) = Q(s, a)``. Wrapping a network
``f`` as ``(f(x) + out_sign * f(in_sign * x)) / 2`` gives that property for any weights, so a
policy cannot keep a steering bias on the centre line: ``pi(0)`` steers exactly straight.
Data augmentation (``TD3Config.mirror_fraction``) only asks for the symmetry; this enforces it.
Written by hand: neither torch nor rsl-rl-lib has an equivariance wrapper.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn


def mirror_sign_arrays(
    mirror_signs: tuple[Sequence[float], Sequence[float]], obs_dim: int, act_dim: int
) -> tuple[np.ndarray, np.ndarray]:
    """The task's ``(obs_sign, act_sign)`` as float64 arrays of shapes (obs_dim,), (act_dim,);
    raises ValueError if they do not fit the agent."""
    obs_sign, act_sign = (np.asarray(m, dtype=np.float64) for m in mirror_signs)
    if obs_sign.shape != (obs_dim,) or act_sign.shape != (act_dim,):
        raise ValueError(
            f"mirror signs of shapes {obs_sign.shape}, {act_sign.shape} do not fit "
            f"obs_dim {obs_dim}, act_dim {act_dim}"
        )
    return obs_sign, act_sign


class MirrorSymmetric(nn.Module):
    """``x -> (f(x) + out_sign * f(in_sign * x)) / 2`` for a network ``f``.

    Args:
        net: the network ``f``, (B, n_in) -> (B, n_out).
        in_sign: (n_in,) values of +-1, the mirror image of an input.
        out_sign: (n_out,) values of +-1: -1 makes that output odd (steering), +1 even (Q
            values, gas, brake).
    """

    def __init__(self, net: nn.Module, in_sign: Sequence[float], out_sign: Sequence[float]):
        super().__init__()
        self.net = net
        self.register_buffer("in_sign", torch.as_tensor(in_sign, dtype=torch.float32))
        self.register_buffer("out_sign", torch.as_tensor(out_sign, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # One pass over the stacked batch (2B rows): cheaper than two calls for small nets.
        y = self.net(torch.cat([x, x * self.in_sign]))
        y, y_mirror = y.chunk(2)
        return (y + self.out_sign * y_mirror) / 2


def mirror_symmetric(
    nets: tuple[nn.Module, nn.Module, nn.Module],
    mirror_signs: tuple[Sequence[float], Sequence[float]] | None,
    obs_dim: int,
    centre: np.ndarray,
    critics: bool,
) -> tuple[nn.Module, nn.Module, nn.Module]:
    """TD3's (actor, critic1, critic2), the actor made mirror-symmetric under the task's
    ``mirror_signs`` (and with ``critics`` both critics invariant); ``centre`` (act_dim,) is
    the action box's. The actor is an rsl-rl MLP ending in its tanh. ValueError if the signs
    are missing, do not fit or are not +-1, or a flipped action is not centred on 0."""
    actor, critic1, critic2 = nets
    if mirror_signs is None:
        raise ValueError("mirror_symmetry needs the task's mirror_signs")
    obs_sign, act_sign = mirror_sign_arrays(mirror_signs, obs_dim, len(centre))
    if not np.isin(np.r_[obs_sign, act_sign], (-1.0, 1.0)).all():
        raise ValueError(f"mirror signs must be +-1, got {obs_sign}, {act_sign}")
    if (centre[act_sign < 0] != 0).any():
        raise ValueError("an action dimension that mirroring flips must be centred on 0")
    # Symmetrise before the tanh: after it, the part of the network that mirroring cancels
    # could grow unchecked until the tanh saturates and the steering gradient is gone
    # (docs/experiments_archive.md, 2026-12-13, "The mirror-symmetric actor").
    *body, tanh = actor
    actor = nn.Sequential(MirrorSymmetric(nn.Sequential(*body), obs_sign, act_sign), tanh)
    if critics:
        in_sign = np.r_[obs_sign, act_sign]
        critic1 = MirrorSymmetric(critic1, in_sign, [1.0])
        critic2 = MirrorSymmetric(critic2, in_sign, [1.0])
    return actor, critic1, critic2
