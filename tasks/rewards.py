"""The paper's reward as named terms (docs/reference.md#reward).

Each step's reward is ``sum(weights[k] * raw[k])`` over :data:`TERM_NAMES`. The raw terms carry
the paper's constants, so with every published term weighted 1 (and the extra shaping terms 0)
the sum is the published reward. Keeping them apart
lets a curriculum switch terms on (the gas/brake terms) and relabel stored transitions exactly.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

TERM_NAMES: tuple[str, ...] = (
    "centre",  # R_shift - cte_n^2, while on the road
    "oscillation",  # -V_scale * Var(last N cte_n), once N steps have passed
    "off_road",  # -OFF_ROAD_PENALTY on the step that leaves the road (replaces every other term)
    "gas",  # gas, as applied
    "brake",  # -B_scl * brake, as applied
    "speed",  # E_scl * (1 - |speed_n - S_opt|)
    "low_speed",  # -P_spd1 when speed_n < 0.1, a further -P_spd2 when speed_n < 0.05
    "centre_abs",  # -|cte_n| while on the road; not in the paper (weight 0 unless asked for)
    "progress",  # world units advanced along the centre line, signed; not in the paper
    "cte_excess",  # -max(|cte| - cte_margin, 0) in world units, on the road; not in the paper
)
ACCELERATION_TERMS: tuple[str, ...] = ("gas", "brake", "speed", "low_speed")
# Terms outside the published reward: they weigh 0 unless a config names them, as a
# learner-side shaping (TD3Config.reward_shaping, which evaluation never sees) or as a stage's
# own objective (progress: with it, a faster lap earns more per step; cte_excess: a price on
# the stretches, mostly bends, where the car runs wider than a margin).
EXTRA_TERMS: tuple[str, ...] = ("centre_abs", "progress", "cte_excess")
TERM_INDEX = {name: k for k, name in enumerate(TERM_NAMES)}


STORED_TERM_CONSTANTS: tuple[str, ...] = (
    "reward_shift",
    "variance_scale",
    "variance_window",
    "penalize_oscillations",
    "off_road_penalty",
    "off_road_cte",
    "cte_margin",
    "brake_scale",
    "optimal_speed",
    "speed_error_scale",
    "low_speed_threshold",
    "low_speed_penalty",
    "stall_speed_threshold",
    "stall_penalty",
    "stall_timeout",
    "speed_obs_range",
)
"""TaskConfig keys that stored raw terms, or stored ``terminated`` flags, depend on:
relabelling changes weights only, so stages that share a replay buffer must agree on these."""


class RewardConstants(Protocol):
    """Attribute view of the reward constants (a :class:`tasks.config.TaskConfig` qualifies)."""

    reward_shift: float
    variance_scale: float
    penalize_oscillations: bool
    off_road_penalty: float
    cte_margin: float
    brake_scale: float
    optimal_speed: float
    speed_error_scale: float
    low_speed_threshold: float
    low_speed_penalty: float
    stall_speed_threshold: float
    stall_penalty: float


def raw_terms(
    *,
    cte_n: float,
    cte_variance: float | None,
    off_road: bool,
    gas: float,
    brake: float,
    speed_n: float,
    c: RewardConstants,
    cte: float,
    progress: float = 0.0,
) -> list[float]:
    """Unweighted reward terms of one step, in TERM_NAMES order.

    Plain floats rather than numpy: this runs every env step, where numpy's per-call overhead
    on eight numbers would cost more than the arithmetic.

    Args:
        cte_n: this step's CTE divided by the road half-width (dimensionless).
        cte_variance: population variance of the last ``variance_window`` values of ``cte_n``
            including this one, or None while fewer have been recorded (the term is then 0).
        off_road: whether the car left the road this step.
        gas, brake: the applied (clipped) gas and brake in [0, 1].
        speed_n: the normalised speed feature of the observation.
        c: the reward constants.
        progress: world units the car advanced along the centre line this step (negative
            when it went backwards).
        cte: this step's CTE in world units (``cte_excess`` is priced in them).
    """
    if off_road:
        return [0.0, 0.0, -c.off_road_penalty, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    oscillation = 0.0
    if c.penalize_oscillations and cte_variance is not None:
        oscillation = -c.variance_scale * cte_variance
    low_speed = 0.0
    if speed_n < c.low_speed_threshold:
        low_speed -= c.low_speed_penalty
    if speed_n < c.stall_speed_threshold:
        low_speed -= c.stall_penalty
    return [
        c.reward_shift - cte_n * cte_n,
        oscillation,
        0.0,
        gas,
        -c.brake_scale * brake,
        c.speed_error_scale * (1.0 - abs(speed_n - c.optimal_speed)),
        low_speed,
        -abs(cte_n),
        progress,
        -max(abs(cte) - c.cte_margin, 0.0),
    ]


def weight_vector(weights: dict[str, float]) -> np.ndarray:
    """Weights as an array in TERM_NAMES order; missing names weigh 0."""
    unknown = set(weights) - set(TERM_NAMES)
    if unknown:
        raise ValueError(f"unknown reward terms {sorted(unknown)}; known: {list(TERM_NAMES)}")
    return np.array([float(weights.get(name, 0.0)) for name in TERM_NAMES])
