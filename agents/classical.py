"""A classical steering baseline: PID on the paper's normalised heading error and CTE.

Observation (REFERENCE.md): ``obs[..., 0] = heading_error * 2/pi`` (positive: the track heads
counter-clockwise of the car, so the car must turn left) and ``obs[..., 1] = cte / 7``
(positive: the car is left of the centre line, so it must turn right). The action's +1 is a full
right turn, hence

    steer = clip(-k_heading * h + k_cte * c + k_cte_i * integral(c dt) + k_cte_d * dc/dt, -1, 1)

with h, c the normalised observations and t in seconds (``dt`` = 1/50 s per step).
"""

from __future__ import annotations

import numpy as np

TUNED_GAINS: dict[str, dict[str, float]] = {
    # Produced by `python benchmarks/tune_classical.py --mode both` (training seeds 0..9 for
    # fixed, 0..19 for sampled speed; 1000-step episodes; lowest average CTE with no episode off
    # road). Keyword arguments of PIDSteering. Sampled speed needs much lower CTE gain: one set
    # of gains must stay stable up to 80 rad/s, where the fixed-speed gains weave off the road.
    "fixed": {"k_heading": 2.5, "k_cte": 3.75, "k_cte_i": 0.0, "k_cte_d": 0.05},
    "sampled": {"k_heading": 2.4, "k_cte": 1.0, "k_cte_i": 0.0, "k_cte_d": 0.0},
}
"""Gains tuned on training tracks for ``speed_mode`` "fixed" and "sampled"."""


def steering_gains(speed_mode: str) -> dict[str, float]:
    """The tuned gains a steering-only PID uses in ``speed_mode``: the fixed-speed ones at a
    constant speed, the sampled-speed ones wherever the speed varies (sampled, or under
    gas/brake physics with a speed controller)."""
    return TUNED_GAINS["fixed" if speed_mode == "fixed" else "sampled"]


class PIDSteering:
    """Batched PID steering on ``[heading_error*2/pi, cte/7, ...]`` observations.

    Args:
        k_heading: steer per unit of normalised heading error.
        k_cte: steer per unit of normalised CTE.
        k_cte_i: steer per (normalised CTE x second) of the CTE's integral.
        k_cte_d: steer per (normalised CTE / second) of the CTE's rate of change.
        dt: seconds between two calls (the env's step, 1/50 s).
        act_dim: 1 for ``[steer]``, 3 for ``[steer, gas, brake]`` (gas and brake are 0: in the
            speed-forced modes the env ignores them, under a mask the speed controller drives them).
        integral_limit: bound on ``|integral(c dt)|`` (normalised CTE x s), against wind-up.

    State (integral, previous CTE) is kept per row. Call :meth:`reset` before each evaluation;
    the first call after a reset sizes the state from its batch and takes the derivative as 0.
    """

    def __init__(
        self,
        k_heading: float,
        k_cte: float,
        k_cte_i: float = 0.0,
        k_cte_d: float = 0.0,
        dt: float = 1.0 / 50.0,
        *,
        act_dim: int = 1,
        integral_limit: float = 1.0,
    ) -> None:
        if act_dim not in (1, 3):
            raise ValueError(
                f"act_dim must be 1 ([steer]) or 3 ([steer, gas, brake]), got {act_dim}"
            )
        if dt <= 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.k_heading, self.k_cte = float(k_heading), float(k_cte)
        self.k_cte_i, self.k_cte_d = float(k_cte_i), float(k_cte_d)
        self.dt, self.act_dim = float(dt), act_dim
        self.integral_limit = float(integral_limit)
        self.integral: np.ndarray | None = None  # (n,), normalised CTE x s
        self.previous_cte: np.ndarray | None = None  # (n,), NaN where no previous step yet

    @classmethod
    def tuned(cls, speed_mode: str = "fixed", **kwargs: float | int) -> PIDSteering:
        """The controller with :data:`TUNED_GAINS` for ``speed_mode`` ("fixed" or "sampled")."""
        if speed_mode not in TUNED_GAINS:
            raise ValueError(f"no tuned gains for {speed_mode!r}; known {sorted(TUNED_GAINS)}")
        return cls(**{**TUNED_GAINS[speed_mode], **kwargs})

    def reset(self, n: int | None = None) -> None:
        """Clear the integral and derivative state, for ``n`` rows (None: size on next call)."""
        if n is None:
            self.integral = self.previous_cte = None
            return
        self.integral = np.zeros(n)
        self.previous_cte = np.full(n, np.nan)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Observations (n, obs_dim) or (obs_dim,) -> float32 actions (n, act_dim) or (act_dim,)."""
        obs = np.asarray(obs, dtype=np.float64)
        single = obs.ndim == 1
        batch = obs[None] if single else obs
        heading, cte = batch[:, 0], batch[:, 1]
        n = len(batch)
        if self.integral is None or len(self.integral) != n:
            self.reset(n)
        steer = self.k_cte * cte - self.k_heading * heading
        self.integral = np.clip(
            self.integral + cte * self.dt, -self.integral_limit, self.integral_limit
        )
        # NaN marks rows with no previous step: their derivative is 0, not a jump from 0.
        rate = np.nan_to_num((cte - self.previous_cte) / self.dt, nan=0.0)
        self.previous_cte = cte.copy()
        steer += self.k_cte_i * self.integral + self.k_cte_d * rate
        action = np.zeros((n, self.act_dim), dtype=np.float32)
        action[:, 0] = np.clip(steer, -1.0, 1.0)
        return action[0] if single else action

    def __repr__(self) -> str:
        return (
            f"PIDSteering(k_heading={self.k_heading:g}, k_cte={self.k_cte:g}, "
            f"k_cte_i={self.k_cte_i:g}, k_cte_d={self.k_cte_d:g}, dt={self.dt:g}, "
            f"act_dim={self.act_dim})"
        )
