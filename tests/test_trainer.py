"""The trainer feeds the critics (reward - reward_offset) * reward_scale, replay keeps rewards."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from pydantic import ValidationError

from agents.config import LearnerSettings, TD3BCConfig, TD3Config
from agents.replay import Batch, ReplayBuffer
from agents.td3 import TD3
from agents.trainer import Trainer
from tasks.evaluation import make_env
from tasks.rewards import TERM_INDEX, TERM_NAMES

K = len(TERM_NAMES)


def one_iteration(config, prepare=None):
    """One trainer iteration on two short-episode envs, after ``prepare(trainer)`` if given;
    returns the trainer, its buffer and every batch the agent's update was given."""
    envs = gym.vector.SyncVectorEnv([lambda: make_env(max_episode_steps=20)] * 2)
    agent = TD3(2, 1, -1, 1, config)
    buffer = ReplayBuffer(100, 2, 1, K)
    trainer = Trainer(agent, buffer, config)
    trainer.set_envs(envs, seed=0)
    if prepare is not None:
        prepare(trainer)
    seen = []
    update = agent.update
    agent.update = lambda batch: (
        seen.append(batch._replace(reward=batch.reward.clone())),
        update(batch),
    )[1]
    trainer.iteration()
    envs.close()
    return trainer, buffer, seen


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
    trainer, buffer, seen = one_iteration(config)
    stored = buffer.stored().reward.numpy()
    assert stored.min() > 0  # the environment's rewards, on the road: about +10 a step
    rewards = np.concatenate([s.reward.numpy() for s in seen])
    assert len(seen) == max(trainer.env_steps, 3)
    assert set(np.round(rewards, 4)) <= set(np.round((stored - offset) * scale, 4))


def test_reward_shaping_reaches_the_critics_only():
    """reward_shaping adds weighted raw terms to what the critics see; replay, the env's
    reward and the episode logs keep the unshaped reward."""
    config = TD3Config(
        batch_size=8, warmup_steps=0, reward_offset=10.0, reward_shaping={"centre_abs": 3.0},
        num_envs=2, min_gradient_steps=3,
    )  # fmt: skip
    trainer, buffer, seen = one_iteration(config)
    stored = buffer.stored()
    abs_cte = -stored.terms[:, TERM_INDEX["centre_abs"]].numpy()
    assert (abs_cte > 0).all()  # the car starts off the line: the term is live
    expected = set(np.round(stored.reward.numpy() - 10.0 - 3.0 * abs_cte, 4))
    for batch in seen:
        assert set(np.round(batch.reward.numpy(), 4)) <= expected
    # the env's reward is the paper's: centre + oscillation, no centre_abs in it
    paper = stored.terms[:, TERM_INDEX["centre"]] + stored.terms[:, TERM_INDEX["oscillation"]]
    np.testing.assert_allclose(stored.reward.numpy(), paper.numpy(), rtol=1e-5)
    with pytest.raises(ValueError, match="raw reward terms"):
        Trainer(trainer.agent, ReplayBuffer(100, 2, 1, 0), config)
    with pytest.raises(ValidationError, match="unknown reward terms"):
        TD3Config(reward_shaping={"centre_ab": 1.0})


def test_n_step_targets_sum_each_envs_next_critic_rewards():
    """With n_step 3 a batch row's reward is r'_0 + g r'_1 + g^2 r'_2 over the same env's
    next transitions (r' = shaped, offset reward), ending early at the episode's end, and it
    bootstraps from the last one's next_obs with gamma^m. Successors are found here by
    matching next_obs to obs, independently of the buffer's links."""
    g = 0.9
    config = TD3Config(
        batch_size=16, warmup_steps=0, reward_offset=10.0, reward_shaping={"centre_abs": 1.0},
        num_envs=2, min_gradient_steps=5, n_step=3, gamma=g,
    )  # fmt: skip
    trainer, buffer, seen = one_iteration(config)
    stored = buffer.stored()
    obs, next_obs = stored.obs.numpy(), stored.next_obs.numpy()
    critic_r = (stored.reward + stored.terms[:, TERM_INDEX["centre_abs"]] - 10.0).numpy()

    def successor(i):
        j = np.flatnonzero((obs == next_obs[i]).all(axis=1))
        assert len(j) <= 1
        return int(j[0]) if len(j) else None

    chains = 0
    for batch in seen:
        assert batch.discount is not None
        for row in range(len(batch.obs)):
            i = int(np.flatnonzero((obs == batch.obs[row].numpy()).all(axis=1))[0])
            ret, disc, last = critic_r[i], g, i
            for _ in range(2):
                j = successor(last)
                if j is None:
                    break
                ret, disc, last = ret + disc * critic_r[j], disc * g, j
            chains += disc > g**3 + 1e-9  # a chain cut short by the episode's end
            assert batch.reward[row].item() == pytest.approx(ret, abs=1e-4)
            assert batch.discount[row].item() == pytest.approx(disc)
            np.testing.assert_array_equal(batch.next_obs[row].numpy(), next_obs[last])
    assert 0 < chains < sum(len(b.obs) for b in seen)  # both kinds of row were checked
    assert trainer.state_dict()["n_step"] == 3


