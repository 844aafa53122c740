"""Classical baselines: PID steering on the paper's observation, and speed plans for gas/brake.

Observation (docs/reference.md#observation): ``obs[..., 0] = heading_error * 2/pi``
(positive: the track heads counter-clockwise of the car, so the car must turn left) and
``obs[..., 1] = cte / 7`` (positive: the car is left of the centre line, so it must turn right).
The action's +1 is a full right turn, hence

    steer = clip(-k_heading * h + k_cte * c + k_cte_i * integral(c dt) + k_cte_d * dc/dt, -1, 1)

with h, c the normalised observations and t in seconds (``dt`` = 1/50 s per step).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np
from gymnasium.envs.box2d.car_dynamics import SIZE, WHEELPOS

from tasks.driver import CarState
from tasks.track import TrackGeometry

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


# ---------------------------------------------------------------------- speed anchors
# The lap-time stage's classical anchors: PID steering (the sampled-speed gains, as the speed
# varies) with the speed-tracking controller of tasks.action_mask on gas and brake, following
# a target wheel speed per centre-line point that a speed plan gives for each track.

SpeedPlanFn = Callable[[TrackGeometry], np.ndarray]
"""A track's target wheel speed (rad/s) at each centre-line point: geometry -> shape (N,)."""


@dataclass(frozen=True)
class ConstantSpeedPlan:
    """One target wheel speed everywhere (rad/s): the best such is the first anchor."""

    speed: float

    def __call__(self, geometry: TrackGeometry) -> np.ndarray:
        return np.full(len(geometry), float(self.speed))


@dataclass(frozen=True)
class CurvatureSpeedPlan:
    """Slow for the bends ahead: a standard minimum-lap-time heuristic.

    At each point the curve limit is ``top_speed - slowdown * turning``, where ``turning`` is
    the track's total absolute heading change (radians) over the next ``window`` world units,
    never below ``floor``. The target is then the lowest of the curve limits ahead plus what
    the car can shed before reaching them: ``min_j (limit_j + braking * d_j)`` over the
    points j at distance d_j ahead, so it starts slowing a braking distance before a bend.

    Args:
        top_speed: wheel speed on straights, rad/s.
        slowdown: rad/s taken off per radian of turning within the window.
        window: world units ahead over which the turning is summed.
        floor: lowest target, rad/s.
        braking: rad/s of target the car sheds per world unit while braking.
    """

    top_speed: float = 95.0
    slowdown: float = 25.0
    window: float = 45.0
    floor: float = 75.0
    braking: float = 2.0

    def limits(self, geometry: TrackGeometry) -> np.ndarray:
        """The curve limit at each point, rad/s, shape (N,)."""
        n = len(geometry)
        turn = np.abs(geometry.heading_steps())  # point k -> k+1
        points = max(int(round(self.window / geometry.spacing)), 1)
        # Windowed sums on the loop, from a cumulative sum over the track laid out twice.
        run = np.concatenate(([0.0], np.cumsum(np.concatenate([turn, turn[:points]]))))
        turning = run[np.arange(n) + points] - run[:n]
        return np.clip(self.top_speed - self.slowdown * turning, self.floor, self.top_speed)

    def __call__(self, geometry: TrackGeometry) -> np.ndarray:
        limit = self.limits(geometry)
        span = self.top_speed - self.floor
        ahead = int(np.ceil(span / max(self.braking * geometry.spacing, 1e-9))) + 1
        shed = self.braking * geometry.spacing * np.arange(ahead)  # (ahead,)
        index = (np.arange(len(limit))[:, None] + np.arange(ahead)) % len(limit)
        return (limit[index] + shed).min(axis=1)


TUNED_SPEED_PLANS: dict[str, SpeedPlanFn] = {
    # Produced by `python benchmarks/tune_classical.py --mode anchors`: configs/full.yaml's
    # last stage, training seeds 0..19, full laps; the fastest mean lap with every lap
    # completed and none off road (how the planner's grid was refined:
    # docs/experiments.md#2026-12-18-the-curvature-planner-tuned-past-its-grids-edges).
    "constant_speed": ConstantSpeedPlan(speed=68.0),
    "curvature_planner": CurvatureSpeedPlan(
        top_speed=95.0, slowdown=30.0, window=25.0, floor=65.0, braking=4.0
    ),
}
"""The two lap-time anchors, tuned on training tracks (``curriculum eval --controller NAME``)."""


