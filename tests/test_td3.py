"""TD3: config, acting, exploration, the core update's maths, action mask, NaN guard, checkpoints
(its extra loss terms and hooks: test_td3_terms.py)."""

import io

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from td3_helpers import (
    all_modules,
    bandit,
    bandit_target,
    centred_td3,
    constant_critics,
    optimiser_state,
    params,
    random_batch,
    same,
)

from agents.config import LearnerSettings, TD3BCConfig, TD3Config
from agents.td3 import TD3


def test_the_policy_digest_names_what_evaluations_drive():
    a, b = TD3(2, 1, -1, 1, TD3Config(), seed=3), TD3(2, 1, -1, 1, TD3Config(), seed=3)
    assert a.policy_digest() == b.policy_digest()  # same weights, same box
    assert TD3(2, 1, -1, 1, TD3Config(), seed=4).policy_digest() != a.policy_digest()
    assert TD3(2, 1, -2, 2, TD3Config(), seed=3).policy_digest() != a.policy_digest()
    a.start_actor_average(100, judged=False)
    assert a.policy_digest(average=True) == a.policy_digest()  # a copy of the actor so far
    a.update(random_batch(64, 2, 1))
    a.update(random_batch(64, 2, 1, seed=1))  # the actor's (policy_delay 2) and average's step
    assert a.policy_digest() != b.policy_digest()
    assert a.policy_digest(average=True) not in (a.policy_digest(), b.policy_digest())
    a.start_actor_average(100)  # judged: evaluate_act drives the average
    with torch.no_grad():
        next(a.actor_average.parameters()).add_(1.0)
    assert a.policy_digest() == a.policy_digest(average=True) != b.policy_digest()


def test_config_defaults_are_the_papers():
    c = TD3Config()
    assert c.actor_hidden == (100, 100) and c.critic_hidden == (100, 100)
    assert (c.actor_lr, c.critic_lr, c.gamma) == (3e-4, 3e-4, 0.99)
    assert (c.policy_noise, c.noise_clip, c.policy_delay) == (0.1, 0.25, 2)
    assert (c.batch_size, c.tau, c.exploration_noise) == (256, 0.001, 0.01)
    assert (c.warmup_steps, c.buffer_size, c.num_envs) == (1000, 10_000, 3)
    assert (c.schedule, c.min_gradient_steps, c.utd_ratio) == ("iteration", 500, 1.0)
    assert (c.noise_reduction.reward_threshold, c.noise_reduction.value) == (14_000, 0.005)
    tr = c.tau_reduction
    assert (tr.reward_threshold, tr.min_steps, tr.value) == (18_000, 20_000, 0.00075)
    assert c.device == "cpu"


def test_config_fields_are_described():
    assert all(f.description for f in TD3Config.model_fields.values())


@pytest.mark.parametrize(
    "bad",
    [
        dict(gamma=0.0),
        dict(gamma=1.01),
        dict(actor_lr=0.0),
        dict(critic_lr=-1e-3),
        dict(lr_final_fraction=0.0),
        dict(lr_final_fraction=1.5),
        dict(tau=0.0),
        dict(batch_size=0),
        dict(batch_size=512, buffer_size=256),
        dict(actor_hidden=()),
        dict(critic_hidden=(100, 0)),
        dict(schedule="per_episode"),
        dict(utd_ratio=0.0),
        dict(policy_delay=0),
        dict(device="not-a-device"),
        dict(tau_reduction=dict(value=0.0)),
        dict(noise_reduction=dict(treshold=1.0)),  # typo: extra keys are refused
        dict(lr=1e-3),
    ],
)
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValidationError):
        TD3Config(**bad)


def test_config_reductions_can_be_disabled_and_lists_become_tuples():
    c = TD3Config.model_validate(
        {"noise_reduction": None, "tau_reduction": None, "actor_hidden": [64, 32]}
    )
    assert c.noise_reduction is None and c.tau_reduction is None
    assert c.actor_hidden == (64, 32)


def test_seed_fixes_weights_without_touching_global_rng():
    before = torch.get_rng_state()
    a, b = TD3(2, 1, -1, 1, TD3Config(), seed=3), TD3(2, 1, -1, 1, TD3Config(), seed=3)
    a.update(random_batch(32, 2, 1))
    assert torch.equal(before, torch.get_rng_state())
    assert same(params(a.critic1_target), params(b.critic1_target))
    assert not same(params(a.actor), params(TD3(2, 1, -1, 1, TD3Config(), seed=4).actor))