def test_mirrored_rows_flip_the_mirror_signs_only():
    config = TD3Config(batch_size=512, buffer_size=512, mirror_fraction=0.5)
    agent = TD3(3, 3, [-1, 0, 0], [1, 1, 1], config)
    buffer = ReplayBuffer(512, 3, 3, K)
    g = np.random.default_rng(0)
    obs, next_obs = g.uniform(0.1, 1, (512, 3)), g.uniform(0.1, 1, (512, 3))
    action = g.uniform(0.1, 1, (512, 3))
    buffer.add_batch(obs, action, g.normal(size=512), g.normal(size=(512, K)), next_obs,
                     np.zeros(512, dtype=bool))  # fmt: skip
    signs = (np.array([-1.0, -1.0, 1.0]), np.array([-1.0, 1.0, 1.0]))
    trainer = Trainer(agent, buffer, config, mirror_signs=signs)
    seen = []
    agent.update = lambda batch: seen.append(batch) or {}
    trainer.learn(4)
    for batch in seen:
        flipped = batch.obs[:, 0] < 0  # every stored value is positive
        assert 0.35 < flipped.float().mean() < 0.65
        for x, sign in (
            (batch.obs, signs[0]),
            (batch.next_obs, signs[0]),
            (batch.action, signs[1]),
        ):
            x = x.numpy()
            np.testing.assert_array_equal(
                x[flipped] < 0, np.broadcast_to(sign < 0, x[flipped].shape)
            )
            assert (x[~flipped] > 0).all()
        assert (batch.reward.numpy() == buffer.stored().reward.numpy()[:, None]).any(0).all()
    with pytest.raises(ValueError, match="mirror signs"):
        Trainer(agent, buffer, config, mirror_signs=(np.ones(2), np.ones(3)))


def test_mirror_signs_name_the_left_right_features():
    env = make_env({"lookahead": (10.0, 30.0), "observe_speed": True, "full_action": True})
    obs_sign, act_sign = env.unwrapped.mirror_signs
    assert dict(zip(env.unwrapped.obs_names, obs_sign, strict=True)) == {
        "heading_error": -1, "cte": -1, "speed": 1, "heading_change_10": -1,
        "heading_change_30": -1,
    }  # fmt: skip
    assert act_sign.tolist() == [-1, 1, 1]


def test_car_physics_is_mirror_symmetric():
    # The premise of mirror augmentation: the same car steered +s and -s from rest traces
    # mirror-image paths (here without a track, on the grass friction CarRacing gives).
    import Box2D
    from gymnasium.envs.box2d.car_dynamics import Car

    paths = []
    for steer in (0.4, -0.4):
        world = Box2D.b2World((0, 0))
        car = Car(world, 0.0, 0.0, 0.0)
        for _ in range(150):
            car.steer(-steer)
            car.gas(0.3)
            car.step(1 / 50)
            world.Step(1 / 50, 180, 60)
        paths.append(np.array([car.hull.position.x, car.hull.position.y, car.hull.angle]))
    left, right = paths
    assert abs(left[0]) > 1  # it did turn
    np.testing.assert_allclose(left, right * [-1, 1, -1], atol=1e-3)


@pytest.mark.parametrize("skip", [False, True])
def test_warmup_acts_uniformly_unless_skipped(skip):
    config = TD3Config(batch_size=8, warmup_steps=1000)
    acted = []

    def prepare(trainer):
        trainer.skip_warmup = skip
        act = trainer.agent.act
        trainer.agent.act = lambda obs, noise: (acted.append(len(obs)), act(obs, noise))[1]

    trainer, _, _ = one_iteration(config, prepare)  # 40 steps, inside the 1000-step warm-up
    agent = trainer.agent
    assert bool(acted) is skip  # the policy acted only where the warm-up was skipped
    assert Trainer(agent, trainer.buffer, config).skip_warmup is False
    restored = Trainer(agent, trainer.buffer, config)
    restored.load_state_dict(trainer.state_dict())
    assert restored.skip_warmup is skip


def test_reward_offset_keeps_the_greedy_action_under_termination():
    """One state, two actions: "drive" pays 5 and goes on, "crash" pays 12 and ends the
    episode. Their true values are 5 / (1 - g) = 50 and 12: driving is better. The critics'
    fixed point under the trainer's reward transform must say so with an offset of 10 too
    (without the terminal correction: -50 against 2, and crashing would look better)."""
    gamma = 0.9
    greedy, gaps = {}, {}
    for offset in (0.0, 10.0):
        config = TD3Config(gamma=gamma, reward_offset=offset)
        trainer = Trainer(TD3(1, 1, -1, 1, config), ReplayBuffer(4, 1, 1, K), config)
        batch = Batch(
            obs=torch.zeros(2, 1),
            action=torch.tensor([[-1.0], [1.0]]),
            reward=torch.tensor([5.0, 12.0]),
            terms=torch.zeros(2, K),
            next_obs=torch.zeros(2, 1),
            terminated=torch.tensor([0.0, 1.0]),
        )
        batch = batch._replace(reward=trainer._critic_reward(batch.reward, batch.terms))
        batch = trainer._with_terminal_offset(batch)
        q = torch.zeros(2)
        for _ in range(500):  # value iteration on the one state: y = r + g (1 - term) max Q
            q = batch.reward + gamma * (1.0 - batch.terminated) * q.max()
        greedy[offset] = int(q.argmax())
        gaps[offset] = float(q[0] - q[1])
    assert greedy[0.0] == greedy[10.0] == 0
    assert gaps[10.0] == pytest.approx(gaps[0.0], rel=1e-4)  # the offset shifts both alike


