"""rsl-rl-lib's ``VecEnv`` over a gymnasium vector env of PathFollowing-v0, so rsl-rl's
``OnPolicyRunner`` and PPO train on this task unchanged (agents/peers.py)."""

from __future__ import annotations

from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from rsl_rl.env import VecEnv
from tensordict import TensorDict

OBS_GROUP = "policy"
"""The one observation group: actor and critic both see the task's observation vector."""


class RslRlVecEnv(VecEnv):
    """A gymnasium ``VectorEnv`` (``autoreset_mode=SAME_STEP``) seen through rsl-rl 6's interface.

    Observations are a ``TensorDict`` ``{"policy": (num_envs, obs_dim) float32}``. ``step``
    returns rewards (num_envs,) float32, dones (num_envs,) long (terminated or truncated) and
    extras with ``time_outs`` (num_envs,) bool (truncated without terminating: the step limit
    or a completed lap, which PPO bootstraps) and ``final_obs`` (the observation after each
    finished episode's last action; other rows repeat the returned observation).

    SAME_STEP autoreset because rsl-rl stores every step it is given as a transition: in
    gymnasium's default NEXT_STEP mode the step after an episode's end only resets, and its
    zero reward and ignored action would enter the rollout as if the policy had acted.

    Also counts finished episodes (``episodes``) and keeps the last 100 episode returns
    (``recent_returns``), for progress reports.
    """

    def __init__(
        self,
        envs: gym.vector.VectorEnv,
        max_episode_length: int | None = None,
        device: str = "cpu",
        cfg: dict | None = None,
    ) -> None:
        mode = envs.metadata.get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"RslRlVecEnv needs a vector env with autoreset_mode=AutoresetMode.SAME_STEP, got "
                f"{mode}: build it as gym.vector.SyncVectorEnv(fns, "
                "autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)"
            )
        self.envs = envs
        self.num_envs = envs.num_envs
        self.num_actions = int(np.prod(envs.single_action_space.shape))
        if max_episode_length is None:
            spec = getattr(getattr(envs, "envs", [None])[0], "spec", None)
            max_episode_length = getattr(spec, "max_episode_steps", None) or 2000
        self.max_episode_length = int(max_episode_length)
        self.device = device
        self.cfg = cfg or {}
        self.episode_length_buf = torch.zeros(self.num_envs, dtype=torch.long, device=device)
        self.episodes = 0
        self.recent_returns: deque[float] = deque(maxlen=100)
        self._returns = np.zeros(self.num_envs)
        obs, _ = envs.reset()
        self._obs = self._to_obs(obs)

    def _to_obs(self, obs: np.ndarray) -> TensorDict:
        # A copy: rsl-rl keeps the returned tensors until it has stored the transition.
        tensor = torch.tensor(np.asarray(obs), dtype=torch.float32, device=self.device)
        return TensorDict({OBS_GROUP: tensor}, batch_size=[self.num_envs], device=self.device)

    def get_observations(self) -> TensorDict:
        return self._obs

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """One step of every env; actions (num_envs, num_actions), out-of-box values are the
        env's to clip (PathFollowing-v0 clips finite actions to its box)."""
        action = actions.detach().cpu().numpy().astype(np.float32).reshape(self.num_envs, -1)
        obs, reward, terminated, truncated, info = self.envs.step(action)
        done = terminated | truncated
        self._obs = self._to_obs(obs)
        final = self._obs[OBS_GROUP].clone()
        if done.any():
            for k in np.flatnonzero(done):
                final[k] = torch.as_tensor(info["final_obs"][k], dtype=torch.float32)
        self._returns += reward
        for k in np.flatnonzero(done):
            self.recent_returns.append(float(self._returns[k]))
        self._returns[done] = 0.0
        self.episodes += int(done.sum())
        dones = torch.as_tensor(done, dtype=torch.long, device=self.device)
        self.episode_length_buf += 1
        self.episode_length_buf[dones.bool()] = 0
        extras: dict[str, Any] = {
            "time_outs": torch.as_tensor(truncated & ~terminated, device=self.device),
            "final_obs": TensorDict(
                {OBS_GROUP: final}, batch_size=[self.num_envs], device=self.device
            ),
        }
        rewards = torch.as_tensor(reward, dtype=torch.float32, device=self.device)
        return self._obs, rewards, dones, extras

    def close(self) -> None:
        self.envs.close()