# ---------------------------------------------------------------------- near-limit anchor
# The standard racing method, as the third and strongest lap-time anchor: a friction-limited
# speed profile of the centre line, tracked in ground speed on gas and brake, with pure-pursuit
# steering. It reads the car itself (tasks.driver.CarState), not the observation.

_WHEELBASE = (WHEELPOS[0][1] - WHEELPOS[2][1]) * SIZE  # front to rear axle, world units
_REAR_AXLE = WHEELPOS[2][1] * SIZE  # along the hull's forward axis from its origin
_PROFILE_FIELDS = ("a_lat", "a_brake", "a_acc", "v_max", "look_ahead")


def _recurrence_pass(
    v: list[float], kappa: list[float], ds: list[float], a: float, a_lat: float, backward: bool
) -> None:
    """One pass of the speed profile round the loop, in place: braking (``backward``: each
    point no faster than the next one allows, ``v_i <= sqrt(v_{i+1}^2 + 2 a_eff ds_i)``) or
    traction (``v_{i+1} <= sqrt(v_i^2 + 2 a_eff ds_i)``), ``a_eff`` the friction ellipse's
    ``a sqrt(1 - (v^2 |kappa| / a_lat)^2)`` at the point the bound is taken from.

    Hand-written: each bound depends on the speed the previous one just set, through the
    ellipse, so no cumulative numpy operation computes it. One lap from the slowest point is
    exact: every bound is at least the speed it is taken from, so the slowest point is never
    lowered and the pass never needs to come round again."""
    n = len(v)
    start = min(range(n), key=v.__getitem__)
    for step in range(n):
        if backward:
            i = (start - 1 - step) % n  # bounded by its successor j
            j = (i + 1) % n
            ref, bounded, segment = j, i, i
        else:
            i = (start + step) % n  # bounds its successor
            ref, bounded, segment = i, (i + 1) % n, i
        vr = v[ref]
        used = vr * vr * kappa[ref] / a_lat
        a_eff = a * math.sqrt(max(1.0 - used * used, 0.0))
        limit = math.sqrt(vr * vr + 2.0 * a_eff * ds[segment])
        if limit < v[bounded]:
            v[bounded] = limit


def near_limit_profile(
    geometry: TrackGeometry, a_lat: float, a_brake: float, a_acc: float, v_max: float
) -> np.ndarray:
    """Quasi-steady-state minimum-lap-time speed at each centre-line point, world units/s,
    shape (N,): the lateral limit ``sqrt(a_lat / |kappa|)`` capped at ``v_max``, lowered by a
    braking pass (``a_brake``) and a traction pass (``a_acc``), both on the grip the bend
    leaves. Accelerations in world units/s^2; ``kappa`` is the heading change per world unit
    across each point (from the step before it to the step after it, averaged)."""
    points = geometry.points
    ds = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)  # point i -> i+1
    steps = geometry.heading_steps()  # point i -> i+1, radians
    kappa = np.abs(steps + np.roll(steps, 1)) / np.maximum(ds + np.roll(ds, 1), 1e-9)
    with np.errstate(divide="ignore"):
        lateral = np.sqrt(a_lat / kappa)  # inf on a straight
    v = np.minimum(lateral, v_max).tolist()
    k, d = kappa.tolist(), ds.tolist()
    _recurrence_pass(v, k, d, a_brake, a_lat, backward=True)
    _recurrence_pass(v, k, d, a_acc, a_lat, backward=False)
    return np.asarray(v)