def test_terminal_offset_uses_the_batchs_own_discount():
    # An m-step row bootstraps with gamma^m: the offset stream it no longer earns starts m
    # steps on, so it is worth gamma^m * offset * scale / (1 - gamma).
    config = TD3Config(gamma=0.9, reward_offset=10.0, reward_scale=0.5)
    trainer = Trainer(TD3(1, 1, -1, 1, config), ReplayBuffer(4, 1, 1, K), config)
    discount = torch.tensor([0.9, 0.9**3, 0.9**3])
    batch = Batch(torch.zeros(3, 1), torch.zeros(3, 1), torch.ones(3), torch.zeros(3, K),
                  torch.zeros(3, 1), torch.tensor([1.0, 1.0, 0.0]), discount=discount)  # fmt: skip
    out = trainer._with_terminal_offset(batch).reward
    expected = 1.0 - discount * 10.0 * 0.5 / 0.1 * torch.tensor([1.0, 1.0, 0.0])
    torch.testing.assert_close(out, expected)


@pytest.mark.parametrize(("utd_ratio", "expected"), [(0.25, [0, 1, 0, 1, 0, 1]), (1.5, [3] * 6)])
def test_per_step_schedule_takes_utd_ratio_updates_per_transition(utd_ratio, expected):
    # Two envs: each iteration is one vector step (2 transitions), then utd_ratio updates per
    # transition, the fractional part carried to the next iteration.
    config = TD3Config(batch_size=4, warmup_steps=0, num_envs=2, schedule="per_step",
                       utd_ratio=utd_ratio)  # fmt: skip
    envs = gym.vector.SyncVectorEnv([lambda: make_env(max_episode_steps=50)] * 2)
    agent = TD3(2, 1, -1, 1, config)
    trainer = Trainer(agent, ReplayBuffer(100, 2, 1, K), config)
    trainer.set_envs(envs, seed=0)
    for _ in range(2):  # fill the buffer past batch_size first
        trainer.iteration()
    updates = []
    for _ in range(6):
        before = agent.num_updates
        stats = trainer.iteration()
        assert stats["collected"] == 2
        updates.append(agent.num_updates - before)
    envs.close()
    assert updates == expected


def test_configure_sets_a_stages_learner_and_keeps_its_values_from_the_reductions():
    """A stage's own exploration noise and tau stand: the paper's one-off reductions, due at
    every iteration here, no longer replace them; the rest reaches the critics' rewards."""
    config = TD3Config(
        batch_size=8, warmup_steps=0, num_envs=2, min_gradient_steps=3,
        noise_reduction={"reward_threshold": -1e9, "value": 0.001},
        tau_reduction={"reward_threshold": -1e9, "min_steps": 0, "value": 1e-4},
    )  # fmt: skip
    settings = LearnerSettings(
        exploration_noise=0.07, tau=0.004, reward_offset=10.0, n_step=1,
        reward_shaping={"centre_abs": 2.0}, actor_preactivation=0.0, lr_final_fraction=1.0,
    )  # fmt: skip
    reference = lambda obs, action: action * 0.0  # noqa: E731
    trainer, buffer, seen = one_iteration(
        config, lambda t: t.configure(settings, TD3BCConfig(alpha=1.0), reference)
    )
    assert (trainer.agent.exploration_noise, trainer.agent.tau) == (0.07, 0.004)
    assert trainer.noise_reduced and trainer.tau_reduced and trainer.reward_offset == 10.0
    assert trainer.agent.bc_alpha == 1.0 and trainer.bc_reference is reference
    stored = buffer.stored()
    expected = stored.reward + 2.0 * stored.terms[:, TERM_INDEX["centre_abs"]] - 10.0
    assert set(np.round(np.concatenate([s.reward.numpy() for s in seen]), 3)) <= set(
        np.round(expected.numpy(), 3)
    )
    assert all(torch.equal(s.bc_action, s.action * 0.0) for s in seen)
    # Without a stage's own values the reductions run as the paper's.
    trainer, _, _ = one_iteration(config, lambda t: t.configure(LearnerSettings(n_step=1,
        reward_offset=0.0, reward_shaping={})))  # fmt: skip
    assert (trainer.agent.exploration_noise, trainer.agent.tau) == (0.001, 1e-4)
