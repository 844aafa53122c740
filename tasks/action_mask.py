"""Action masking: scripted controllers drive some of [steer, gas, brake] instead of the agent."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np

from tasks.path_following import InvalidActionError

Speeds = TypeVar("Speeds")  # numpy arrays or scalars, or torch tensors: anything with .clip
Controller = Callable[[dict[str, Any]], np.ndarray]
"""Maps the latest step's ``info`` to a full [steer, gas, brake] action, shape (3,)."""


class SpeedTrackingController:
    """Proportional gas/brake on the rear wheel's speed towards ``info["target_speed"]``.

    Both speeds are wheel angular speeds (rad/s), the unit of the paper's speed feature.

    Args:
        gas_gain: gas per rad/s below the target.
        brake_gain: brake per rad/s above the target plus ``deadband``.
        deadband: rad/s of overshoot tolerated before braking (coasting slows the car anyway).
        max_brake: brake cap; Car locks the wheels at 0.9 and above.
    """

    def __init__(
        self,
        gas_gain: float = 0.1,
        brake_gain: float = 0.05,
        deadband: float = 2.0,
        max_brake: float = 0.8,
    ) -> None:
        self.gas_gain, self.brake_gain = gas_gain, brake_gain
        self.deadband, self.max_brake = deadband, max_brake

    def __call__(self, info: dict[str, Any]) -> np.ndarray:
        gas, brake = self.gas_brake(np.float64(info["wheel_speed"]), info["target_speed"])
        return np.array([0.0, gas, brake])

    def gas_brake(self, wheel_speed: Speeds, target_speed: Speeds | float) -> tuple[Speeds, Speeds]:
        """The law itself, elementwise on numpy arrays or torch tensors of speeds in rad/s
        (the learner applies it to replay batches): (gas, brake), each shaped as the speeds."""
        error = target_speed - wheel_speed
        gas = (self.gas_gain * error).clip(0.0, 1.0)
        brake = (-self.brake_gain * (error + self.deadband)).clip(0.0, self.max_brake)
        return gas, brake


class SpeedPlanWrapper(gym.Wrapper):
    """Set the target speed at every step from a plan of the track: the target wheel speed
    (rad/s) at each centre-line point, computed once per reset from ``env.geometry``.

    The speed-tracking controller of an :class:`ActionMaskWrapper` around it then follows
    the plan (``info["target_speed"]`` is the planned speed at the car's reference point).

    Args:
        env: a ``PathFollowing-v0`` environment in acceleration mode.
        plan: track geometry -> target wheel speed per point, shape (N,).
    """

    def __init__(self, env: gym.Env, plan: Callable[[Any], np.ndarray]) -> None:
        super().__init__(env)
        if not env.unwrapped.config.acceleration:
            raise ValueError(
                "a speed plan drives gas and brake: it needs speed_mode='acceleration'"
            )
        self.plan = plan
        self.speeds = np.zeros(0)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.speeds = np.asarray(self.plan(self.env.unwrapped.geometry), dtype=np.float64)
        return obs, self._follow(info)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._follow(info)

    def _follow(self, info: dict[str, Any]) -> dict[str, Any]:
        speed = float(self.speeds[info["segment"]])
        self.env.unwrapped.target_speed = speed
        info["target_speed"] = speed
        return info