def test_act_maps_tanh_onto_the_action_box():
    td3 = TD3(3, 3, [-1, 0, 0], [1, 1, 1], TD3Config())
    last = td3.actor[4]
    with torch.no_grad():  # outputs tanh(+-20) = +-1 exactly in float32
        last.weight.zero_()
        last.bias.copy_(torch.tensor([20.0, -20.0, 20.0]))
    a = td3.act(np.zeros((5, 3)), noise_std=0.0)
    assert a.shape == (5, 3) and a.dtype == np.float64
    np.testing.assert_allclose(a, np.tile([1.0, 0.0, 1.0], (5, 1)))
    with torch.no_grad():
        last.bias.zero_()  # tanh 0 -> the box centre
    np.testing.assert_allclose(td3.act(np.zeros((1, 3)), 0.0), [[0.0, 0.5, 0.5]])


def test_exploration_noise_is_scaled_by_half_range_and_clipped():
    td3 = TD3(2, 2, [-1, 0], [1, 0.5], TD3Config())
    with torch.no_grad():
        td3.actor[4].weight.zero_()
        td3.actor[4].bias.zero_()  # deterministic action = centre = (0, 0.25)
    a = td3.act(np.zeros((20_000, 2)), noise_std=0.1)
    np.testing.assert_allclose(a.std(0), [0.1, 0.025], rtol=0.05)  # 0.1 * half range
    np.testing.assert_allclose(a.mean(0), [0.0, 0.25], atol=0.005)
    wide = td3.act(np.zeros((2000, 2)), noise_std=5.0)
    assert (wide >= [-1, 0]).all() and (wide <= [1, 0.5]).all()
    assert (wide == [-1, 0]).any(0).all() and (wide == [1, 0.5]).any(0).all()
    td3.noise_scale = (1.0, 3.0)  # gas explores three times as widely as the steering
    a = td3.act(np.zeros((20_000, 2)), noise_std=0.05)
    np.testing.assert_allclose(a.std(0), [0.05, 0.0375], rtol=0.05)
    assert td3.act(np.zeros((5, 2)), noise_std=0.0).std(0).tolist() == [0.0, 0.0]
    restored = TD3(2, 2, [-1, 0], [1, 0.5], TD3Config())
    restored.load_state_dict(td3.state_dict())
    assert restored.noise_scale == (1.0, 3.0)
    with pytest.raises(ValueError, match="noise_scale must be 2 values"):
        td3.noise_scale = (1.0, -1.0)


def test_correlated_exploration_noise_wanders_with_the_same_std():
    td3 = centred_td3()
    td3.noise_correlation = (0.0, 0.98)  # the steering as before; gas about 50 steps at a time
    draws = np.stack([td3.act(np.zeros((2000, 2)), noise_std=0.05) for _ in range(200)])
    lag1 = [np.corrcoef(draws[:-1, :, d].ravel(), draws[1:, :, d].ravel())[0, 1] for d in (0, 1)]
    assert abs(lag1[0]) < 0.05 and 0.96 < lag1[1] < 0.99
    # The same std as independent draws: stationary from the first step, not growing.
    np.testing.assert_allclose(draws[0].std(0), [0.05, 0.05], rtol=0.1)
    np.testing.assert_allclose(draws[-50:].std((0, 1)), [0.05, 0.05], rtol=0.1)
    assert td3.act(np.zeros((400, 2)), noise_std=0.0).tolist() == np.zeros((400, 2)).tolist()
    with pytest.raises(ValueError, match=r"noise_correlation must be 2 values in \[0, 1\)"):
        td3.noise_correlation = (0.0, 1.0)


def test_uncorrelated_noise_is_the_default_bit_for_bit():
    plain, zeros = centred_td3(), centred_td3()
    zeros.noise_correlation = (0.0, 0.0)
    for _ in range(5):
        assert np.array_equal(plain.act(np.zeros((3, 2)), 0.1), zeros.act(np.zeros((3, 2)), 0.1))


def test_correlated_noise_resumes_where_it_was():
    td3 = centred_td3()
    td3.noise_correlation = (0.5, 0.9)
    for _ in range(10):
        td3.act(np.zeros((3, 2)), noise_std=0.1)
    buf = io.BytesIO()
    torch.save(td3.state_dict(), buf)
    buf.seek(0)
    restored = centred_td3(seed=1)
    restored.load_state_dict(torch.load(buf, weights_only=True))
    assert restored.noise_correlation == (0.5, 0.9)
    for _ in range(3):
        assert np.array_equal(td3.act(np.zeros((3, 2)), 0.1), restored.act(np.zeros((3, 2)), 0.1))


