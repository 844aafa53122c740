"""Run a policy on fixed track seeds and record each episode (the paper's evaluation protocol)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from tasks.action_mask import (
    ActionMaskWrapper,
    Controller,
    SpeedCommandWrapper,
    SpeedPlanWrapper,
)
from tasks.config import TaskConfig
from tasks.driver import DriverFactory, DriverWrapper
from tasks.metrics import EpisodeRecord

EVAL_SEED_BASE = 1_000_000_000
"""Evaluation tracks are seeded from here up; training tracks (:class:`TrainingTracks`) below."""
TEST_SEED = 1_000_001_000
"""First of the held-out test tracks: the evaluations that choose weights stay below it
(``curriculum.config.EvalConfig``), so the final figures reported from here are on tracks
neither training nor the choice of weights saw."""

Policy = Callable[[np.ndarray], np.ndarray]
"""Batched deterministic policy: observations (n, obs_dim) -> actions (n, act_dim)."""


class TrainingTracks(gym.Wrapper):
    """Seed every unseeded reset with a fresh training seed drawn below ``EVAL_SEED_BASE``.

    So a training run never drives an evaluation track, and the sequence of training tracks is
    reproducible from ``seed`` (vector envs autoreset without a seed).
    """

    def __init__(self, env: gym.Env, seed: int | Sequence[int]) -> None:
        super().__init__(env)
        self.rng = np.random.default_rng(seed)  # its state is checkpointed by the run

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is None:
            seed = int(self.rng.integers(EVAL_SEED_BASE))
        return self.env.reset(seed=seed, options=options)


class EpisodeSpeed(gym.Wrapper):
    """Reset with ``options={"speed": speed}``: every episode runs at this constant or target
    speed (rad/s), as the authors' Table 2 ran its 10 episodes at 10 recorded speeds."""

    def __init__(self, env: gym.Env, speed: float) -> None:
        super().__init__(env)
        self.speed = float(speed)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        return self.env.reset(seed=seed, options={**(options or {}), "speed": self.speed})


def make_env(
    task: TaskConfig | dict[str, Any] | None = None,
    *,
    max_episode_steps: int = 2000,
    masked: Sequence[bool] | None = None,
    controller: Controller | None = None,
    render_mode: str | None = None,
    speed_plan: Callable[[Any], np.ndarray] | None = None,
    speed_command: dict[str, Any] | None = None,
    driver: DriverFactory | None = None,
) -> gym.Env:
    """``gymnasium.make("PathFollowing-v0")`` with the task's arguments, optionally a speed
    plan that sets the target speed along the track (:class:`SpeedPlanWrapper`) and a mask,
    or, with nothing masked, gas and brake as speed commands (``speed_command``: the keyword
    arguments of :class:`SpeedCommandWrapper` but the controller), or a scripted driver of
    the whole action (:class:`tasks.driver.DriverWrapper`, with nothing masked)."""
    kwargs = task.model_dump() if isinstance(task, TaskConfig) else dict(task or {})
    env = gym.make(
        "PathFollowing-v0",
        max_episode_steps=max_episode_steps,
        render_mode=render_mode,
        **kwargs,
    )
    if speed_plan is not None:
        env = SpeedPlanWrapper(env, speed_plan)
    if masked is not None and any(masked):
        if speed_command is not None:
            raise ValueError("speed_command is how the agent drives gas and brake; mask none")
        env = ActionMaskWrapper(env, masked, controller)
    elif speed_command is not None:
        env = SpeedCommandWrapper(env, controller, **speed_command)
    if driver is not None:
        if (masked is not None and any(masked)) or speed_command is not None:
            raise ValueError("a driver drives every action: mask none, no speed_command")
        env = DriverWrapper(env, driver)
    return env


def evaluate(
    policy: Policy,
    seeds: Sequence[int],
    env_fn: Callable[[], gym.Env],
    *,
    record_positions: bool = False,
    speeds: Sequence[float] | None = None,
) -> list[EpisodeRecord]:
    """Drive one episode per seed, all seeds side by side, the policy batched over them.

    Args:
        policy: batched, deterministic, row by row; called once per step for all tracks
            together (a finished episode's row holds its last observation).
        seeds: track seeds; episode k is the first episode of the env reset with ``seeds[k]``.
        env_fn: builds one environment (for instance ``functools.partial(make_env, task)``).
        record_positions: also keep the hull's path, shape (steps, 2), and the track, shape
            (N, 4) as CarRacing's ``env.track``, for plots.
        speeds: one constant/target speed per episode (rad/s, ``reset``'s ``options``); by
            default each env's own (fixed, or drawn after the track).
    """
    seeds = [int(s) for s in seeds]
    n = len(seeds)
    if speeds is None:
        fns = [env_fn] * n
    elif len(speeds) != n:
        raise ValueError(f"speeds: got {len(speeds)} for {n} seeds")
    else:
        fns = [lambda v=float(v): EpisodeSpeed(env_fn(), v) for v in speeds]
    # A list of envs, not gymnasium's SyncVectorEnv: that one steps every env at every step,
    # autoresetting a finished episode onto a new track until the longest lap ends, and
    # merges the info dicts key by key. Only the running envs are stepped here.
    envs = [fn() for fn in fns]
    try:
        space = envs[0].observation_space
        obs = np.zeros((n, *space.shape), dtype=space.dtype)
        target_speeds = np.zeros(n)
        for k, (env, seed) in enumerate(zip(envs, seeds, strict=True)):
            obs[k], info = env.reset(seed=seed)
            target_speeds[k] = info["target_speed"]
        tracks = [np.array(e.unwrapped.track) for e in envs] if record_positions else []
        running = np.ones(n, dtype=bool)
        cte, reward, speed, pos, arc = [], [], [], [], []
        last = {}
        while running.any():
            action = policy(obs)
            step = np.full((4, n), np.nan)  # reward, cte, speed, arc length of this step
            for k in np.flatnonzero(running):
                obs[k], step[0, k], terminated, truncated, info = envs[k].step(action[k])
                step[1:, k] = info["cte"], info["speed"], info["arc_length"]
                if terminated or truncated:
                    running[k] = False
                    last[k] = (
                        bool(info["off_road"]),
                        bool(info["stalled"]),
                        bool(info["lap_complete"]),
                        int(info["num_tiles"]),
                        int(info["tiles_visited"]),
                    )
            reward.append(step[0])
            cte.append(step[1])
            speed.append(step[2])
            arc.append(step[3])
            if record_positions:
                pos.append([tuple(e.unwrapped.car.hull.position) for e in envs])
    finally:
        for env in envs:
            env.close()
    cte, reward, speed = np.array(cte), np.array(reward), np.array(speed)
    arc = np.array(arc)
    positions = np.array(pos) if record_positions else None
    records = []
    for k, seed in enumerate(seeds):
        steps = int(np.isfinite(reward[:, k]).sum())
        off_road, stalled, lap, tiles, visited = last[k]
        records.append(
            EpisodeRecord(
                seed=seed,
                cte=cte[:steps, k],
                reward=reward[:steps, k],
                speed=speed[:steps, k],
                off_road=off_road,
                stalled=stalled,
                lap_complete=lap,
                num_tiles=tiles,
                tiles_visited=visited,
                positions=positions[:steps, k] if record_positions else np.zeros((0, 2)),
                track=tracks[k] if record_positions else np.zeros((0, 4)),
                target_speed=float(target_speeds[k]),
                arc_length=arc[:steps, k],
            )
        )
    return records
