"""A stage's environments and agent: the env factory, the speed controller, the TD3 that fits
the run's layout, and the deterministic evaluation of it."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agents.td3 import TD3
from curriculum.config import LayoutConfig, RunConfig, SpeedCommandConfig, StageConfig
from tasks.action_mask import SpeedTrackingController
from tasks.evaluation import TrainingTracks, evaluate, make_env
from tasks.metrics import EpisodeRecord, compute_metrics

STEADY_COMMAND = 0.5
"""Gas and brake that keep a speed command's target (equal, so they cancel); mid-range, where
the actor's tanh has its full gradient."""


def stage_env_fn(
    stage: StageConfig,
    layout: LayoutConfig | None,
    speed_plan: Callable[[Any], np.ndarray] | None = None,
) -> Callable[[], gym.Env]:
    """A factory for one environment of ``stage`` (picklable, for vector envs); with
    ``speed_plan`` the target speed follows it (tasks.action_mask.SpeedPlanWrapper)."""
    return functools.partial(
        make_env,
        stage.task_config(layout),
        max_episode_steps=stage.max_episode_steps,
        masked=stage.masked,
        controller=stage_controller(stage),
        speed_plan=speed_plan,
        speed_command=_wrapper_args(stage.speed_command),
    )


def _wrapper_args(command: SpeedCommandConfig | None) -> dict | None:
    """SpeedCommandWrapper's keywords."""
    return None if command is None else command.model_dump()


def stage_controller(stage: StageConfig) -> SpeedTrackingController:
    """The speed-tracking controller with the stage's gains."""
    c = stage.speed_controller
    return SpeedTrackingController(c.gas_gain, c.brake_gain, c.deadband, c.max_brake)


class SteadySpeed:
    """Actions with gas and brake replaced by what the stage's speed controller does at their
    states' observed speed, keeping the speed the stage's reward pays most for
    (``optimal_speed``): the warm start's and TD3+BC's reference under ``speed_controller``.
    Under ``speed_command`` that is the command that keeps the target there, 0.5 and 0.5.

    Called as ``steady(obs, action)`` on tensors (B, obs_dim) and (B, 3); the steering
    column is ``action``'s. ``speed`` is the wheel speed it keeps, rad/s.
    """

    def __init__(self, stage: StageConfig, layout: LayoutConfig | None, speed_col: int) -> None:
        self.task = stage.task_config(layout)
        self.controller = stage_controller(stage)
        self.speed = self.task.optimal_wheel_speed()
        self.speed_col = speed_col
        self.command = stage.speed_command is not None

    def __call__(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if self.command:
            steady = torch.full_like(action[:, 0], STEADY_COMMAND)
            return torch.stack([action[:, 0], steady, steady], dim=-1)
        wheel = self.task.wheel_speed(obs[:, self.speed_col])
        gas, brake = self.controller.gas_brake(wheel, self.speed)
        return torch.stack([action[:, 0], gas, brake], dim=-1)


def build_agent(config: RunConfig, env: gym.Env) -> TD3:
    space = env.action_space
    return TD3(
        env.observation_space.shape[0],
        space.shape[0],
        space.low,
        space.high,
        config.agent,
        seed=config.seed,
        mirror_signs=env.unwrapped.mirror_signs,
    )


def evaluate_agent(
    agent: TD3,
    stage: StageConfig,
    layout: LayoutConfig | None,
    seeds: list[int],
    policy: Callable[[np.ndarray], np.ndarray] | None = None,
    record_positions: bool = False,
) -> tuple[dict[str, Any], list[EpisodeRecord]]:
    """Deterministic policy on the given track seeds; (metrics, episodes). ``policy``: what
    drives, (n, obs_dim) -> (n, act_dim); None: ``agent.evaluate_act``."""
    env_fn = stage_env_fn(stage, layout)
    return evaluate_policy(policy or agent.evaluate_act, seeds, env_fn, record_positions)


def evaluate_policy(
    policy: Callable[[np.ndarray], np.ndarray],
    seeds: list[int],
    env_fn: Callable[[], gym.Env],
    record_positions: bool = False,
) -> tuple[dict[str, Any], list[EpisodeRecord]]:
    """``policy`` ((n, obs_dim) -> (n, act_dim)) for one episode on each track of ``seeds``
    in envs from ``env_fn``: (metrics, episodes). Every evaluation of a run, a peer or
    `curriculum eval` drives through here."""
    episodes = evaluate(policy, seeds, env_fn, record_positions=record_positions)
    return compute_metrics(episodes), episodes


def training_env(stage: StageConfig, layout: LayoutConfig | None, seed: int) -> gym.Env:
    """A training env whose every episode is on a fresh training-only track."""
    return TrainingTracks(stage_env_fn(stage, layout)(), seed)