def test_act_rejects_wrong_obs_shape():
    with pytest.raises(ValueError, match="obs must have shape"):
        TD3(2, 1, -1, 1, TD3Config()).act(np.zeros(2), 0.0)


def test_bad_bounds_and_masks_are_refused():
    with pytest.raises(ValueError, match="low < high"):
        TD3(2, 2, [0, 1], [1, 1], TD3Config())
    with pytest.raises(ValueError, match="learn_mask"):
        TD3(2, 2, -1, 1, TD3Config(), learn_mask=[True])
    with pytest.raises(ValueError, match="learn_mask"):
        TD3(2, 2, -1, 1, TD3Config(), learn_mask=[1, 0])


def test_solves_a_one_step_bandit(one_thread):
    """pi(obs) must reach bandit_target(obs)."""
    config = TD3Config(actor_lr=1e-3, critic_lr=1e-3, batch_size=128, buffer_size=5000)
    td3 = TD3(2, 1, -1, 1, config, seed=0)
    buf, test_obs = bandit()
    err_before = np.abs(td3.act(test_obs, 0.0)[:, 0] - bandit_target(test_obs))
    for _ in range(1000):
        info = td3.update(buf.sample(config.batch_size, td3.sample_generator))
    err = np.abs(td3.act(test_obs, 0.0)[:, 0] - bandit_target(test_obs))
    assert err_before.mean() > 0.15  # the untrained actor is far off
    assert err.mean() < 0.04 and err.max() < 0.12, (err.mean(), err.max())
    assert info["critic_loss"] < 1e-2


def test_target_bootstraps_unless_terminated_and_takes_min_of_twins():
    """Constant critics (online 1, targets 2 and 5) make the TD target y = r + gamma*(1-d)*2."""
    b = random_batch(8, 2, 1)
    r = torch.full((8,), 0.25)
    bootstrapped = constant_critics().update(b._replace(reward=r, terminated=torch.zeros(8)))
    assert bootstrapped["critic_loss"] == pytest.approx(2 * (1 - (0.25 + 0.5 * 2)) ** 2)
    assert bootstrapped["q1_mean"] == pytest.approx(1.0)
    terminal = constant_critics().update(b._replace(reward=r, terminated=torch.ones(8)))
    assert terminal["critic_loss"] == pytest.approx(2 * (1 - 0.25) ** 2)
    # An n-step batch's own discount (gamma^m per row) replaces gamma.
    disc = torch.tensor([0.125, 0.25] * 4)
    n_step = constant_critics().update(
        b._replace(reward=r, terminated=torch.zeros(8), discount=disc)
    )
    expected = 2 * ((1 - (0.25 + disc * 2)) ** 2).mean().item()
    assert n_step["critic_loss"] == pytest.approx(expected)


def test_policy_delay_and_actor_loss_uses_second_critic():
    td3 = TD3(2, 1, -1, 1, TD3Config(policy_delay=2))
    b = random_batch(64, 2, 1)
    actor0 = params(td3.actor)
    first = td3.update(b)
    assert first["actor_loss"] is None and same(params(td3.actor), actor0)
    critic_in = torch.cat([b.obs, torch.as_tensor(td3.act(b.obs.numpy(), 0.0)).float()], 1)
    snapshot = TD3(2, 1, -1, 1, TD3Config(policy_delay=2))
    snapshot.load_state_dict(td3.state_dict())
    snapshot.update(b)  # the same step on a copy, to read its critics after the critic step
    second = td3.update(b)
    assert second["actor_loss"] is not None and not same(params(td3.actor), actor0)
    assert td3.num_updates == 2
    # The reported actor loss is -Q2(s, pi(s)) of the post-critic-step critic2, not Q1.
    with torch.no_grad():
        q2 = snapshot.critic2(critic_in).mean().item()
        q1 = snapshot.critic1(critic_in).mean().item()
    assert second["actor_loss"] == pytest.approx(-q2, rel=1e-5)
    assert abs(q1 - q2) > 1e-4  # the check tells the two critics apart


