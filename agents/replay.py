"""Ring replay buffer keeping each transition's raw reward terms, so rewards can be relabelled,
and each transition's successor in its episode, so n-step returns can be formed at sampling."""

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
    a truncated transition bootstraps like any other. discount: (B,) factor on the bootstrapped
    value, gamma^m for an m-step return (``ReplayBuffer.sample_n_step``); None means the
    agent's gamma (one step). bc_action: (B, act_dim), the action TD3+BC pulls the actor
    towards; None means ``action``. next_action: (B, act_dim), the action applied at
    ``next_obs`` (its stored successor's), where the episode's next step is stored, else the
    transition's own; it fills the bootstrap action's masked dimensions (None: ``action``).
    """

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    terms: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    discount: torch.Tensor | None = None
    bc_action: torch.Tensor | None = None
    next_action: torch.Tensor | None = None


class NStepReturns(NamedTuple):
    """Every filled slot's n-step return (``ReplayBuffer.n_step_returns``), tensors of shape
    (size,): reward, the discounted sum; discount, gamma^m for the m transitions it sums;
    last, the slot whose ``next_obs`` it bootstraps from. ``revision``: the buffer's when
    computed, so a table that new or cleared transitions outdated is refused."""

    reward: torch.Tensor
    discount: torch.Tensor
    last: torch.Tensor
    revision: int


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
        # Slot of the same episode's next transition, -1 where none is stored (the episode
        # ended, or its next step has not been collected yet). A successor is always younger
        # than its predecessor, so the ring overwrites a predecessor before its successors.
        self._next_slot = torch.full((capacity,), -1, dtype=torch.int64, device=self.device)
        # Per stream (env row), the write position (rows written before it, ever) of its last
        # transition if its episode goes on; a position tells whether its slot still holds it.
        # Invariant: _written % capacity == ptr, so a position's slot is position % capacity.
        self._stream_last = np.full(0, -1, dtype=np.int64)
        self._written = 0
        self._revision = 0  # bumped by every change of the stored rows: n-step tables go stale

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
        stream: np.ndarray | None = None,
        episode_end: np.ndarray | None = None,
    ) -> None:
        """Append n transitions (leading dim n on every array; reward, terminated of shape (n,)).

        ``action`` must be the applied action; ``terminated`` excludes truncation.
        ``stream`` (n,) ints names the env each row came from, at most one row per stream, and
        ``episode_end`` (n,) bools marks rows that end their episode (terminated or truncated):
        given both, each row becomes the successor of its stream's previous row unless that one
        ended its episode. Without them no successors are recorded (one-step returns only).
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
        if (stream is None) != (episode_end is None):
            raise ValueError("pass stream and episode_end together, or neither")
        if stream is not None:
            stream = np.asarray(stream, dtype=np.int64)
            # A terminal transition has no successor, whatever the caller says.
            episode_end = np.asarray(episode_end, dtype=bool) | (arrays["terminated"] > 0)
            if stream.shape != (n,) or episode_end.shape != (n,):
                raise ValueError(
                    f"stream and episode_end: expected shape ({n},), got {stream.shape} and "
                    f"{episode_end.shape}"
                )
            if (stream < 0).any() or len(np.unique(stream)) != n:
                raise ValueError("stream ids must be distinct non-negative ints")
        if n == 0:
            return
        if n > self.capacity:  # only the newest `capacity` would survive anyway
            keep = slice(-self.capacity, None)
            arrays = {k: a[keep] for k, a in arrays.items()}
            if stream is not None:
                stream, episode_end = stream[keep], episode_end[keep]
            self.ptr = (self.ptr + n - self.capacity) % self.capacity
            self._written += n - self.capacity
            n = self.capacity
        slots = np.arange(self.ptr, self.ptr + n) % self.capacity
        idx = torch.from_numpy(slots).to(self.device)
        for k, a in arrays.items():
            self._data[k][idx] = torch.from_numpy(a).to(self.device)
        self._next_slot[idx] = -1
        if stream is not None:
            self._link(stream, self._written + np.arange(n), episode_end)
        self._written += n
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)
        self._revision += 1

    def _link(self, stream: np.ndarray, pos: np.ndarray, episode_end: np.ndarray) -> None:
        """Record the rows at write positions ``pos`` (just written) as the successors of their
        streams' last rows, where those are still stored; vectorised over rows."""
        if stream.max() >= len(self._stream_last):
            grown = np.full(stream.max() + 1, -1, dtype=np.int64)
            grown[: len(self._stream_last)] = self._stream_last
            self._stream_last = grown
        prev = self._stream_last[stream]
        # Rows before position written + n - capacity have been overwritten by now.
        has = (prev >= 0) & (prev >= self._written + len(pos) - self.capacity)
        if has.any():
            prev_slot = torch.from_numpy(prev[has] % self.capacity).to(self.device)
            self._next_slot[prev_slot] = torch.from_numpy(pos[has] % self.capacity).to(self.device)
        self._stream_last[stream] = np.where(episode_end, -1, pos)

    def cut_streams(self) -> None:
        """Forget every stream's last slot: the next rows start new chains (call it when the
        envs are replaced or reset outside an episode end)."""
        self._stream_last[:] = -1

    def _draw(self, batch_size: int, generator: torch.Generator | None) -> torch.Tensor:
        """``batch_size`` uniform slot indices (with replacement), on the storage device."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        gen_device = generator.device if generator is not None else torch.device("cpu")
        idx = torch.randint(0, self.size, (batch_size,), generator=generator, device=gen_device)
        return idx.to(self.device)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        """Uniformly sample ``batch_size`` stored transitions (with replacement)."""
        idx = self._draw(batch_size, generator)
        batch = Batch(*(self._data[k].index_select(0, idx) for k in _FIELDS))
        return batch._replace(next_action=self._applied_after(idx))

    def _applied_after(self, slot: torch.Tensor) -> torch.Tensor:
        """The action applied at each slot's ``next_obs``: its stored successor's, or the
        slot's own where no successor is stored (episode end, or not collected yet)."""
        nxt = self._next_slot[slot]
        return self._data["action"][torch.where(nxt >= 0, nxt, slot)]

    def n_step_returns(self, n_step: int, gamma: float, slot_reward: torch.Tensor) -> NStepReturns:
        """Every filled slot's n-step return, for :meth:`sample_n_step` to gather from.

        From each slot the chain follows its episode for up to ``n_step`` transitions: the
        return is sum_k gamma^k * slot_reward[k-th] over the m <= n_step transitions followed,
        the discount gamma^m, and the last slot the one whose ``next_obs`` the target
        bootstraps from. A chain stops early at a terminal transition, an episode's end or its
        stream's newest stored step.

        ``slot_reward`` (size,) is the reward the critics learn at every filled slot (the
        stored reward after shaping, offset and scale). One table serves every batch until the
        buffer changes: each gradient step then gathers three numbers per row instead of
        following ``n_step`` links (the trainer's n-step updates ran 20% faster). No off-policy
        correction (as in Rainbow and D4PG): the behaviour is the actor plus small noise.
        """
        if n_step < 1:
            raise ValueError(f"n_step must be >= 1, got {n_step}")
        if slot_reward.shape != (self.size,):
            raise ValueError(
                f"slot_reward: expected shape ({self.size},), got {tuple(slot_reward.shape)}"
            )
        cur = torch.arange(self.size, device=self.device)
        ret = slot_reward.clone()
        disc = torch.full_like(ret, gamma)
        # Terminal transitions have no successor (add_batch ends their episode), so the
        # chain of links alone says where to stop.
        for _ in range(n_step - 1):
            nxt = self._next_slot[cur]
            alive = nxt >= 0
            if not alive.any():
                break
            cur = torch.where(alive, nxt, cur)
            ret = torch.where(alive, ret + disc * slot_reward[cur], ret)
            disc = torch.where(alive, disc * gamma, disc)
        return NStepReturns(ret, disc, cur, self._revision)

    def sample_n_step(
        self,
        batch_size: int,
        returns: NStepReturns,
        generator: torch.Generator | None = None,
    ) -> Batch:
        """Uniformly sample ``batch_size`` start transitions with their n-step returns from
        ``returns`` (:meth:`n_step_returns` of this buffer as it is now): the batch's reward is
        the return, ``discount`` gamma^m, ``next_obs`` and ``terminated`` the last followed
        transition's and ``next_action`` the action applied at that ``next_obs``.

        ValueError if the stored transitions changed since ``returns`` was computed.
        """
        if returns.revision != self._revision:
            raise ValueError(
                "these n-step returns are stale: the buffer's transitions changed since "
                "n_step_returns() computed them"
            )
        start = self._draw(batch_size, generator)
        last = returns.last[start]
        d = self._data
        return Batch(
            obs=d["obs"][start],
            action=d["action"][start],
            reward=returns.reward[start],
            terms=d["terms"][start],
            next_obs=d["next_obs"][last],
            terminated=d["terminated"][last],
            discount=returns.discount[start],
            next_action=self._applied_after(last),
        )

    def clear(self) -> None:
        """Forget every stored transition (the storage stays allocated)."""
        self.ptr = self.size = self._written = 0
        self._revision += 1
        self.cut_streams()

    def keep(self, rows: torch.Tensor) -> int:
        """Keep only the stored transitions where ``rows`` (bool, shape (size,), slot order)
        is True, oldest first, so the ring still overwrites the oldest; returns how many were
        dropped. A kept row whose successor is dropped has none (its n-step chain stops there),
        and the streams are cut (the next rows start new chains)."""
        rows = torch.as_tensor(rows, dtype=torch.bool, device=self.device)
        if rows.shape != (self.size,):
            raise ValueError(f"rows: expected shape ({self.size},), got {tuple(rows.shape)}")
        n = self.size
        # Insertion order: a full ring's oldest slot is ptr.
        order = torch.arange(n, device=self.device)
        if n == self.capacity:
            order = torch.roll(order, -self.ptr)
        order = order[rows[order]]
        kept = len(order)
        new_slot = torch.full((n,), -1, dtype=torch.int64, device=self.device)
        new_slot[order] = torch.arange(kept, device=self.device)
        nxt = self._next_slot[order]
        nxt = torch.where(nxt >= 0, new_slot[nxt.clamp(min=0)], nxt)
        for k in _FIELDS:
            self._data[k][:kept] = self._data[k][order].clone()
        self._next_slot[:kept] = nxt
        self._next_slot[kept:] = -1
        self.size = self._written = kept
        self.ptr = kept % self.capacity
        self._revision += 1
        self.cut_streams()
        return n - kept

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
        self._revision += 1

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
        state["next_slot"] = self._next_slot[:n].cpu().clone()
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
        # Absent from buffers saved before n-step returns existed: no successors known.
        next_slot = state.get("next_slot", torch.full((size,), -1, dtype=torch.int64))
        if tuple(next_slot.shape) != (size,) or ((next_slot < -1) | (next_slot >= size)).any():
            raise ValueError(f"replay state 'next_slot' is not {size} slot indices (or -1)")
        for k in _FIELDS:
            self._data[k].zero_()
            self._data[k][:size] = state[k].to(self.device, torch.float32)
        self._next_slot.fill_(-1)
        self._next_slot[:size] = next_slot.to(self.device, torch.int64)
        self.size, self.ptr = size, ptr
        self._written = ptr
        self._revision += 1
        self.cut_streams()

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
