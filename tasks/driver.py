"""A scripted driver that reads the car itself: its pose, velocity and wheel speeds.

The observation (heading error, CTE, a speed feature) is what a learner sees; a controller
that plans along the track and tracks ground speed needs more. :class:`DriverWrapper` gives
it the track's geometry at each reset and the car's :class:`CarState` at each step, and
drives the whole [steer, gas, brake] action, whatever the policy sends.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from tasks.track import TrackGeometry


@dataclass(frozen=True)
class CarState:
    """The car after a step, in world units, seconds and radians.

    ``angle`` is Box2D's hull angle (unwrapped; the car heads ``(-sin, cos)`` of it, as the
    track heads ``(-sin beta, cos beta)``); ``wheel_omega`` the four wheels' angular speeds
    (rad/s: front left, front right, rear left, rear right; gas drives the rear two), whose
    ground speed is ``wheel_radius * omega``. ``segment`` and ``arc_length`` are the env's
    reference segment and distance along the centre line (``info``'s)."""

    x: float
    y: float
    angle: float
    vx: float
    vy: float
    wheel_omega: tuple[float, float, float, float]
    wheel_radius: float
    segment: int
    arc_length: float

    @property
    def speed(self) -> float:
        """Ground speed, world units/s."""
        return math.hypot(self.vx, self.vy)


class Driver(Protocol):
    """One episode's driver: the car's state -> action [steer, gas, brake], shape (3,)."""

    def __call__(self, state: CarState) -> np.ndarray: ...


DriverFactory = Callable[[TrackGeometry], Driver]
"""Builds a track's driver at each reset, from the new track's geometry."""


def car_state(env: gym.Env, info: dict[str, Any]) -> CarState:
    """The :class:`CarState` of ``env``'s car (a ``PathFollowing-v0``, any wrappers), with
    the reference segment and arc length of the step's ``info``."""
    car = env.unwrapped.car
    hull = car.hull
    velocity = hull.linearVelocity
    return CarState(
        x=float(hull.position.x),
        y=float(hull.position.y),
        angle=float(hull.angle),
        vx=float(velocity.x),
        vy=float(velocity.y),
        wheel_omega=tuple(float(w.omega) for w in car.wheels),
        wheel_radius=float(car.wheels[3].wheel_rad),
        segment=int(info["segment"]),
        arc_length=float(info["arc_length"]),
    )


class DriverWrapper(gym.Wrapper):
    """Drive every step with a scripted :data:`Driver`, built for each track at reset; the
    action the policy sends is ignored. ``info["applied_action"]`` is what the car received.

    Args:
        env: a ``PathFollowing-v0`` environment in acceleration mode.
        driver: track geometry -> that episode's driver.
    """

    def __init__(self, env: gym.Env, driver: DriverFactory) -> None:
        super().__init__(env)
        if not env.unwrapped.config.acceleration:
            raise ValueError("a driver works gas and brake: it needs speed_mode='acceleration'")
        self.make_driver = driver
        self.driver: Driver | None = None
        self._state: CarState | None = None

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.driver = self.make_driver(self.env.unwrapped.geometry)
        self._state = car_state(self.env, info)
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.driver is None or self._state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(self.driver(self._state))
        self._state = car_state(self.env, info)
        return obs, reward, terminated, truncated, info


def idle_policy(obs: np.ndarray) -> np.ndarray:
    """A policy for :func:`tasks.evaluation.evaluate` under a :class:`DriverWrapper`, which
    ignores it: zeros, shape (n, 3) for observations (n, obs_dim)."""
    return np.zeros((len(obs), 3), dtype=np.float32)