def test_targets_follow_the_current_tau_only_on_delayed_steps():
    td3 = TD3(2, 1, -1, 1, TD3Config(tau=0.001, policy_delay=2))
    td3.tau = 0.3  # a schedule changed it after construction
    b = random_batch(64, 2, 1)
    targets = (td3.actor_target, td3.critic1_target, td3.critic2_target)
    online = (td3.actor, td3.critic1, td3.critic2)
    old_targets = params(*targets)
    td3.update(b)
    assert same(params(*targets), old_targets)  # no target update on a non-delayed step
    td3.update(b)
    new_online = params(*online)
    assert not same(new_online, old_targets)
    for t, o, n in zip(params(*targets), old_targets, new_online, strict=True):
        torch.testing.assert_close(t, 0.7 * o + 0.3 * n, rtol=1e-6, atol=1e-7)


def test_target_policy_smoothing_noise_is_clipped_in_half_range_units():
    td3 = TD3(2, 2, [-2, -2], [2, 2], TD3Config(policy_noise=0.1, noise_clip=0.25))
    with torch.no_grad():
        td3.actor_target[4].weight.zero_()
        td3.actor_target[4].bias.zero_()  # pi_targ(s') = 0, so the target action is the noise
    obs = torch.zeros(20_000, 2)
    a = td3._target_action(obs, torch.zeros(20_000, 2))
    # N(0, 0.1) clipped at 2.5 sigma has std 0.0986; times the half range 2.
    torch.testing.assert_close(a.std(0), torch.full((2,), 0.197), rtol=0.03, atol=0.0)
    clipped = TD3(2, 2, [-2, -2], [2, 2], TD3Config(policy_noise=1.0, noise_clip=0.25))
    clipped.actor_target.load_state_dict(td3.actor_target.state_dict())
    a = clipped._target_action(obs, torch.zeros(20_000, 2))
    assert a.abs().max() == pytest.approx(0.5) and (a.abs() == 0.5).float().mean() > 0.5


def test_masked_actor_outputs_get_exactly_zero_gradient():
    b = random_batch(64, 2, 2)
    grads = {}
    for mask in ((True, False), (True, True)):
        td3 = TD3(2, 2, -1, 1, TD3Config(policy_delay=1), learn_mask=mask)
        last0 = params(td3.actor[4])
        td3.update(b)
        w, bias = td3.actor[4].weight, td3.actor[4].bias
        grads[mask] = (w.grad.clone(), bias.grad.clone())
        if mask == (True, False):  # fresh Adam + zero gradient: the masked row does not move
            assert torch.equal(w[1], last0[0][1]) and torch.equal(bias[1], last0[1][1])
            assert not torch.equal(w[0], last0[0][0])
    w_grad, b_grad = grads[(True, False)]
    assert torch.count_nonzero(w_grad[1]) == 0 and b_grad[1] == 0
    assert torch.count_nonzero(w_grad[0]) > 0
    # Without the mask the same output row does get a gradient: the check can fail.
    assert torch.count_nonzero(grads[(True, True)][0][1]) > 0


def test_critic_sees_the_applied_action_in_masked_dims():
    td3 = TD3(2, 2, -1, 1, TD3Config(policy_delay=1), learn_mask=[False, True])
    b = random_batch(64, 2, 2)
    pi = torch.as_tensor(td3.act(b.obs.numpy(), 0.0), dtype=torch.float32)  # before the step
    seen = []
    td3.critic2.register_forward_hook(lambda m, inp, out: seen.append(inp[0].detach().clone()))
    td3.update(b)
    actor_in = seen[-1]  # critic2's last call is the actor loss
    assert torch.equal(actor_in[:, 2], b.action[:, 0])  # masked: stored applied action
    torch.testing.assert_close(actor_in[:, 3], pi[:, 1])  # learned: the actor's own output
    assert not torch.equal(actor_in[:, 3], b.action[:, 1])


def test_target_action_keeps_applied_action_in_masked_dims():
    td3 = TD3(2, 2, [-1, 0], [1, 1], TD3Config(), learn_mask=[True, False])
    b = random_batch(256, 2, 2, low=-0.3, high=0.3)
    a = td3._target_action(b.next_obs, b.action)
    assert torch.equal(a[:, 1], b.action[:, 1])
    assert not torch.equal(a[:, 0], b.action[:, 0])
    assert (a[:, 0] >= -1).all() and (a[:, 0] <= 1).all()
    td3.set_learn_mask([True, True])
    a = td3._target_action(b.next_obs, b.action)
    assert (a[:, 1] >= 0).all() and not torch.equal(a[:, 1], b.action[:, 1])


