"""Ring replay buffer keeping each transition's raw reward terms, so rewards can be relabelled."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

_FIELDS = ("obs", "action", "reward", "terms", "next_obs", "terminated")


class Batch(NamedTuple):
    """A batch of B transitions, float32 tensors.

    obs, next_obs: (B, obs_dim); action: (B, act_dim), the action as applied (after masking and
    clipping); reward: (B,); terms: (B, num_terms), raw unweighted reward terms;
    terminated: (B,), 1.0 where the episode ended in a terminal state. Truncation is not stored:
    a truncated transition bootstraps like any other.
    """

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    terms: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor


class ReplayBuffer:
    """Fixed-capacity FIFO buffer of transitions, preallocated on ``device``.

    Args:
        capacity: most transitions held; older ones are overwritten first.
        obs_dim, act_dim: observation and action sizes.
        num_terms: raw reward terms per transition (0 if relabelling is not needed).
        device: torch device of the storage and of sampled batches.
    """

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        act_dim: int,
        num_terms: int,
        device: str | torch.device = "cpu",
    ) -> None:
        if capacity < 1 or obs_dim < 1 or act_dim < 1 or num_terms < 0:
            raise ValueError(
                f"need capacity, obs_dim, act_dim >= 1 and num_terms >= 0, got {capacity}, "
                f"{obs_dim}, {act_dim}, {num_terms}"
            )
        self.capacity, self.obs_dim, self.act_dim, self.num_terms = (
            capacity, obs_dim, act_dim, num_terms,
        )  # fmt: skip
        self.device = torch.device(device)
        self.ptr = 0  # next slot to write
        self.size = 0  # filled slots
        self._shapes = {
            "obs": (obs_dim,),
            "action": (act_dim,),
            "reward": (),
            "terms": (num_terms,),
            "next_obs": (obs_dim,),
            "terminated": (),
        }
        self._data = {
            k: torch.zeros((capacity, *s), dtype=torch.float32, device=self.device)
            for k, s in self._shapes.items()
        }

    def __len__(self) -> int:
        return self.size

    def stored(self) -> Batch:
        """The filled slots [0, size) as a Batch of views (slot order, not insertion order)."""
        return Batch(*(self._data[k][: self.size] for k in _FIELDS))

    def add_batch(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        terms: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Append n transitions (leading dim n on every array; reward, terminated of shape (n,)).

        ``action`` must be the applied action; ``terminated`` excludes truncation.
        Raises ValueError on wrong shapes or non-finite values (they would poison every update).
        """
        arrays = dict(zip(_FIELDS, (obs, action, reward, terms, next_obs, terminated), strict=True))
        n = None
        for k, a in arrays.items():
            a = np.asarray(a, dtype=np.float32)
            if n is None:
                n = a.shape[0] if a.ndim > 0 else -1
            if a.shape != (n, *self._shapes[k]):
                raise ValueError(f"{k}: expected shape {(n, *self._shapes[k])}, got {a.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"{k}: non-finite values cannot be stored")
            arrays[k] = a
        if n == 0:
            return
        if n > self.capacity:  # only the newest `capacity` would survive anyway
            arrays = {k: a[-self.capacity :] for k, a in arrays.items()}
            self.ptr = (self.ptr + n - self.capacity) % self.capacity
            n = self.capacity
        idx = torch.arange(self.ptr, self.ptr + n, device=self.device) % self.capacity
        for k, a in arrays.items():
            self._data[k][idx] = torch.from_numpy(a).to(self.device)
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        """Uniformly sample ``batch_size`` stored transitions (with replacement)."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        gen_device = generator.device if generator is not None else torch.device("cpu")
        idx = torch.randint(0, self.size, (batch_size,), generator=generator, device=gen_device)
        idx = idx.to(self.device)
        return Batch(*(self._data[k].index_select(0, idx) for k in _FIELDS))

    def clear(self) -> None:
        """Forget every stored transition (the storage stays allocated)."""
        self.ptr = self.size = 0

    def relabel(self, weights: np.ndarray) -> None:
        """Recompute every stored reward as ``terms @ weights``; weights of shape (num_terms,)."""
        w = np.asarray(weights, dtype=np.float64)
        if self.num_terms == 0:
            raise ValueError("this buffer stores no reward terms; nothing to relabel with")
        if w.shape != (self.num_terms,):
            raise ValueError(f"weights: expected shape ({self.num_terms},), got {w.shape}")
        if not np.isfinite(w).all():
            raise ValueError("weights must be finite")
        n = self.size
        # float64 accumulation so the relabelled reward is the float32 rounding of the exact sum.
        wt = torch.from_numpy(w).to(self.device)
        self._data["reward"][:n] = (self._data["terms"][:n].double() @ wt).float()

    # ------------------------------------------------------------------ persistence

    def state_dict(self) -> dict[str, Any]:
        """Filled slots (CPU copies, in slot order), write pointer, size and dimensions."""
        n = self.size
        state: dict[str, Any] = {
            "capacity": self.capacity,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "num_terms": self.num_terms,
            "ptr": self.ptr,
            "size": self.size,
        }
        # Slots [0, size) are exactly the filled ones: the buffer fills from 0 before wrapping.
        state.update({k: self._data[k][:n].cpu().clone() for k in _FIELDS})
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`; ValueError if capacity or any dimension differs."""
        mine = {
            "capacity": self.capacity,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "num_terms": self.num_terms,
        }
        missing = [k for k in (*mine, "ptr", "size", *_FIELDS) if k not in state]
        if missing:
            raise ValueError(f"replay state is missing {missing}")
        theirs = {k: int(state[k]) for k in mine}
        if theirs != mine:
            hint = ""
            if {k for k in mine if theirs[k] != mine[k]} == {"num_terms"}:
                hint = (
                    f"; it stores {theirs['num_terms']} reward terms per transition where this "
                    f"version stores {mine['num_terms']}: it was written by another version "
                    "(its policy can still be evaluated; continue training in a new run)"
                )
            raise ValueError(
                f"replay buffer shape mismatch: saved {theirs}, this buffer {mine}{hint}"
            )
        size, ptr = int(state["size"]), int(state["ptr"])
        if not (0 <= size <= self.capacity and 0 <= ptr < self.capacity):
            raise ValueError(f"replay state has invalid size={size} / ptr={ptr}")
        for k in _FIELDS:
            t = state[k]
            if tuple(t.shape) != (size, *self._shapes[k]):
                raise ValueError(
                    f"replay state '{k}' has shape {tuple(t.shape)}, "
                    f"expected {(size, *self._shapes[k])}"
                )
        for k in _FIELDS:
            self._data[k].zero_()
            self._data[k][:size] = state[k].to(self.device, torch.float32)
        self.size, self.ptr = size, ptr

    def save(self, path: str | Path) -> None:
        """Write :meth:`state_dict` to ``path`` atomically (temp file, fsync, rename)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            torch.save(self.state_dict(), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def load(self, path: str | Path) -> None:
        """Load a file written by :meth:`save` into this buffer (safe: ``weights_only=True``)."""
        self.load_state_dict(torch.load(Path(path), map_location="cpu", weights_only=True))
