"""TD3's extra terms and hooks: pre-tanh penalty, behaviour cloning, imitation, the actor's
moving average, mirror symmetry."""

import numpy as np
import pytest
import torch
from td3_helpers import bandit, bandit_target, optimiser_state, params, random_batch, same
from torch import nn

from agents.config import TD3Config
from agents.replay import Batch
from agents.td3 import TD3


def test_preactivation_penalty_brings_a_saturated_actor_back(one_thread):
    """The bandit with the actor started saturated (pre-tanh ~50, output +1): the tanh's
    slope hides the critics' gradient, so plain TD3 stays stuck; the penalty frees it."""
    buf, test_obs = bandit()

    def train(weight: float) -> float:
        config = TD3Config(actor_lr=1e-3, critic_lr=1e-3, batch_size=128, buffer_size=5000,
                           actor_preactivation=weight)  # fmt: skip
        td3 = TD3(2, 1, -1, 1, config, seed=0)
        with torch.no_grad():
            td3.actor[-2].bias.fill_(50.0)
        assert (td3.act(test_obs, 0.0) == 1.0).all()
        assert (td3.pre_activation(torch.as_tensor(test_obs).float()) > 40).all()
        for _ in range(1500):
            td3.update(buf.sample(config.batch_size, td3.sample_generator))
        return float(np.abs(td3.act(test_obs, 0.0)[:, 0] - bandit_target(test_obs)).mean())

    assert train(0.0) > 0.8  # still at +1, where the mean error is ~1
    assert train(0.01) < 0.1


def test_imitate_fits_the_unmasked_dims_and_holds_the_others(one_thread):
    # A gas/brake-like box: steer in [-1, 1], gas in [0, 1]. Gas is fitted to a function of the
    # state; steer must stay what the actor output before.
    td3 = TD3(2, 2, [-1, 0], [1, 1], TD3Config())
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(4096, 2, generator=g) * 2 - 1
    target_gas = 0.5 + 0.4 * obs[:, 0]  # in [0.1, 0.9]
    action = torch.stack([torch.full_like(target_gas, 0.9), target_gas], dim=1)
    steer_before = td3.act(obs.numpy(), 0.0)[:, 0]
    gas_before = td3.act(obs.numpy(), 0.0)[:, 1]
    optim_before = optimiser_state(td3)
    mse = td3.imitate(obs, action, [False, True], gradient_steps=1500, lr=3e-3)
    after = td3.act(obs.numpy(), 0.0)
    gas_error = np.abs(after[:, 1] - target_gas.numpy())
    assert gas_error.mean() < 0.03 < np.abs(gas_before - target_gas.numpy()).mean()
    assert np.abs(after[:, 0] - steer_before).mean() < 0.03  # not pulled towards 0.9
    assert mse < 0.01
    for online, target in zip(td3.actor.parameters(), td3.actor_target.parameters(), strict=True):
        assert torch.equal(online, target)
    assert same(optimiser_state(td3), optim_before)  # the carried-over Adam state is kept
    with pytest.raises(ValueError, match="dims"):
        td3.imitate(obs, action, [True], gradient_steps=1)