def test_masked_dims_of_the_target_action_take_the_batchs_next_action():
    td3 = TD3(2, 2, -1, 1, TD3Config(), learn_mask=[True, False])
    b = random_batch(64, 2, 2)
    next_action = torch.full((64, 2), 0.3)
    target = td3._target_action(b.next_obs, next_action)
    assert torch.equal(target[:, 1], next_action[:, 1])  # masked: what was applied at s'
    assert not torch.equal(target[:, 0], next_action[:, 0])  # learned: the target policy's


def test_configure_takes_a_stages_settings_and_leaves_what_it_does_not_set():
    td3 = TD3(2, 3, [-1, 0, 0], [1, 1, 1], TD3Config(actor_preactivation=0.01))
    td3.act(np.zeros((2, 2)), 0.1)
    td3.configure(
        LearnerSettings(exploration_noise_correlation=(0.0, 0.9, 0.9), actor_preactivation=0.0),
        TD3BCConfig(alpha=0.5, actions="steer"),
    )
    assert (td3.exploration_noise, td3.tau) == (0.01, 0.001)  # None: the agent's own
    assert td3.noise_correlation == (0.0, 0.9, 0.9) and td3.noise_scale == (1.0, 1.0, 1.0)
    assert (td3.actor_preactivation, td3.bc_alpha, td3.bc_mask) == (0.0, 0.5, (True, False, False))
    td3.act(np.zeros((2, 2)), 0.1)
    noise = td3._noise_state.clone()
    # Repeated (a resumed stage): the correlated noise goes on where it was.
    td3.configure(LearnerSettings(exploration_noise=0.2, tau=0.005,
                                  exploration_noise_correlation=(0.0, 0.9, 0.9)))  # fmt: skip
    assert torch.equal(td3._noise_state, noise)
    assert (td3.exploration_noise, td3.tau, td3.bc_alpha, td3.bc_mask) == (
        0.2, 0.005, None, (True, True, True)
    )  # fmt: skip
    with pytest.raises(ValueError, match="exploration_noise_scale has 1 values for the agent's 3"):
        td3.configure(LearnerSettings(exploration_noise_scale=(2.0,)))


def test_all_masked_skips_the_actor_step():
    td3 = TD3(2, 1, -1, 1, TD3Config(policy_delay=1), learn_mask=[False])
    actor0 = params(td3.actor)
    assert td3.update(random_batch(32, 2, 1))["actor_loss"] is None
    assert same(params(td3.actor), actor0)


def test_a_frozen_actor_stays_while_critics_and_targets_learn():
    td3 = TD3(2, 1, -1, 1, TD3Config(policy_delay=1, tau=0.5))
    td3.freeze_actor = True
    actor0, critics0 = params(td3.actor), params(td3.critic1, td3.critic2)
    targets0 = params(td3.critic1_target, td3.critic2_target)
    assert td3.update(random_batch(32, 2, 1))["actor_loss"] is None
    assert same(params(td3.actor), actor0)
    assert not same(params(td3.critic1, td3.critic2), critics0)
    assert not same(params(td3.critic1_target, td3.critic2_target), targets0)
    td3.freeze_actor = False  # thawed: the next step moves the actor again
    assert td3.update(random_batch(32, 2, 1))["actor_loss"] is not None
    assert not same(params(td3.actor), actor0)


def test_nan_critic_loss_raises_and_changes_nothing():
    td3 = TD3(2, 1, -1, 1, TD3Config(policy_delay=1))
    b = random_batch(32, 2, 1)
    td3.update(b)
    weights, opt, steps = params(*all_modules(td3)), optimiser_state(td3), td3.num_updates
    reward = b.reward.clone()
    reward[3] = float("nan")
    with pytest.raises(FloatingPointError, match="critic loss is nan"):
        td3.update(b._replace(reward=reward))
    assert same(params(*all_modules(td3)), weights)
    assert same(optimiser_state(td3), opt) and td3.num_updates == steps
    td3.update(b)  # still usable
    assert not same(params(*all_modules(td3)), weights)


def test_nan_actor_loss_raises_before_the_actor_steps(monkeypatch):
    td3 = TD3(2, 1, -1, 1, TD3Config(policy_delay=1))
    b = random_batch(32, 2, 1)
    td3.update(b)
    actor, targets = params(td3.actor), params(td3.actor_target, td3.critic1_target)
    opt = [v.clone() for s in td3.actor_optim.state.values() for v in s.values()]
    policy = td3._policy

    def nan_for_online_actor(actor_net, obs):
        out = policy(actor_net, obs)
        return out * float("nan") if actor_net is td3.actor else out

    monkeypatch.setattr(td3, "_policy", nan_for_online_actor)
    with pytest.raises(FloatingPointError, match="actor loss is nan"):
        td3.update(b)
    assert same(params(td3.actor), actor)
    assert same(params(td3.actor_target, td3.critic1_target), targets)
    assert same([v for s in td3.actor_optim.state.values() for v in s.values()], opt)


