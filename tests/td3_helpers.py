"""Batches, parameter snapshots and small problems shared by the TD3 tests."""

import numpy as np
import torch
from torch import nn

from agents.config import TD3Config
from agents.replay import Batch, ReplayBuffer
from agents.td3 import TD3


def random_batch(n: int, obs_dim: int, act_dim: int, seed: int = 0, low=-1.0, high=1.0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, obs_dim, generator=g) * 2 - 1
    action = low + (high - low) * torch.rand(n, act_dim, generator=g)
    reward = torch.randn(n, generator=g)
    return Batch(obs, action, reward, reward[:, None], obs.flip(0), (reward > 1).float())


def params(*modules: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for m in modules for p in m.parameters()]


def all_modules(td3: TD3) -> list[nn.Module]:
    return [getattr(td3, name) for name in TD3._MODULES]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def bandit_target(o: np.ndarray) -> np.ndarray:
    return 0.5 * o[:, 0] - 0.25 * o[:, 1]


def bandit() -> tuple[ReplayBuffer, np.ndarray]:
    """A one-step bandit, reward = -(a - bandit_target(obs))^2 and every transition terminal:
    5000 transitions with uniform actions, and 500 test observations."""
    rng = np.random.default_rng(0)
    n = 5000
    obs, action = rng.uniform(-1, 1, (n, 2)), rng.uniform(-1, 1, (n, 1))
    reward = -((action[:, 0] - bandit_target(obs)) ** 2)
    buf = ReplayBuffer(n, 2, 1, 1)
    buf.add_batch(obs, action, reward, reward[:, None], obs, np.ones(n))
    return buf, rng.uniform(-1, 1, (500, 2))


def constant_critics() -> TD3:
    """gamma 0.5, online critics output 1, target critics 2 and 5 (their min is 2)."""
    td3 = TD3(2, 1, -1, 1, TD3Config(gamma=0.5))
    for net, c in ((td3.critic1, 1.0), (td3.critic2, 1.0),
                   (td3.critic1_target, 2.0), (td3.critic2_target, 5.0)):  # fmt: skip
        with torch.no_grad():
            net[4].weight.zero_()
            net[4].bias.fill_(c)
    return td3


def centred_td3(seed: int = 0) -> TD3:
    """Two actions in [-1, 1] whose deterministic policy is 0 everywhere."""
    td3 = TD3(2, 2, [-1, -1], [1, 1], TD3Config(), seed=seed)
    with torch.no_grad():
        td3.actor[4].weight.zero_()
        td3.actor[4].bias.zero_()
    return td3


def optimiser_state(td3: TD3) -> list[torch.Tensor]:
    out = []
    for opt in (td3.actor_optim, td3.critic_optim):
        for s in opt.state.values():
            out += [v.clone() for v in s.values()]
    return out