class BrakeCritic(nn.Module):
    """Q = 10 x brake: a critic that rewards braking, whatever the state."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return 10.0 * x[:, -1:]


def test_brake_still_learns_after_a_warm_start_to_a_controller_that_never_brakes(one_thread):
    # Fitting exact 0-brake targets (tanh -1) pushes the pre-activation towards -inf, where
    # tanh' and with it every TD3 gradient on the brake vanish. Measured here: after this warm
    # start the brake rose by 0.002 in 20 actor steps with targets at -1, by 0.028 with them
    # kept inside the margin.
    td3 = TD3(2, 2, [-1, 0], [1, 1], TD3Config())
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(4096, 2, generator=g) * 2 - 1
    action = torch.stack([0.5 * obs[:, 0], torch.zeros(4096)], dim=1)  # never brakes
    td3.imitate(obs, action, [False, True], gradient_steps=1500, lr=3e-3)
    before = td3.act(obs.numpy(), 0.0)[:, 1]
    assert before.max() < 0.02  # the warm start did fit "no brake"
    td3.critic2 = BrakeCritic()  # the actor's loss uses the second critic
    batch = Batch(obs[:256], action[:256], torch.zeros(256), torch.zeros(256, 1), obs[:256],
                  torch.zeros(256))  # fmt: skip
    for _ in range(40):  # 20 actor steps (policy delay 2)
        td3.update(batch)
    after = td3.act(obs.numpy(), 0.0)[:, 1]
    assert (after - before).mean() > 0.015


def test_bc_term_pulls_the_actor_to_the_data_in_learned_dims_only(one_thread):
    b = random_batch(256, 2, 2)
    b = b._replace(action=torch.stack([torch.full((256,), 0.6), b.action[:, 1]], dim=1))
    gaps = {}
    for alpha in (None, 1e-4):  # 1e-4: almost pure behaviour cloning
        td3 = TD3(2, 2, -1, 1, TD3Config(policy_delay=1), learn_mask=[True, False])
        td3.bc_alpha = alpha
        masked_row = td3.actor[4].weight[1].detach().clone()
        for _ in range(300):
            td3.update(b)
        out = td3.act(b.obs.numpy(), 0.0)
        gaps[alpha] = np.abs(out[:, 0] - 0.6).mean()
        assert torch.equal(td3.actor[4].weight[1], masked_row)  # no gradient, BC or not
    assert gaps[1e-4] < 0.05 < gaps[None]
    restored = TD3(2, 2, -1, 1, TD3Config())
    restored.load_state_dict(td3.state_dict())
    assert restored.bc_alpha == 1e-4


def test_bc_term_pulls_to_the_batchs_reference_action_where_given(one_thread):
    b = random_batch(256, 2, 1)
    b = b._replace(action=torch.full((256, 1), 0.6), bc_action=torch.full((256, 1), -0.4))
    td3 = TD3(2, 1, -1, 1, TD3Config(policy_delay=1))
    td3.bc_alpha = 1e-4
    for _ in range(300):
        td3.update(b)
    out = td3.act(b.obs.numpy(), 0.0)[:, 0]
    assert np.abs(out + 0.4).mean() < 0.05  # the reference, not the stored 0.6


def test_bc_anchor_holds_the_actor_where_it_was_not_where_the_data_is(one_thread):
    # bc_reference: entry_policy. The stored actions (0.6) are not what the actor did when the
    # anchor was taken; the anchor, not the data, is what TD3+BC holds it near.
    b = random_batch(256, 2, 1)
    b = b._replace(action=torch.full((256, 1), 0.6))
    td3 = TD3(2, 1, -1, 1, TD3Config(policy_delay=1))
    before = td3.act(b.obs.numpy(), 0.0)[:, 0]
    td3.bc_alpha = 1e-4
    td3.set_bc_anchor(True)
    for _ in range(300):
        td3.update(b)
    after = td3.act(b.obs.numpy(), 0.0)[:, 0]
    assert np.abs(before - 0.6).mean() > 0.2  # the data is far from the anchor...
    assert np.abs(after - before).mean() < 0.02  # ...and the actor stayed at the anchor
    assert all(not p.requires_grad for p in td3.bc_anchor.parameters())
    restored = TD3(2, 1, -1, 1, TD3Config(), seed=5)
    restored.load_state_dict(td3.state_dict())
    x = b.obs[:8]
    torch.testing.assert_close(restored.bc_anchor(x), td3.bc_anchor(x), rtol=0, atol=0)
    td3.set_bc_anchor(False)
    restored.load_state_dict(td3.state_dict())
    assert restored.bc_anchor is None


def test_actor_average_follows_the_actor_and_is_what_evaluations_drive(one_thread):
    b = random_batch(256, 2, 1)
    td3 = TD3(2, 1, -1, 1, TD3Config(policy_delay=1))
    td3.freeze_actor = True
    td3.start_actor_average(20)
    td3.update(b)  # a frozen actor: the average stays where the actor is
    assert same(params(td3.actor_average), params(td3.actor))
    td3.freeze_actor = False
    expected = params(td3.actor)
    for _ in range(50):
        td3.update(b)
        torch._foreach_lerp_(expected, params(td3.actor), 1 / 20)
    assert same(params(td3.actor_average), expected)
    assert all(not p.requires_grad for p in td3.actor_average.parameters())
    obs = b.obs.numpy()
    averaged = td3.evaluate_act(obs)
    assert not np.allclose(averaged, td3.act(obs, 0.0))
    restored = TD3(2, 1, -1, 1, TD3Config(), seed=5)
    restored.load_state_dict(td3.state_dict())
    assert restored.average_rate == 1 / 20
    np.testing.assert_array_equal(restored.evaluate_act(obs), averaged)
    td3.adopt_actor_average()  # the average becomes the actor, and averaging stops
    assert td3.actor_average is None and same(params(td3.actor), expected)
    assert same(params(td3.actor_target), expected)
    np.testing.assert_array_equal(td3.evaluate_act(obs), averaged)
    restored.load_state_dict(td3.state_dict())
    assert restored.actor_average is None


def test_the_actor_loss_is_the_sum_of_its_named_terms(one_thread):
    td3 = TD3(2, 2, -1, 1, TD3Config(policy_delay=1, actor_preactivation=0.1))
    b = random_batch(64, 2, 2)
    assert [name for name, _ in td3.actor_loss_terms()] == ["q", "pre_tanh"]
    td3.bc_alpha = 2.5
    names = [name for name, _ in td3.actor_loss_terms()]
    assert names == ["td3_bc_q", "td3_bc", "pre_tanh"]
    with torch.no_grad():
        pi = td3._policy(td3.actor, b.obs)
        q = td3.critic2(torch.cat([b.obs, pi], dim=-1))
        terms = {name: term(b, pi, q).item() for name, term in td3.actor_loss_terms()}
    td3.critic_optim.param_groups[0]["lr"] = 0.0  # the actor step sees these critics
    loss = td3.update(b)["actor_loss"]
    assert loss == pytest.approx(sum(terms.values()), rel=1e-6)
    assert abs(terms["td3_bc_q"]) <= 2.5 + 1e-6  # alpha * |mean Q| / mean|Q|
    assert terms["td3_bc"] > 0 and terms["pre_tanh"] > 0
    td3.bc_alpha, td3.actor_preactivation = None, 0.0
    assert [name for name, _ in td3.actor_loss_terms()] == ["q"]


def test_bc_mask_pulls_only_its_dimensions(one_thread):
    b = random_batch(256, 2, 2)
    b = b._replace(action=torch.full((256, 2), 0.6))
    td3 = TD3(2, 2, -1, 1, TD3Config(policy_delay=1))
    td3.bc_alpha = 1e-4  # almost pure behaviour cloning where it pulls
    td3.bc_mask = (True, False)
    for _ in range(300):
        td3.update(b)
    out = td3.act(b.obs.numpy(), 0.0)
    assert np.abs(out[:, 0] - 0.6).mean() < 0.05  # pulled to the reference
    assert np.abs(out[:, 1] - 0.6).mean() > 0.1  # free: it follows the critic alone
    restored = TD3(2, 2, -1, 1, TD3Config())
    restored.load_state_dict(td3.state_dict())
    assert restored.bc_mask == (True, False)
    with pytest.raises(ValueError, match="bc_mask must be 2 booleans"):
        td3.bc_mask = (True,)


def test_an_average_not_judged_leaves_evaluations_to_the_actor(one_thread):
    # start_actor_average(horizon, judged=False), HandOverConfig.average_role fallback: the
    # actor drives evaluate_act, average_act drives the average, a checkpoint can carry the
    # average as its actor, and at the stage's end the average is dropped, not adopted.
    b = random_batch(256, 2, 1)
    td3 = TD3(2, 1, -1, 1, TD3Config(policy_delay=1))
    td3.start_actor_average(20, judged=False)
    assert not td3.average_moved()
    for _ in range(20):
        td3.update(b)
    assert td3.average_moved()
    obs = b.obs.numpy()
    np.testing.assert_array_equal(td3.evaluate_act(obs), td3.act(obs, 0.0))
    averaged = td3.average_act(obs)
    assert not np.allclose(averaged, td3.evaluate_act(obs))
    restored = TD3(2, 1, -1, 1, TD3Config(), seed=5)
    restored.load_state_dict(td3.state_dict())
    assert not restored.average_judged
    np.testing.assert_array_equal(restored.evaluate_act(obs), td3.evaluate_act(obs))
    restored.load_state_dict(td3.state_dict(average_as_actor=True))
    np.testing.assert_array_equal(restored.evaluate_act(obs), averaged)
    assert same(params(restored.actor_target), params(td3.actor_average))
    actor = params(td3.actor)
    td3.adopt_actor_average()
    assert td3.actor_average is None and same(params(td3.actor), actor)
    with pytest.raises(RuntimeError, match="no actor average"):
        td3.average_act(obs)


STEER_SIGNS = ([-1.0, -1.0, 1.0], [-1.0, 1.0, 1.0])  # heading, cte flip; speed kept; steer flips


@pytest.mark.parametrize("symmetry", ["actor", "actor_critic"])
def test_mirror_symmetric_networks_hold_their_symmetry_through_training(symmetry):
    config = TD3Config(mirror_symmetry=symmetry, policy_delay=1)
    td3 = TD3(3, 3, [-1, 0, 0], [1, 1, 1], config, seed=0, mirror_signs=STEER_SIGNS)
    for i in range(5):
        td3.update(random_batch(64, 3, 3, seed=i, low=0.0))
    obs_sign, act_sign = (np.asarray(s) for s in STEER_SIGNS)
    obs = np.random.default_rng(1).uniform(-1, 1, (32, 3))
    np.testing.assert_allclose(td3.act(obs * obs_sign, 0.0), td3.act(obs, 0.0) * act_sign,
                               atol=1e-6)  # fmt: skip
    centre = td3.act(np.array([[0.0, 0.0, 0.4]]), 0.0)
    assert centre[0, 0] == pytest.approx(0.0, abs=1e-6)  # straight ahead on the centre line
    x = torch.rand(32, 6) * 2 - 1
    mirrored = x * torch.as_tensor(np.r_[obs_sign, act_sign], dtype=torch.float32)
    gap = (td3.critic1(x) - td3.critic1(mirrored)).abs().max().item()
    assert (gap < 1e-5) == (symmetry == "actor_critic")


def test_mirror_symmetry_is_off_by_default_and_needs_valid_signs():
    plain = TD3(3, 3, [-1, 0, 0], [1, 1, 1], TD3Config(), seed=0)
    assert plain.act(np.array([[0.0, 0.0, 0.4]]), 0.0)[0, 0] != 0.0
    config = TD3Config(mirror_symmetry="actor")
    with pytest.raises(ValueError, match="mirror_signs"):
        TD3(3, 3, [-1, 0, 0], [1, 1, 1], config)
    with pytest.raises(ValueError, match="do not fit"):
        TD3(3, 3, [-1, 0, 0], [1, 1, 1], config, mirror_signs=([-1.0, -1.0], [-1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="centred on 0"):
        TD3(3, 3, [0, 0, 0], [1, 1, 1], config, mirror_signs=STEER_SIGNS)


def test_mirror_symmetric_checkpoint_round_trip():
    config = TD3Config(mirror_symmetry="actor_critic")
    a = TD3(3, 3, [-1, 0, 0], [1, 1, 1], config, seed=1, mirror_signs=STEER_SIGNS)
    a.update(random_batch(64, 3, 3, seed=0, low=0.0))
    b = TD3(3, 3, [-1, 0, 0], [1, 1, 1], config, seed=2, mirror_signs=STEER_SIGNS)
    b.load_state_dict(a.state_dict())
    obs = np.random.default_rng(0).uniform(-1, 1, (8, 3))
    np.testing.assert_array_equal(a.act(obs, 0.0), b.act(obs, 0.0))
    with pytest.raises(ValueError):  # a plain agent cannot take symmetric weights
        TD3(3, 3, [-1, 0, 0], [1, 1, 1], TD3Config(), seed=2).load_state_dict(a.state_dict())
