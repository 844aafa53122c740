"""Entering a stage: mask, relabel, warm start, frozen actor, learner settings, learning rates."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
from run_helpers import SMOKE, Crash, crash_in_first_iteration, speed_command_smoke

from curriculum.config import ConfigError, StageConfig, load_config, parse_config
from curriculum.evaluate import EvalTarget
from curriculum.runner import Run
from curriculum.stage_env import build_agent, stage_controller, stage_env_fn
from tasks.rewards import weight_vector


@pytest.mark.parametrize("warm_start_target", ["speed_controller", "stored"])
def test_entering_a_stage_relabels_and_masks(tmp_path, monkeypatch, warm_start_target):
    path = tmp_path / "smoke.yaml"
    path.write_text(
        SMOKE.read_text().replace("target: speed_controller", f"target: {warm_start_target}")
    )
    config = load_config(path)
    assert config.stages[3].entry.warm_start.target == warm_start_target
    run = Run(config, tmp_path / "run", progress=crash_in_first_iteration("full_acceleration"))
    learn_calls = []
    learn = run.trainer.learn

    def spy(updates):
        actor = copy.deepcopy(run.agent.actor.state_dict())
        targets.clear()
        out = learn(updates)
        unchanged = all(torch.equal(v, run.agent.actor.state_dict()[k]) for k, v in actor.items())
        held = run.agent.freeze_actor
        learn_calls.append((updates, run.agent.learn_mask, held, unchanged, list(targets)))
        return out

    targets = []
    target_action = run.agent._target_action

    def target_spy(next_obs, applied):
        a = target_action(next_obs, applied)
        policy = run.agent._policy(run.agent.actor_target, next_obs)
        targets.append(bool(((a - policy).abs() <= 0.25 * run.agent.half_range + 1e-6).all()))
        return a

    monkeypatch.setattr(run.agent, "_target_action", target_spy)

    monkeypatch.setattr(run.trainer, "learn", spy)
    fits = []
    imitate = run.agent.imitate

    def fit_spy(obs, action, dims, *args):
        loss = imitate(obs, action, dims, *args)
        after = run.agent.act(obs.numpy(), 0.0)[:, 1:]
        fits.append((obs.clone(), action.clone(), np.asarray(dims), after))
        return loss

    monkeypatch.setattr(run.agent, "imitate", fit_spy)
    run.create()
    with pytest.raises(Crash):
        run.train()
    assert run.agent.learn_mask == (True, True, True)  # full_acceleration unmasks gas/brake
    stored = run.buffer.stored()
    # masked_acceleration stored the controller's gas, which the agent never chose.
    assert (stored.action[:, 1] > 0).any()
    # Entering full_acceleration relabelled every stored reward under its weights (gas/brake
    # terms on); under the earlier stages' weights the same terms sum to something else.
    new = weight_vector(config.stages[3].task_config(config.layout).resolved_weights())
    old = weight_vector(config.stages[2].task_config(config.layout).resolved_weights())
    terms = stored.terms.double().numpy()
    np.testing.assert_allclose(stored.reward.numpy(), terms @ new, rtol=1e-5, atol=1e-3)
    assert not np.allclose(terms @ old, terms @ new)
    # The stage's own reward offset replaced the agent's.
    offset = config.stages[3].learner.reward_offset
    assert run.trainer.reward_offset == offset != config.agent.reward_offset
    # masked_acceleration's n_step is in force from that stage on.
    assert run.trainer.n_step == config.stages[2].learner.n_step != config.agent.n_step
    # The warm start fitted the actor's gas/brake outputs at the states stored on entry to
    # what the controller applied in masked_acceleration (stored), or to the controller
    # holding the stage's optimal speed.
    ((obs, target, dims, gas_brake),) = fits
    assert dims.tolist() == [False, True, True]
    entry = stored.obs[: len(obs)]  # the buffer had not wrapped: rows kept their places
    torch.testing.assert_close(obs, entry)
    applied = stored.action[: len(obs), 1:].numpy()
    task = config.stages[3].task_config(config.layout)
    wheel = task.wheel_speed(entry[:, 2].double().numpy())  # obs: heading, cte, speed, ...
    holding = np.stack(stage_controller(config.stages[3]).gas_brake(wheel, 74.2424), axis=-1)
    wanted, other = (applied, holding) if warm_start_target == "stored" else (holding, applied)
    np.testing.assert_allclose(target[:, 1:].numpy(), wanted, atol=1e-5)
    fresh = build_agent(config, stage_env_fn(config.stages[0], config.layout)())
    untrained = fresh.act(obs.numpy(), 0.0)[:, 1:]
    error = np.abs(gas_brake - wanted).mean()
    assert error < 0.5 * np.abs(untrained - wanted).mean()
    assert error < 0.5 * np.abs(gas_brake - other).mean()
    # ... and then trained the critics alone on that data (the actor's weights unchanged),
    # on the value of the fitted actor: every target action, gas and brake included, is the
    # target actor's (plus TD3's clipped smoothing noise), not the stored one.
    ((steps, mask, _, unchanged, smoothed),) = [c for c in learn_calls if c[2]]  # actor frozen
    assert steps == config.stages[3].entry.warm_start.critic_steps
    assert mask == (True, True, True) and unchanged
    assert len(smoothed) == config.stages[3].entry.warm_start.critic_steps and all(smoothed)
    # The stage evaluated the policy it starts from before its first iteration, and its
    # TD3+BC weight is the agent's now.
    assert run.scheduler.history[0]["stage_steps"] == 0
    assert run.agent.bc_alpha == config.stages[3].bc.alpha


def test_a_stage_tau_is_not_undone_by_the_agents_tau_reduction(tmp_path, smoke_stage_checkpoint):
    """The agent's one-off tau reduction, here due at the first iteration, must not replace
    the tau a stage sets on entry (it did: full.yaml's last stage lost its tau at once on
    seeds whose reduction had not fired in an earlier stage)."""
    text = (
        SMOKE.read_text()
        .replace(
            "  min_gradient_steps: 50\n",
            "  min_gradient_steps: 50\n"
            "  tau_reduction: {reward_threshold: -1.0e9, min_steps: 0, value: 1.0e-4}\n",
        )
        .replace("{reward_offset: 20}", "{reward_offset: 20, tau: 0.004}")
    )
    assert text.count("tau") == 2
    path = tmp_path / "tau.yaml"
    path.write_text(text)
    progress = crash_in_first_iteration("full_acceleration")
    run = Run(load_config(path), tmp_path / "run", progress=progress)
    run.init_from(smoke_stage_checkpoint, "full_acceleration")  # the reduction has not fired
    run.create()
    with pytest.raises(Crash):
        run.train()
    assert run.trainer.iterations == 1
    assert run.agent.tau == 0.004


def test_freeze_actor_steps_train_the_critics_alone_at_the_start_of_a_stage(
    tmp_path, monkeypatch, smoke
):
    data = smoke.data(2)
    data["stages"][1].update(max_steps=900, min_steps=300, criteria=[])
    data["stages"][1].setdefault("entry", {})["freeze_actor_steps"] = 300
    config = parse_config(data)
    run = Run(config, tmp_path / "run")
    seen = []  # (stage, stage steps before the iteration, actor frozen, actor changed)
    iteration = run.trainer.iteration

    def spy():
        steps, held = run.trainer.env_steps - run.stage_start, run.agent.freeze_actor
        before = [p.clone() for p in run.agent.actor.parameters()]
        stats = iteration()
        after = run.agent.actor.parameters()
        changed = any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
        seen.append((run.stage.name, steps, held, changed))
        return stats

    monkeypatch.setattr(run.trainer, "iteration", spy)
    run.create()
    run.train()
    first = [r for r in seen if r[0] == "fixed_speed"]
    second = [r for r in seen if r[0] == "sampled_speed"]
    assert not any(held for _, _, held, _ in first)
    assert [held for _, steps, held, _ in second] == [steps < 300 for _, steps, _, _ in second]
    assert any(held for *_, held, _ in second) and not all(h for *_, h, _ in second)
    for _, _, held, changed in second:
        assert changed != held  # frozen: the actor did not move; thawed: it trained
    assert run.agent.freeze_actor is False  # not left on after the stage
    data["stages"][1].update(min_steps=200)
    with pytest.raises(ConfigError, match=r"freeze_actor_steps \(300\) exceeds min_steps \(200\)"):
        parse_config(data)


def test_a_speed_command_stage_relabels_rows_with_the_command_holding_their_speed(
    tmp_path, monkeypatch
):
    from tasks.action_mask import SpeedCommandWrapper

    config = load_config(speed_command_smoke(tmp_path))
    run = Run(config, tmp_path / "run", progress=crash_in_first_iteration("full_acceleration"))
    fits = []
    imitate = run.agent.imitate

    def fit_spy(obs, action, dims, *args):
        stored = run.buffer.stored()
        fits.append((stored.obs.clone(), stored.action.clone(), action.clone(), np.asarray(dims)))
        return imitate(obs, action, dims, *args)

    monkeypatch.setattr(run.agent, "imitate", fit_spy)
    before = []
    relabel = run.buffer.relabel

    def relabel_spy(weights):  # the reward relabel comes first: the masked stage's rows
        before.append(run.buffer.stored().obs.clone())
        return relabel(weights)

    monkeypatch.setattr(run.buffer, "relabel", relabel_spy)
    run.create()
    with pytest.raises(Crash):
        run.train()
    ((obs, stored, target, dims),) = fits
    env = stage_env_fn(config.stages[3], config.layout)()
    while not isinstance(env, SpeedCommandWrapper):
        env = env.env  # the stage's env (training and evaluation) drives through it
    assert env.rate == 3.0 and (env.low, env.high) == (30.0, 90.0)
    # The masked stage's pedal positions became the command that holds each row's wheel
    # speed in this wrapper; rows it cannot hold went: outside its 30-90 rad/s, or more than
    # rate / leak = 30 rad/s from its base speed (beyond full gas or full brake).
    task = env.unwrapped.config
    speed_col = env.unwrapped.obs_names.index("speed")
    wheel = task.wheel_speed(before[-1][:, speed_col].double())
    held = (wheel >= 30.0) & (wheel <= 90.0) & ((wheel - env.base_speed).abs() <= 30.0)
    assert 0 < held.sum() < len(wheel) and len(stored) == held.sum()
    kept = task.wheel_speed(obs[:, speed_col].double())
    assert torch.equal(kept, wheel[held])  # in their order
    command = (stored[:, 1] - stored[:, 2]).double()
    assert torch.allclose(command, 0.1 * (kept - env.base_speed) / 3.0, atol=1e-6)
    assert torch.allclose(stored[:, 1] + stored[:, 2], torch.ones(len(stored)))
    # The warm start fitted gas and brake to the command that keeps the base speed (equal
    # pedals); the steering stayed.
    assert (target[:, 1:] == 0.5).all()
    assert torch.equal(target[:, 0], stored[:, 0]) and dims.tolist() == [False, True, True]
    assert run.agent.bc_mask == (True, False, False)  # TD3+BC pulls the steering only
    assert run.agent.noise_scale == (1.0, 3.0, 3.0)  # the commands explore more widely
    assert run.agent.noise_correlation == (0.0, 0.98, 0.98)  # and for longer stretches
    assert run.agent.actor_preactivation == 0.001  # the stage's, the agent's being 0
    # The classical controllers drive the same stage on their own pedals.
    from curriculum.evaluate import classical_driver

    _, env_fn, _ = classical_driver(config.stages[3], config.layout, "constant_speed")
    env = env_fn()
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(3))
    assert info["applied_action"][1] > 0  # the speed controller's gas, not a command


def test_a_stage_is_evaluated_under_its_eval_task(tmp_path, monkeypatch, smoke):
    import curriculum.stage_eval as stage_eval  # where the run's evaluations drive

    config = smoke.config(1, max_steps=300, eval_task={"speed": 30})
    assert config.stages[0].task_config().speed == 50  # trained as before
    evaluated = []
    evaluate = stage_eval.evaluate_agent

    def spy(agent, stage, *args, **kwargs):
        evaluated.append(stage.task_config().speed)
        return evaluate(agent, stage, *args, **kwargs)

    monkeypatch.setattr(stage_eval, "evaluate_agent", spy)
    run = Run(config, tmp_path / "run")
    run.create()
    run.train()
    assert evaluated == [30]
    # The cars really ran at 30 rad/s: 30 rad/s x wheel radius 0.67 = 20 world units/s at most.
    report = json.loads((tmp_path / "run" / "eval" / "fixed_speed.json").read_text())
    assert 10 < report["mean_speed"] < 21
    # `curriculum eval` scores the stage's checkpoint as its evaluations did.
    target = EvalTarget.open(tmp_path / "run")
    assert target.stage.task_config().speed == 30
    assert "segment_rule" not in target.label


def test_a_stages_reward_shaping_is_in_force_from_its_stage_on(tmp_path):
    text = SMOKE.read_text().replace(
        "    learner: {n_step: 3}",
        "    learner: {reward_shaping: {centre_abs: 1, cte_excess: 2}, n_step: 3}",
    )
    path = tmp_path / "shaped.yaml"
    path.write_text(text)
    config = load_config(path)
    shaping = {"centre_abs": 1, "cte_excess": 2}
    assert config.learner_settings(1).reward_shaping == config.agent.reward_shaping  # before it
    assert config.learner_settings(3).reward_shaping == shaping  # after it
    seen = {}

    def progress(info):
        seen.setdefault(info["stage"], run.trainer._shaping)
        if info["stage"] == "full_acceleration":
            raise Crash

    run = Run(config, tmp_path / "run", progress=progress)
    run.create()
    with pytest.raises(Crash):
        run.train()
    assert seen["sampled_speed"] is None  # the smoke agent's own: none
    expected = torch.as_tensor(weight_vector({"centre_abs": 1, "cte_excess": 2}))
    for stage in ("masked_acceleration", "full_acceleration"):
        assert torch.equal(seen[stage], expected.float())
    learner = {"reward_shaping": {"wide": 1}}
    with pytest.raises(ValueError, match="unknown reward terms"):
        StageConfig(name="s", kind="fixed_speed", max_steps=10, learner=learner)


@pytest.mark.parametrize(
    "where, finals",
    [("agent", (0.2, 0.2)), ("second stage", (1.0, 0.2))],
)
def test_learning_rates_fall_over_each_stage_and_restart_on_the_next(
    tmp_path, monkeypatch, where, finals, smoke
):
    data = smoke.data(2)
    if where == "agent":
        data["agent"]["lr_final_fraction"] = 0.2
    else:  # learner.lr_final_fraction: the first stage keeps the agent's constant rate
        data["stages"][1].setdefault("learner", {})["lr_final_fraction"] = 0.2
    config = parse_config(data)
    run = Run(config, tmp_path / "run")
    seen = []  # (stage, stage steps before the iteration, actor lr, critic lr)
    iteration = run.trainer.iteration

    def spy():
        a, c = (o.param_groups[0]["lr"] for o in (run.agent.actor_optim, run.agent.critic_optim))
        seen.append((run.stage.name, run.trainer.env_steps - run.stage_start, a, c))
        stats = iteration()
        assert (stats["actor_lr"], stats["critic_lr"]) == (a, c)  # logged to TensorBoard
        return stats

    monkeypatch.setattr(run.trainer, "iteration", spy)
    run.create()
    run.train()
    base_a, base_c = config.agent.actor_lr, config.agent.critic_lr
    names = ("fixed_speed", "sampled_speed")
    for name, stage, final in zip(names, config.stages, finals, strict=True):
        rows = [r for r in seen if r[0] == name]
        assert rows[0][1:] == (0, base_a, base_c)  # each stage starts at the full rate
        for _, steps, a, c in rows:
            scale = 1 - (1 - final) * min(steps / stage.max_steps, 1)
            assert a == pytest.approx(base_a * scale) and c == pytest.approx(base_c * scale)
        # and it fell within the stage, where its fraction is under 1
        assert (rows[-1][2] < base_a) == (final < 1)
