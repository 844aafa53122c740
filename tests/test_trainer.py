"""The trainer feeds the critics (reward - reward_offset) * reward_scale, replay keeps rewards."""

import gymnasium as gym
import numpy as np
import pytest

from agents.config import TD3Config
from agents.replay import ReplayBuffer
from agents.td3 import TD3
from agents.trainer import Trainer
from tasks.evaluation import make_env


@pytest.mark.parametrize(("offset", "scale"), [(0.0, 1.0), (10.0, 1.0), (10.0, 0.1)])
def test_learner_sees_shifted_scaled_rewards(offset, scale):
    config = TD3Config(
        batch_size=8,
        warmup_steps=0,
        reward_offset=offset,
        reward_scale=scale,
        num_envs=2,
        min_gradient_steps=3,
    )
    envs = gym.vector.SyncVectorEnv([lambda: make_env(max_episode_steps=20)] * 2)
    agent = TD3(2, 1, -1, 1, config)
    buffer = ReplayBuffer(100, 2, 1, 7)
    trainer = Trainer(agent, buffer, config)
    trainer.set_envs(envs, seed=0)
    seen = []
    update = agent.update
    agent.update = lambda batch: (seen.append(batch.reward.clone()), update(batch))[1]
    trainer.iteration()
    stored = buffer.stored().reward.numpy()
    assert stored.min() > 0  # the environment's rewards, on the road: about +10 a step
    rewards = np.concatenate([s.numpy() for s in seen])
    assert len(seen) == max(trainer.env_steps, 3)
    assert set(np.round(rewards, 4)) <= set(np.round((stored - offset) * scale, 4))
    envs.close()