def test_adam_step_is_torchs_fused_adam_bit_for_bit(monkeypatch):
    """TD3.update steps its optimisers through adam_step: over steps that change the learning
    rate and reload the optimiser state, the weights and Adam's moments must be exactly those
    of torch's own step."""

    def agent():
        return TD3(3, 2, [-1, 0], [1, 1], TD3Config(policy_delay=1), seed=4)

    def optim_states(td3):
        return [
            t for o in (td3.actor_optim, td3.critic_optim) for s in o.state.values()
            for t in s.values()
        ]  # fmt: skip

    def train(td3):
        for i in range(12):
            if i == 5:
                td3.set_lr_scale(0.3)
            if i == 8:  # as a resume does: the state tensors are replaced
                td3.load_state_dict(td3.state_dict())
            td3.update(random_batch(64, 3, 2, seed=i))
        return params(*all_modules(td3)) + optim_states(td3)

    torch_step = torch.optim.Adam.step
    calls = []

    def counted(optim, *args, **kwargs):
        calls.append(1)
        return torch_step(optim, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", counted)
    fast = train(agent())
    assert len(calls) == 2  # only each optimiser's first step, which creates its state
    monkeypatch.setattr("agents.td3.adam_step", lambda optim: optim.step())
    plain = train(agent())
    assert len(calls) == 2 + 24  # both optimisers at every step
    assert same(fast, plain)


def test_state_dict_round_trip_reproduces_actions_and_updates():
    config = TD3Config()
    a = TD3(3, 2, [-1, 0], [1, 1], config, seed=1)
    for i in range(3):
        a.update(random_batch(64, 3, 2, seed=i))
    a.tau, a.exploration_noise, a.actor_preactivation = 0.005, 0.002, 0.01
    a.set_learn_mask([True, False])
    a.act(np.zeros((4, 3)), 0.1)  # advance the exploration stream

    buffer = io.BytesIO()
    torch.save(a.state_dict(), buffer)
    buffer.seek(0)
    b = TD3(3, 2, [-1, 0], [1, 1], config, seed=99)
    b.load_state_dict(torch.load(buffer, weights_only=True))

    assert (b.tau, b.exploration_noise, b.actor_preactivation, b.learn_mask, b.num_updates) == (
        0.005, 0.002, 0.01, (True, False), 3,
    )  # fmt: skip
    obs = np.random.default_rng(0).uniform(-1, 1, (16, 3))
    np.testing.assert_array_equal(a.act(obs, 0.0), b.act(obs, 0.0))
    np.testing.assert_array_equal(a.act(obs, 0.3), b.act(obs, 0.3))  # same noise stream
    for seed in (10, 11):  # a critic-only step and a delayed step
        batch = random_batch(64, 3, 2, seed=seed)
        assert a.update(batch) == b.update(batch)
    assert same(params(*all_modules(a)), params(*all_modules(b)))
    assert torch.equal(a.sample_generator.get_state(), b.sample_generator.get_state())


def test_state_dict_is_a_snapshot():
    td3 = TD3(2, 1, -1, 1, TD3Config())
    state = td3.state_dict()
    saved = state["actor"]["0.weight"].clone()
    for i in range(2):
        td3.update(random_batch(32, 2, 1, seed=i))
    assert torch.equal(state["actor"]["0.weight"], saved)
    assert not torch.equal(td3.actor[0].weight, saved)


@pytest.mark.parametrize(
    "other",
    [
        dict(obs_dim=3, act_dim=1, low=-1, high=1, config=TD3Config()),
        dict(obs_dim=2, act_dim=1, low=-2, high=2, config=TD3Config()),
        dict(obs_dim=2, act_dim=1, low=-1, high=1, config=TD3Config(actor_hidden=(64, 64))),
    ],
)
def test_load_state_dict_refuses_a_different_agent(other):
    state = TD3(2, 1, -1, 1, TD3Config()).state_dict()
    agent = TD3(other["obs_dim"], other["act_dim"], other["low"], other["high"], other["config"])
    with pytest.raises(ValueError):
        agent.load_state_dict(state)
