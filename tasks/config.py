"""Validated arguments of ``PathFollowing-v0``; every default is the paper's (docs/reference.md)."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, PositiveInt, model_validator

from tasks.rewards import ACCELERATION_TERMS, EXTRA_TERMS, TERM_NAMES
from tasks.track import SegmentRule

SpeedMode = Literal["fixed", "sampled", "acceleration"]
SPEED_FLOOR, SPEED_SPAN = 0.01, 0.99  # the paper maps speeds to [0.01, 1] so speed is never 0


class TaskConfig(BaseModel):
    """Keyword arguments of :class:`tasks.PathFollowingEnv`.

    Speeds are wheel angular speeds (``Car.wheels[k].omega``, rad/s), as the paper's code uses.
    The episode's step limit is gymnasium's: ``gymnasium.make(..., max_episode_steps=N)``
    (registered default 2000, reported as a truncation).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    speed_mode: SpeedMode = Field(
        "fixed",
        description="fixed: constant wheel speed `speed`; sampled: a constant drawn per episode "
        "from `speed_range`; acceleration: the action is [steer, gas, brake].",
    )
    speed: PositiveFloat = Field(50.0, description="Wheel speed in fixed mode (rad/s).")
    speed_range: tuple[PositiveFloat, PositiveFloat] = Field(
        (10.0, 80.0),
        description="(min, max) of the per-episode speed in sampled mode, and of the target "
        "speed in acceleration mode (rad/s).",
    )
    speed_distribution: Literal["uniform", "normal"] = Field(
        "uniform",
        description="uniform, as the authors' code (Table 2); normal, as the paper's text: mean "
        "at the range's centre, std a sixth of its width, clipped to the range.",
    )
    speed_change_prob: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="Within-episode speed profile: per-step probability that the target speed "
        "is redrawn from `speed_profile_range` (0 keeps it constant; 0.01 changes it every "
        "2 s on average).",
    )
    speed_profile_range: tuple[PositiveFloat, PositiveFloat] | None = Field(
        None, description="Range of within-episode target speeds; defaults to `speed_range`."
    )
    observe_speed: bool | None = Field(
        None,
        description="Append the normalised speed to [heading, cte]. Default: the paper's "
        "(not in fixed mode, yes otherwise).",
    )
    speed_obs_range: tuple[float, PositiveFloat] | None = Field(
        None,
        description="(lo, hi) mapped to [0.01, 1] by the speed feature. Default: the paper's, "
        "(10, 80) for the constant speed of fixed/sampled modes, (0, 150) for wheel speed in "
        "acceleration mode. A curriculum should set one range for every stage.",
    )
    segment_rule: SegmentRule = Field(
        "paper",
        description="How the reference segment of the observation is chosen. paper: the "
        "authors' rule (docs/reference.md, Observation): distance to a segment's extended line up "
        "to one segment length before its start, closing segment never searched; nearest: "
        "the true nearest segment, closing segment included.",
    )
    lookahead: tuple[PositiveFloat, ...] = Field(
        (),
        description="Distances ahead along the centre line (world units) at which the change "
        "of track heading is observed, each divided by pi; appended after the paper's vector.",
    )
    observe_target_speed: bool = Field(
        False, description="Append the normalised target speed (same scale as the speed)."
    )
    observe_motion: bool = Field(
        False,
        description="Append the car's motion, what a driver feels of a slide: yaw rate / 4 "
        "rad/s, sideways velocity / 20 and the driven rear wheels' slip (ground speed less the "
        "car's forward speed) / 20, world units/s. Outside the paper.",
    )
    full_action: bool = Field(
        False,
        description="Always take [steer, gas, brake]; in fixed/sampled modes gas and brake are "
        "then ignored (applied as 0). Lets one agent keep one action layout across stages.",
    )

    reward_shift: float = Field(10.0, description="R_shift (REWARD_VSHIFT).")
    variance_scale: float = Field(200.0, description="V_scale (VARIANCE_RESCALE).")
    variance_window: int = Field(20, ge=2, description="N_prev (NUM_PREV_ERRORS), steps.")
    penalize_oscillations: bool = Field(True, description="False drops the variance term.")
    off_road_penalty: float = Field(1000.0, description="OFF_ROAD_PENALTY, subtracted.")
    off_road_cte: PositiveFloat = Field(
        7.0, description="|CTE| beyond which the car is off road (world units)."
    )
    cte_margin: float = Field(
        0.5,
        ge=0.0,
        description="|CTE| (world units) beyond which the `cte_excess` term prices each step "
        "by how far past it the car runs; outside the paper (the term weighs 0 unless named).",
    )
    brake_scale: float = Field(20.0, description="B_scl.")
    optimal_speed: float = Field(0.5, description="S_opt, on the normalised speed.")
    speed_error_scale: float = Field(10.0, description="E_scl.")
    low_speed_threshold: float = Field(0.1, description="Normalised speed below which P_spd1.")
    low_speed_penalty: float = Field(25.0, description="P_spd1, subtracted.")
    stall_speed_threshold: float = Field(0.05, description="Normalised speed below which P_spd2.")
    stall_penalty: float = Field(1000.0, description="P_spd2, subtracted on top of P_spd1.")
    stall_timeout: PositiveInt | None = Field(
        None,
        description="Acceleration mode: end the episode (terminated, the off-road penalty in "
        "place of the step's reward, as for leaving the road) once the speed feature has "
        "stayed below `low_speed_threshold` for this many consecutive steps. The car starts "
        "at rest, so allow it time to get going. None (the paper): standing still only costs "
        "the per-step low-speed penalty, which a critic learns only by bootstrapping, slowly; "
        "leaving the road costs at once, so TD3 learns to stand still first.",
    )
    reward_weights: dict[str, float] | None = Field(
        None,
        description=f"Weight of each named term {list(TERM_NAMES)}. Default: 1 for the "
        "steering terms, 1 for the gas/brake terms in acceleration mode only (the paper), and 0 "
        f"for the terms outside the paper {list(EXTRA_TERMS)}.",
    )

    @model_validator(mode="after")
    def _check(self) -> TaskConfig:
        for name in ("speed_range", "speed_profile_range", "speed_obs_range"):
            value = getattr(self, name)
            if value is not None and value[0] > value[1]:
                raise ValueError(f"{name} must be (min, max) with min <= max, got {value}")
        if self.reward_weights is not None:
            unknown = sorted(set(self.reward_weights) - set(TERM_NAMES))
            if unknown:
                raise ValueError(f"reward_weights: unknown terms {unknown}; known {TERM_NAMES}")
        return self

    @property
    def acceleration(self) -> bool:
        return self.speed_mode == "acceleration"

    def resolved_weights(self) -> dict[str, float]:
        """Weight of every term in TERM_NAMES order, defaults filled in."""
        on = {name: 1.0 for name in TERM_NAMES}
        on.update({name: 0.0 for name in EXTRA_TERMS})
        if not self.acceleration:
            on.update({name: 0.0 for name in ACCELERATION_TERMS})
        on.update(self.reward_weights or {})
        return on

    def resolved_observe_speed(self) -> bool:
        return self.speed_mode != "fixed" if self.observe_speed is None else self.observe_speed

    def resolved_speed_obs_range(self) -> tuple[float, float]:
        if self.speed_obs_range is not None:
            return self.speed_obs_range
        return (0.0, 150.0) if self.acceleration else (10.0, 80.0)

    def speed_feature(self, speed: float | np.ndarray) -> float | np.ndarray:
        """The observation's speed_n of a wheel speed (rad/s); floats or arrays."""
        lo, hi = self.resolved_speed_obs_range()
        return (speed - lo) * (SPEED_SPAN / (hi - lo)) + SPEED_FLOOR

    def wheel_speed(self, feature: float | np.ndarray) -> float | np.ndarray:
        """Inverse of :meth:`speed_feature`: the wheel speed (rad/s) of a speed_n."""
        lo, hi = self.resolved_speed_obs_range()
        return (feature - SPEED_FLOOR) * ((hi - lo) / SPEED_SPAN) + lo

    def optimal_wheel_speed(self) -> float:
        """The wheel speed (rad/s) the reward pays most for (``optimal_speed``): where a speed
        command's target starts and settles back to."""
        return float(self.wheel_speed(self.optimal_speed))