class SpeedCommandWrapper(gym.Wrapper):
    """Gas and brake as speed commands: the agent's pedals move a target wheel speed, which
    the speed-tracking controller then follows with the real pedals.

    Each step the target moves by ``rate * (gas - brake)`` rad/s and relaxes by ``leak`` of its
    gap to ``base_speed`` (a first-order filter): a command held for about ``1 / leak`` steps
    sets the target near ``base_speed + rate / leak * (gas - brake)``, and equal pedals let it
    settle back. An action then changes the speed for about ``1 / leak`` steps instead of
    one, which is what lets the critics see what a faster or slower stretch is worth
    (docs/experiments.md#2026-12-16-gas-and-brake-as-speed-commands-speed_command-not-adopted).
    Written here because no gymnasium wrapper does this.

    ``info["applied_action"]`` keeps the agent's [steer, gas, brake] (the commands, each
    clipped to its range), which is what a learner should store; ``info["target_speed"]`` is
    the target after this step's command.

    Args:
        env: a ``PathFollowing-v0`` environment in acceleration mode, nothing masked.
        controller: drives the pedals towards ``info["target_speed"]`` (a :data:`Controller`,
            as :class:`ActionMaskWrapper`'s; its steering is ignored); None: the default
            speed-tracking controller.
        rate: rad/s per step of a full command (gas 1, brake 0).
        leak: fraction of the gap to ``base_speed`` the target loses each step, in [0, 1).
        speed_range: (low, high) rad/s the target stays within.
        base_speed: where the target starts each episode and settles back to (rad/s); by
            default the speed the task's reward pays most for (``optimal_speed``).
    """

    def __init__(
        self,
        env: gym.Env,
        controller: Controller | None,
        rate: float,
        leak: float,
        speed_range: tuple[float, float],
        base_speed: float | None = None,
    ) -> None:
        super().__init__(env)
        config = env.unwrapped.config
        if not config.acceleration:
            raise ValueError(
                "speed commands move a target that gas and brake follow: they need "
                "speed_mode='acceleration'"
            )
        self.controller = controller or SpeedTrackingController()
        self.rate, self.leak = float(rate), float(leak)
        self.low, self.high = (float(v) for v in speed_range)
        self.base_speed = config.optimal_wheel_speed() if base_speed is None else float(base_speed)
        self._info: dict[str, Any] | None = None

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        car = self.env.unwrapped
        car.target_speed = self.base_speed
        if car.config.observe_target_speed:  # the env observed the target it drew
            obs = car.observe()
        info["target_speed"] = self.base_speed
        self._info = info
        return obs, info

    def holding_command(self, speed: Any) -> tuple[Any, Any, Any]:
        """:func:`holding_command` under this wrapper's dynamics."""
        return holding_command(speed, self.rate, self.leak, self.base_speed, (self.low, self.high))

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._info is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        agent = np.asarray(action, dtype=np.float64)
        if agent.shape != (3,) or not np.isfinite(agent).all():
            raise InvalidActionError(
                f"action must be 3 finite values [steer, gas, brake], got {agent.tolist()}"
            )
        gas, brake = np.clip(agent[1:], 0.0, 1.0)
        car = self.env.unwrapped
        target = car.target_speed + self.rate * (gas - brake)
        target -= self.leak * (car.target_speed - self.base_speed)
        car.target_speed = min(max(target, self.low), self.high)
        follow = self.controller({**self._info, "target_speed": car.target_speed})
        obs, reward, terminated, truncated, info = self.env.step(
            np.array([agent[0], follow[1], follow[2]])
        )
        info["applied_action"][1:] = (gas, brake)
        info["target_speed"] = car.target_speed
        self._info = info
        return obs, reward, terminated, truncated, info


def zero_controller(info: dict[str, Any]) -> np.ndarray:
    """No steering, gas or brake."""
    return np.zeros(3)


class ActionMaskWrapper(gym.Wrapper):
    """Replace the masked action dimensions with a scripted controller's values.

    The environment's action must be [steer, gas, brake] (acceleration mode, or
    ``full_action=True``). ``info["applied_action"]`` holds what the car received, after the
    controller's values were put in and the environment clipped the result; that is what a
    learner should store. Values the agent sends in masked dimensions are ignored, NaN included.

    Args:
        env: a ``PathFollowing-v0`` environment with a 3-dimensional action.
        masked: three booleans over [steer, gas, brake]; True means the controller drives it.
        controller: callable from the latest ``info`` to a (3,) action; by default the
            speed-tracking controller.
    """

    def __init__(
        self, env: gym.Env, masked: Sequence[bool], controller: Controller | None = None
    ) -> None:
        super().__init__(env)
        if env.action_space.shape != (3,):
            raise ValueError(
                "ActionMaskWrapper needs the [steer, gas, brake] action: make the env with "
                f"speed_mode='acceleration' or full_action=True (its action shape is "
                f"{env.action_space.shape})"
            )
        self.masked = np.asarray(masked, dtype=bool)
        if self.masked.shape != (3,):
            raise ValueError(f"masked must be 3 booleans over [steer, gas, brake], got {masked}")
        self.controller = controller or SpeedTrackingController()
        self._info: dict[str, Any] | None = None

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._info = info
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._info is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        agent = np.asarray(action, dtype=np.float64)
        if agent.shape != (3,):
            raise InvalidActionError(
                f"action must have shape (3,) ([steer, gas, brake]), got shape {agent.shape}"
            )
        merged = np.where(self.masked, self.controller(self._info), agent)
        obs, reward, terminated, truncated, info = self.env.step(merged)
        self._info = info
        return obs, reward, terminated, truncated, info


def holding_command(
    speed: Any,
    rate: float,
    leak: float,
    base_speed: float,
    speed_range: tuple[float, float],
) -> tuple[Any, Any, Any]:
    """The speed command that holds a target of ``speed`` rad/s where it is, under
    :class:`SpeedCommandWrapper`'s dynamics: ``rate * (gas - brake)`` cancels the leak's pull
    ``leak * (speed - base_speed)``, with gas and brake centred on 0.5.

    ``speed``: a numpy array or torch tensor of wheel speeds, rad/s, any shape. Returns
    (gas, brake, held), each of ``speed``'s shape and kind: ``held`` is False where no command
    holds the speed (outside ``speed_range``, or needing ``|gas - brake| > 1``), and gas and
    brake there are meaningless.
    """
    low, high = speed_range
    difference = leak * (speed - base_speed) / rate
    held = (speed >= low) & (speed <= high) & (abs(difference) <= 1.0)
    return 0.5 + difference / 2, 0.5 - difference / 2, held
