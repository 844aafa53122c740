"""The authors' published actors (``fixed_speed_actor.pth``, ``sampled_speed_actor.pth``,
``acceleration_actor.pth``) as rsl-rl MLPs.

The weights are not in the repository: they come from the authors' public repository, which
has no licence. The tests find them through ``PAPER_ACTORS_DIR`` (tests/data/README.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from rsl_rl.modules import MLP

# The authors' state dict names its three Linear layers l1, l2, l3; in rsl-rl's MLP (a
# Sequential of Linear, ReLU, Linear, ReLU, Linear, Tanh) they sit at indices 0, 2 and 4.
_LAYER_NAMES = {"l1": "0", "l2": "2", "l3": "4"}


def load_paper_actor(path: str | Path) -> MLP:
    """Load a published actor: obs (2 or 3 values) -> 100 -> 100 -> action (1 or 3), tanh out."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no actor weights at {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    expected = {f"{layer}.{p}" for layer in _LAYER_NAMES for p in ("weight", "bias")}
    if set(state) != expected:
        raise ValueError(f"{path}: expected keys {sorted(expected)}, got {sorted(state)}")
    obs_dim = state["l1.weight"].shape[1]
    act_dim = state["l3.weight"].shape[0]
    hidden = (state["l1.weight"].shape[0], state["l2.weight"].shape[0])
    actor = MLP(obs_dim, act_dim, hidden, activation="relu", last_activation="tanh")
    actor.load_state_dict(
        {f"{_LAYER_NAMES[k.split('.')[0]]}.{k.split('.')[1]}": v for k, v in state.items()}
    )
    return actor.eval()


def as_policy(actor: torch.nn.Module):
    """Wrap a torch actor as a numpy policy, ``obs (..., obs_dim) -> action (..., act_dim)``
    float64 (a batch of observations for ``tasks.evaluation.evaluate``)."""

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        return actor(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)

    return policy