@dataclass(frozen=True)
class NearLimitRacing:
    """The near-limit anchor's parameters; called with a track's geometry, its driver there
    (a :data:`tasks.driver.DriverFactory`).

    Args:
        a_lat: lateral grip, world units/s^2 (the tyres give about 219 in all).
        a_brake: braking deceleration of the profile, world units/s^2.
        a_acc: traction acceleration of the profile, world units/s^2.
        v_max: the profile's top speed, world units/s.
        look_ahead: pure pursuit aims at the centre-line point this many seconds ahead at the
            current ground speed.
        min_look_ahead: the aim point is never nearer than this, world units (from rest).
        gas_gain, brake_gain: gas and brake per world unit/s of ground speed below and above
            the profile.
        max_brake: brake cap (the wheels lock from about 0.72).
        slip_limit: no gas while a driven rear wheel's ground speed outruns the car by more
            than this, world units/s (traction control).
        steer_gain: the wheel angle sent, per radian of pure pursuit's kinematic one: near the
            limit the tyres slip and the kinematic angle runs wide (1.3-1.7 all held avg |CTE|
            near 0.31 on training tracks 0..19 at the issue's point, against 0.43 at 1).
    """

    a_lat: float = 210.0
    a_brake: float = 190.0
    a_acc: float = 55.0
    v_max: float = 110.0
    look_ahead: float = 0.195
    min_look_ahead: float = 5.0
    gas_gain: float = 0.5
    brake_gain: float = 0.5
    max_brake: float = 0.7
    slip_limit: float = 5.0
    steer_gain: float = 1.5

    def __str__(self) -> str:
        """The limits and the look-ahead, and any other parameter off its default (labels and
        legends; the repr, every field, keys the report's cache)."""
        shown = [
            f"{f.name}={getattr(self, f.name):g}"
            for f in fields(self)
            if f.name in _PROFILE_FIELDS or getattr(self, f.name) != f.default
        ]
        return f"NearLimitRacing({', '.join(shown)})"

    def profile(self, geometry: TrackGeometry) -> np.ndarray:
        """The target ground speed at each centre-line point, world units/s, shape (N,)."""
        return near_limit_profile(geometry, self.a_lat, self.a_brake, self.a_acc, self.v_max)

    def __call__(self, geometry: TrackGeometry) -> NearLimitDriver:
        return NearLimitDriver(self, geometry)


class NearLimitDriver:
    """:class:`NearLimitRacing` on one track: a :data:`tasks.driver.Driver`."""

    def __init__(self, params: NearLimitRacing, geometry: TrackGeometry) -> None:
        self.params = params
        self.speeds = params.profile(geometry)  # (N,), world units/s
        points = geometry.points
        # Point k's arc length from point 0 (the env's arc_length): segment k+1 starts there.
        self.arc = np.roll(geometry.arc_start, -1)
        self.lap = geometry.lap_length
        self.x, self.y = points[:, 0], points[:, 1]

    def __call__(self, state: CarState) -> np.ndarray:
        p = self.params
        v = state.speed
        s = state.arc_length
        target = float(np.interp(s, self.arc, self.speeds, period=self.lap))
        error = target - v
        gas = min(max(p.gas_gain * error, 0.0), 1.0)
        brake = min(max(-p.brake_gain * error, 0.0), p.max_brake)
        rear = max(state.wheel_omega[2], state.wheel_omega[3]) * state.wheel_radius
        if rear - v > p.slip_limit:
            gas = 0.0
        # Pure pursuit from the rear axle to the centre line look_ahead seconds ahead.
        aim = s + max(v * p.look_ahead, p.min_look_ahead)
        ax = float(np.interp(aim, self.arc, self.x, period=self.lap))
        ay = float(np.interp(aim, self.arc, self.y, period=self.lap))
        sin_a, cos_a = math.sin(state.angle), math.cos(state.angle)
        dx = ax - (state.x - sin_a * _REAR_AXLE)
        dy = ay - (state.y + cos_a * _REAR_AXLE)
        ahead = -sin_a * dx + cos_a * dy  # along the car's heading (-sin, cos)
        left = -cos_a * dx - sin_a * dy
        distance = math.hypot(ahead, left)
        # The wheel angle (radians, + left) of the arc through the aim point; Car.steer takes
        # it as its target, and the action's +1 is a right turn.
        wheel = math.atan2(2.0 * _WHEELBASE * left, distance * distance)
        steer = -p.steer_gain * wheel
        return np.array([min(max(steer, -1.0), 1.0), gas, brake])


TUNED_NEAR_LIMIT = NearLimitRacing(
    # Produced by `nice -n 10 python benchmarks/tune_classical.py --mode racing --workers 1`
    # (27 s): configs/full.yaml's last stage, training seeds 0..19, full laps; one coordinate
    # round of +-5% from issue 49's point (a_lat 210, a_brake 190, a_acc 55, v_max 110,
    # look-ahead 0.195 s; steer_gain 1.5), the fastest mean lap with every lap completed, none
    # off road, avg |CTE| <= 0.45 and max |CTE| <= 5. The lap is mostly engine-limited (full
    # gas about 2/3 of it), so a_acc and v_max barely move it; a_lat and look_ahead do.
    a_lat=220.5,
    a_brake=180.5,
    a_acc=55.0,
    v_max=110.0,
    look_ahead=0.2048,
)
"""The near-limit anchor tuned on training tracks (``curriculum eval --controller near_limit``):
world units/s^2, world units/s and seconds."""
