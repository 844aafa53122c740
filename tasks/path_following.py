"""``PathFollowing-v0``: keep CarRacing's car on the centre line, without drawing pixels.

The paper's environment (docs/reference.md) on top of gymnasium's own CarRacing: its track
generator, its Box2D world and contact listener, ``car_dynamics.Car`` and its renderer are reused
unchanged (``Car.step`` runs as tasks/car_dynamics.py's plain-float copy, bit for bit the same).
What is new is the step: no 96x96 frame is drawn unless a render mode asks for one, the
observation is the paper's normalised vector, and the reward is the paper's, as named terms.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.box2d.car_racing import FPS, CarRacing
from gymnasium.utils import EzPickle

from tasks.car_dynamics import step_car
from tasks.config import TaskConfig
from tasks.rewards import TERM_NAMES, raw_terms, weight_vector
from tasks.track import ROAD_HALF_WIDTH, TrackGeometry

DT = 1.0 / FPS  # seconds per step (50 steps = 1 s)
YAW_RATE_SCALE = 4.0  # rad/s shown as 1: a bend of radius 15 at 60 units/s
SLIP_SCALE = 20.0  # world units/s shown as 1: a spin slides sideways at 20-40


class InvalidActionError(gym.error.InvalidAction, ValueError):
    """An action of the wrong shape, or holding NaN or inf."""


class PathFollowingEnv(CarRacing):
    """Follow the centre of a random CarRacing track; see :class:`tasks.config.TaskConfig`.

    Observation (float32): ``[heading_error * 2/pi, cte / 7]``, then ``speed_n`` in sampled and
    acceleration modes, then the optional extras (look-ahead heading changes / pi, target speed,
    then the car's motion: yaw rate / 4 rad/s, sideways velocity / 20 and the driven rear
    wheels' slip / 20, world units/s).
    Action: ``[steer]`` in [-1, 1] (+1 full right), or ``[steer, gas, brake]`` in
    [-1, 1] x [0, 1] x [0, 1] in acceleration mode (or with ``full_action=True``).
    Finite actions outside the box are clipped to it; the reward uses the clipped values.
    Episodes end off road (terminated), when every tile has been visited (lap complete,
    truncated) or at gymnasium's step limit (truncated).
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": FPS}

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        self.config = TaskConfig(**kwargs)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        # lap_complete_percent > 1 switches off CarRacing's own "95 % then tile 0" lap rule:
        # the paper's lap is complete when every tile has been visited.
        super().__init__(render_mode=render_mode, lap_complete_percent=1.01)
        EzPickle.__init__(self, render_mode=render_mode, **kwargs)

        c = self.config
        self._accel = c.acceleration
        self._three_actions = c.acceleration or c.full_action
        if self._three_actions:
            self.action_space = spaces.Box(
                np.array([-1.0, 0.0, 0.0], np.float32), np.array([1.0, 1.0, 1.0], np.float32)
            )
        else:
            self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._observe_speed = c.resolved_observe_speed()
        self._lookahead = np.asarray(c.lookahead, dtype=np.float64)
        self.obs_names = (
            ["heading_error", "cte"]
            + (["speed"] if self._observe_speed else [])
            + [f"heading_change_{d:g}" for d in c.lookahead]
            + (["target_speed"] if c.observe_target_speed else [])
            + (["yaw_rate", "lateral_velocity", "wheel_slip"] if c.observe_motion else [])
        )
        shape = (len(self.obs_names),)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)
        # Mirroring the world about the track's tangent flips every left/right quantity and
        # keeps the rest; car, road and reward are mirror-symmetric, so (obs * obs_sign,
        # action * action_sign) is as valid a transition as the original, with the same reward.
        sign = {"heading_error": -1.0, "cte": -1.0, "speed": 1.0, "target_speed": 1.0}
        sign |= {"yaw_rate": -1.0, "lateral_velocity": -1.0, "wheel_slip": 1.0}
        self.mirror_signs = (
            np.array([sign.get(n, -1.0) for n in self.obs_names]),  # heading changes flip
            np.array([-1.0, 1.0, 1.0] if self._three_actions else [-1.0]),  # steer flips
        )
        self._weights = weight_vector(c.resolved_weights()).tolist()
        self._profile_range = c.speed_profile_range or c.speed_range
        self._resetting = False
        self._reset_options: dict[str, Any] = {}
        self.geometry: TrackGeometry | None = None
        self.target_speed = c.speed

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Generate a track (seeded by ``seed``) and place the car at rest on its first point.

        ``options={"speed": v}`` fixes this episode's constant/target speed (rad/s).
        """
        self._reset_options = options or {}
        self._resetting = True
        try:
            super().reset(seed=seed)  # CarRacing's track, car and first physics step
        finally:
            self._resetting = False
        self.geometry = TrackGeometry(self.track, self.config.segment_rule)
        self._steps = 0
        self._slow_steps = 0  # consecutive steps below the low-speed threshold
        self._cte_window = [0.0] * self.config.variance_window
        self._cte_sum = self._cte_sum2 = 0.0
        self.episode_return = 0.0
        self.applied_action = np.zeros(self.action_space.shape, dtype=np.float64)
        obs, info = self._observe()
        self._arc = info["arc_length"]  # the progress term's reference
        info.update(
            reward_terms=dict.fromkeys(TERM_NAMES, 0.0),
            raw_reward_terms=np.zeros(len(TERM_NAMES)),
            off_road=False,
            stalled=False,
            lap_complete=False,
            applied_action=self.applied_action.copy(),
        )
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._resetting:  # CarRacing.reset() runs one physics step with no action
            # The authors' reset step already runs at the new episode's speed. The speed is
            # drawn here, after CarRacing built the track, so one seed gives one track in
            # every speed mode.
            self.target_speed = self._episode_speed(self._reset_options)
            self._advance(0.0, 0.0, 0.0)
            return None, 0.0, False, False, {}
        if self.geometry is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        steer, gas, brake = self._validate(action)
        c = self.config

        if c.speed_change_prob > 0.0 and self.np_random.random() < c.speed_change_prob:
            self.target_speed = self._draw_speed(self._profile_range)
        self._advance(steer, gas, brake)
        self._steps += 1
        obs, info = self._observe()

        progress = self.geometry.advance(self._arc, info["arc_length"])
        self._arc = info["arc_length"]
        cte_n = info["cte"] / ROAD_HALF_WIDTH
        # Running sums over a ring buffer of the last N cte_n: O(1) per step, no numpy call.
        window, n = self._cte_window, len(self._cte_window)
        k = self._steps % n
        self._cte_sum += cte_n - window[k]
        self._cte_sum2 += cte_n * cte_n - window[k] * window[k]
        window[k] = cte_n
        variance = None
        if self._steps > n:  # the authors' code: from the episode's (N+1)-th step on
            mean = self._cte_sum / n
            variance = max(self._cte_sum2 / n - mean * mean, 0.0)
        off_road = abs(info["cte"]) > c.off_road_cte
        speed_n = self._speed_feature()
        self._slow_steps = self._slow_steps + 1 if speed_n < c.low_speed_threshold else 0
        stalled = (
            self._accel and c.stall_timeout is not None and self._slow_steps >= c.stall_timeout
        )
        raw = raw_terms(
            cte_n=cte_n,
            cte_variance=variance,
            off_road=off_road or stalled,
            gas=gas,
            brake=brake,
            speed_n=speed_n,
            c=c,
            progress=progress,
            cte=info["cte"],
        )
        weighted = [w * r for w, r in zip(self._weights, raw, strict=True)]
        reward = sum(weighted)
        self.episode_return += reward
        self.reward = self.episode_return  # what CarRacing's renderer prints
        lap_complete = self.tile_visited_count >= len(self.track)
        info.update(
            reward_terms=dict(zip(TERM_NAMES, weighted, strict=True)),
            raw_reward_terms=np.array(raw),
            off_road=off_road,
            stalled=stalled,
            lap_complete=lap_complete and not (off_road or stalled),
            applied_action=self.applied_action.copy(),
        )
        if self.render_mode == "human":
            self.render()
        ended = off_road or stalled
        return obs, reward, ended, lap_complete and not ended, info

    # ------------------------------------------------------------------ internals
    def _validate(self, action: Any) -> tuple[float, float, float]:
        """Check shape and finiteness, clip to the action box; nothing is changed on error."""
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise InvalidActionError(f"action must be numeric, got {action!r}") from e
        shape = self.action_space.shape
        if a.shape != shape:
            layout = "[steer, gas, brake]" if self._three_actions else "[steer]"
            raise InvalidActionError(
                f"action must have shape {shape} ({layout}), got shape {a.shape}: {action!r}"
            )
        values = a.tolist()  # plain floats: a numpy call per check costs more than the check
        if not all(map(math.isfinite, values)):
            raise InvalidActionError(f"action holds NaN or inf: {values}")
        steer = min(max(values[0], -1.0), 1.0)
        if not self._three_actions:
            self.applied_action[0] = steer
            return steer, 0.0, 0.0
        gas = min(max(values[1], 0.0), 1.0) if self._accel else 0.0
        brake = min(max(values[2], 0.0), 1.0) if self._accel else 0.0
        self.applied_action[:] = (steer, gas, brake)
        return steer, gas, brake

    def _advance(self, steer: float, gas: float, brake: float) -> None:
        """One physics step of 1/50 s, as CarRacing's step but without drawing a frame."""
        car = self.car
        if not self._accel:
            for wheel in car.wheels:  # the paper forces a constant wheel speed
                wheel.omega = self.target_speed
        car.steer(-steer)  # the paper's +1 is a right turn; Car.steer's +1 turns left
        if self._accel:
            car.gas(gas)
            car.brake(brake)
        step_car(car, DT)  # CarRacing's car.step(DT), bit for bit, in plain floats
        self.world.Step(DT, 6 * 30, 2 * 30)
        self.t += DT

    def _episode_speed(self, options: dict[str, Any]) -> float:
        """This episode's constant (fixed, sampled) or target (acceleration) speed, rad/s."""
        if "speed" in options:
            return float(options["speed"])
        if self.config.speed_mode == "fixed":
            return self.config.speed
        return self._draw_speed(self.config.speed_range)

    def _draw_speed(self, bounds: tuple[float, float]) -> float:
        lo, hi = bounds
        if self.config.speed_distribution == "uniform":
            return float(self.np_random.uniform(lo, hi))
        return float(np.clip(self.np_random.normal((lo + hi) / 2, (hi - lo) / 6), lo, hi))

    def _speed_feature(self) -> float:
        """The paper's speed_n: the constant speed, or the rear wheel's speed under gas/brake."""
        if self._accel:
            return self.config.speed_feature(self.car.wheels[3].omega)
        return self.config.speed_feature(self.target_speed)

    def observe(self) -> np.ndarray:
        """The observation of the current state, shape (obs_dim,): for a wrapper that changed
        what it shows (the target speed) after reset."""
        return self._observe()[0]

    def _observe(self) -> tuple[np.ndarray, dict[str, Any]]:
        hull = self.car.hull
        position = hull.position
        x, y = position.x, position.y  # b2Vec2's .x/.y: half the cost of [0]/[1]
        i, cte, heading = self.geometry.errors_at(x, y, hull.angle)
        features = [heading * (2.0 / math.pi), cte / ROAD_HALF_WIDTH]
        if self._observe_speed:
            features.append(self._speed_feature())
        if len(self._lookahead):
            change = self.geometry.heading_change_ahead(i, self._lookahead)
            features.extend((change / math.pi).tolist())
        if self.config.observe_target_speed:
            features.append(self.config.speed_feature(self.target_speed))
        velocity = hull.linearVelocity
        if self.config.observe_motion:
            features.extend(self._motion(hull, velocity))
        info = {
            "cte": cte,
            "heading_error": heading,
            "speed": math.hypot(velocity.x, velocity.y),
            "wheel_speed": float(self.car.wheels[3].omega),
            "target_speed": float(self.target_speed),
            "segment": i,
            "arc_length": self.geometry.arc_length_at(i, x, y),
            "tiles_visited": int(self.tile_visited_count),
            "num_tiles": len(self.track),
        }
        self._last_cte = cte
        return np.asarray(features, dtype=np.float32), info

    def _motion(self, hull: Any, velocity: Any) -> tuple[float, float, float]:
        """What a driver feels of a slide: yaw rate, the car's sideways velocity and the
        driven rear wheels' slip (their ground speed less the car's forward speed, as the
        near-limit controller's traction control reads it), each scaled so that a slide
        reads about 1 (a locked wheel at speed reads -2 or less)."""
        side = hull.GetWorldVector((1.0, 0.0))  # the hull's local x; forward is local y
        forward = hull.GetWorldVector((0.0, 1.0))
        lateral = velocity.x * side.x + velocity.y * side.y
        ahead = velocity.x * forward.x + velocity.y * forward.y
        rear = self.car.wheels[2:]
        wheel = max(rear[0].omega, rear[1].omega) * rear[0].wheel_rad
        return (
            hull.angularVelocity / YAW_RATE_SCALE,
            lateral / SLIP_SCALE,
            (wheel - ahead) / SLIP_SCALE,
        )

    def _render_indicators(self, W: int, H: int) -> None:
        """CarRacing's indicator bar, plus the CTE and the target speed as text."""
        super()._render_indicators(W, H)
        import pygame  # CarRacing imports pygame anyway; here only when a frame is drawn

        font = pygame.font.Font(pygame.font.get_default_font(), 28)
        text = f"CTE {self._last_cte:+.2f}   target {self.target_speed:.0f} rad/s"
        label = font.render(text, True, (255, 255, 255), (0, 0, 0))
        self.surf.blit(label, label.get_rect(midright=(W - 20, H - H * 2.5 / 40.0)))
