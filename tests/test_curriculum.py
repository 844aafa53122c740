"""Promotion logic, stage entry (mask, relabel), crash and resume, config diffs."""

import copy
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from agents.td3 import TD3
from curriculum.checkpoint import load_checkpoint
from curriculum.cli import main
from curriculum.config import ConfigError, StageConfig, load_config, parse_config, read_yaml
from curriculum.config_compat import MOVED_STAGE_KEYS
from curriculum.evaluate import EvalTarget
from curriculum.runner import Run
from curriculum.scheduler import StageScheduler
from curriculum.stage_env import build_agent, stage_controller, stage_env_fn
from tasks.rewards import weight_vector

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
SMOKE_BC = "    bc: {alpha: 2.5, reference: speed_controller}\n"  # its last stage's TD3+BC line


def stage(**kw):
    base = dict(
        name="s",
        kind="fixed_speed",
        max_steps=1000,
        criteria=[{"metric": "avg_cte", "op": "<=", "value": 0.5}],
    )
    base.update(kw)
    return StageConfig(**base)


def feed(scheduler, values, step=100):
    out = []
    for k, v in enumerate(values):
        out.append(scheduler.observe({"avg_cte": v}, stage_steps=(k + 1) * step))
    return out


def test_promotes_after_patience_consecutive_passes():
    decisions = feed(StageScheduler(stage(patience=3)), [0.4, 0.4, 0.9, 0.4, 0.4, 0.4])
    assert [d.action for d in decisions] == ["continue"] * 5 + ["promote"]
    assert "not <= 0.5" in decisions[2].reason  # says which criterion failed and by how much
    assert decisions[4].reason == "criteria held 2/3 times"
    assert decisions[5].checks[0] == {
        "metric": "avg_cte",
        "op": "<=",
        "threshold": 0.5,
        "value": 0.4,
        "held": True,
    }


def test_best_evaluation_is_the_one_meeting_most_criteria():
    from curriculum.scheduler import selection_score

    s = stage(
        criteria=[
            {"metric": "lap_completion_rate", "op": ">=", "value": 1.0},
            {"metric": "avg_cte", "op": "<=", "value": 0.5},
        ]
    )

    def ev(laps, cte, off, reward):
        m = {"lap_completion_rate": laps, "avg_cte": cte, "off_road_episodes": off}
        return selection_score({**m, "avg_reward_per_step": reward}, s)

    fast = ev(1.0, 0.3, 0, 18.0)
    slow = ev(0.0, 0.2, 0, 19.5)  # more reward per step, but no lap completed
    assert fast > slow
    assert ev(0.0, 0.2, 0, 19.5) > ev(0.0, 0.2, 1, 19.9)  # then fewest off road
    assert ev(1.0, 0.3, 0, 18.5) > fast  # then reward per step
    no_criteria = stage(criteria=[])  # the ordering before criteria counted
    assert selection_score({"off_road_episodes": 0, "avg_reward_per_step": 9.0}, no_criteria) > (
        selection_score({"off_road_episodes": 1, "avg_reward_per_step": 9.9}, no_criteria)
    )


def test_min_steps_holds_promotion_back():
    decisions = feed(StageScheduler(stage(min_steps=250)), [0.1, 0.1, 0.1])
    assert [d.action for d in decisions] == ["continue", "continue", "promote"]
    assert "min_steps=250" in decisions[0].reason


@pytest.mark.parametrize("policy", ["stop", "promote"])
def test_budget_exhausted_either_way(policy):
    s = stage(max_steps=300, on_budget_exhausted=policy)
    decisions = feed(StageScheduler(s), [0.9, 0.9, 0.9])
    assert [d.action for d in decisions] == ["continue", "continue", policy]
    assert decisions[-1].reason.startswith("budget of 300 steps used; still failing: avg_cte=0.9")


def test_a_lap_time_criterion_fails_while_no_lap_is_completed():
    s = stage(criteria=[{"metric": "mean_lap_time_s", "op": "<=", "value": 30.0}])
    scheduler = StageScheduler(s)
    first = scheduler.observe({"mean_lap_time_s": None}, stage_steps=100)
    assert first.action == "continue" and "mean_lap_time_s=none not <= 30" in first.reason
    assert not first.checks[0]["held"]
    assert scheduler.observe({"mean_lap_time_s": 28.5}, stage_steps=200).action == "promote"


def test_no_criteria_runs_the_whole_budget():
    decisions = feed(StageScheduler(stage(criteria=[], max_steps=200)), [0.0, 0.0])
    assert [d.action for d in decisions] == ["continue", "promote"]


def test_scheduler_state_round_trip():
    a = StageScheduler(stage(patience=2))
    feed(a, [0.1])
    b = StageScheduler(stage(patience=2))
    b.load_state_dict(a.state_dict())
    assert feed(b, [0.1], step=200)[0].action == "promote"


def test_stage_masks():
    assert stage(kind="masked_acceleration").masked == (False, True, True)
    assert stage(kind="masked_acceleration").learn_mask(3) == [True, False, False]
    assert stage(kind="full_acceleration").learn_mask(3) == [True, True, True]
    assert stage().learn_mask(1) == [True]


class Crash(Exception):
    pass


def crash_in(stage_name):
    """A progress callback that dies once `stage_name` has been evaluated once."""

    def progress(info):
        if (
            info["stage"] == stage_name
            and info["last_eval"]
            and info["last_eval"]["stage"] == stage_name
        ):
            raise Crash

    return progress


def crashed_run(config, run_dir, progress) -> Run:
    """A new run of ``config`` in ``run_dir``, trained until ``progress`` raises Crash."""
    run = Run(config, run_dir, progress=progress)
    run.create()
    with pytest.raises(Crash):
        run.train()
    return run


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


def test_td3_bc_needs_its_alpha_and_the_speed_controller_a_full_acceleration_stage(tmp_path):
    bad = tmp_path / "bad.yaml"
    text = SMOKE.read_text()
    assert text.count(SMOKE_BC) == 1
    bad.write_text(text.replace("bc: {alpha: 2.5, ", "bc: {"))
    with pytest.raises(ConfigError, match=r"\(full_acceleration\)\.bc\.alpha: required key"):
        load_config(bad)
    with pytest.raises(ValueError, match="bc.reference: speed_controller .* full_acceleration"):
        stage(kind="masked_acceleration", bc={"alpha": 1.0, "reference": "speed_controller"})


def test_relabel_across_other_reward_constants_is_refused(tmp_path):
    # Stored raw terms carry the collecting stage's constants; a relabel changes weights only.
    bad = tmp_path / "bad.yaml"
    text = SMOKE.read_text()
    assert text.count("    task: {stall_penalty: 0}\n") == 1  # the last stage's
    bad.write_text(text.replace("    task: {stall_penalty: 0}\n",
                                "    task: {stall_penalty: 0, optimal_speed: 0.6}\n"))  # fmt: skip
    with pytest.raises(
        ConfigError,
        match=r"relabels transitions stored in stage 'masked_acceleration'.*"
        r"optimal_speed \(0.5 there, 0.6 here\)",
    ):
        load_config(bad)


def test_warm_start_on_the_speed_controller_needs_the_speed_observed(tmp_path):
    text = SMOKE.read_text().replace("  observe_speed: true\n", "  observe_speed: false\n")
    assert text != SMOKE.read_text()
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match="entry.warm_start.target and bc.reference speed_con"):
        load_config(bad)
    text = text.replace("target: speed_controller", "target: stored")
    bad.write_text(text.replace("reference: speed_controller}", "reference: stored}"))
    assert load_config(bad).stages[3].entry.warm_start.target == "stored"
    bad.write_text(SMOKE.read_text().replace("target: speed_controller", "target: pid"))
    with pytest.raises(ConfigError, match="warm_start.target"):
        load_config(bad)


def test_warm_start_only_on_a_stage_that_unmasks(tmp_path):
    bad = tmp_path / "bad.yaml"
    anchor = "    max_steps: 300\n    # Promotes"  # in the sampled_speed stage
    text = SMOKE.read_text().replace(anchor, "    entry: {warm_start: {}}\n" + anchor)
    assert text != SMOKE.read_text()
    bad.write_text(text)
    with pytest.raises(ConfigError, match="warm_start"):
        load_config(bad)
    cleared = SMOKE.read_text().replace("      replay: relabel\n", "      replay: clear\n")
    assert cleared != SMOKE.read_text()
    bad.write_text(cleared)
    with pytest.raises(ConfigError, match="replay: clear empties"):
        load_config(bad)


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


def test_a_resumed_stage_keeps_its_actor_frozen_until_the_same_step(tmp_path, monkeypatch, smoke):
    data = smoke.data(2)
    data["stages"][1].update(max_steps=1200, min_steps=600, criteria=[])
    data["stages"][1].setdefault("entry", {})["freeze_actor_steps"] = 600
    # dies after the stage's first evaluation, while the actor is frozen
    crashed_run(parse_config(data), tmp_path / "run", crash_in("sampled_speed"))
    resumed = Run.from_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")
    seen = []  # (stage steps before the iteration, actor frozen)
    iteration = resumed.trainer.iteration

    def spy():
        seen.append((resumed.trainer.env_steps - resumed.stage_start, resumed.agent.freeze_actor))
        return iteration()

    monkeypatch.setattr(resumed.trainer, "iteration", spy)
    assert resumed.train() == "finished"
    assert 0 < seen[0][0] < 600 and seen[0][1]  # resumed mid-stage, still frozen
    assert [held for _, held in seen] == [steps < 600 for steps, _ in seen]
    assert not seen[-1][1]


def crash_in_first_iteration(stage_name):
    def progress(info):
        if info["stage"] == stage_name:
            raise Crash

    return progress


class _NullWriter:
    def add_scalar(self, *a, **k):
        pass

    def add_text(self, *a, **k):
        pass


def test_resume_after_crash_restores_stage_and_counters(tmp_path):
    run_dir = tmp_path / "run"
    # dies mid-stage, after the stage's first evaluation
    crashed_run(load_config(SMOKE), run_dir, crash_in("fixed_speed"))
    saved = load_checkpoint(run_dir / "checkpoints" / "latest.pt")
    state = json.loads((run_dir / "state.json").read_text())
    assert saved["stage_name"] == "fixed_speed" == state["stage"] and saved["stage_entered"]

    resumed = Run.from_checkpoint(run_dir / "checkpoints" / "latest.pt")
    assert resumed.stage.name == "fixed_speed"
    assert resumed.trainer.env_steps == saved["trainer"]["env_steps"] == state["env_steps"]
    assert resumed.agent.num_updates == saved["agent"]["num_updates"] > 0
    assert len(resumed.buffer) == saved["buffer"]["size"]
    assert resumed.scheduler.history == saved["scheduler"]["history"] != []
    assert resumed.next_eval == saved["next_eval"]
    # Where the time went is kept across the resume, and its parts sum to no more than it.
    spent = state["time_s"]
    assert resumed.time_spent == saved["time_spent"] == spent
    assert min(spent[k] for k in ("collecting", "learning", "evaluating")) > 0
    assert sum(spent.values()) <= state["elapsed_s"] == saved["elapsed"]
    assert resumed.train() == "finished"
    for name in ("fixed_speed", "sampled_speed", "masked_acceleration", "full_acceleration"):
        load_checkpoint(run_dir / "checkpoints" / f"{name}.pt")
    final = json.loads((run_dir / "state.json").read_text())
    assert all(final["time_s"][k] > spent[k] for k in spent)  # three stages entered since
    # The run's last evaluation counts in its time: elapsed_s is taken after it.
    assert sum(final["time_s"].values()) <= final["elapsed_s"]
    assert final["elapsed_s"] == load_checkpoint(run_dir / "checkpoints" / "latest.pt")["elapsed"]


def test_a_resumed_stage_is_not_entered_again_nor_its_reductions_redone(tmp_path, monkeypatch):
    """Resumed inside its last stage, a run must neither enter that stage again (clear or
    relabel the buffer, warm-start the actor once more) nor let the agent's one-off
    reductions, due at every iteration here, replace the noise and tau the stage sets."""
    text = (
        SMOKE.read_text()
        .replace(
            "  min_gradient_steps: 50\n",
            "  min_gradient_steps: 50\n"
            "  noise_reduction: {reward_threshold: -1.0e9, value: 0.001}\n"
            "  tau_reduction: {reward_threshold: -1.0e9, min_steps: 0, value: 1.0e-4}\n",
        )
        .replace(
            "    learner: {reward_offset: 20}\n",
            "    learner: {reward_offset: 20, tau: 0.004, exploration_noise: 0.07}\n",
        )  # fmt: skip
    )
    path = tmp_path / "own.yaml"
    path.write_text(text)
    run_dir = tmp_path / "run"
    run = crashed_run(load_config(path), run_dir, crash_in("full_acceleration"))
    assert (run.agent.exploration_noise, run.agent.tau) == (0.07, 0.004)
    saved = load_checkpoint(run_dir / "checkpoints" / "latest.pt")
    resumed = Run.from_checkpoint(run_dir / "checkpoints" / "latest.pt")
    entries = []
    for name in ("clear", "relabel"):
        monkeypatch.setattr(resumed.buffer, name, lambda *a, name=name: entries.append(name))
    monkeypatch.setattr(resumed.entry, "_warm_start", lambda *a: entries.append("warm start"))
    sizes = []
    iteration = resumed.trainer.iteration

    def first_size_then_iterate():
        sizes.append(len(resumed.buffer))
        return iteration()

    monkeypatch.setattr(resumed.trainer, "iteration", first_size_then_iterate)
    assert resumed.train() == "finished"
    assert entries == []
    assert sizes[0] == saved["buffer"]["size"]
    assert resumed.trainer.iterations > saved["trainer"]["iterations"]  # it did train on
    assert (resumed.agent.exploration_noise, resumed.agent.tau) == (0.07, 0.004)


def test_a_resumed_stage_pulls_td3_bc_towards_the_speed_controller(tmp_path, monkeypatch):
    """bc.reference is rebuilt from the config, not the checkpoint: a run resumed in the
    stage must pull gas and brake towards the controller as the uninterrupted one does."""
    config = load_config(SMOKE)
    assert config.stages[3].bc.reference == "speed_controller"
    run_dir = tmp_path / "run"
    # after the stage's entry evaluation, checkpointed
    crashed_run(config, run_dir, crash_in("full_acceleration"))
    resumed = Run.from_checkpoint(run_dir / "checkpoints" / "latest.pt")
    assert resumed.stage.name == "full_acceleration" and resumed.trainer.bc_reference is None
    batches = []
    update = resumed.agent.update

    def spy(batch):
        batches.append(batch)
        return update(batch)

    monkeypatch.setattr(resumed.agent, "update", spy)
    assert resumed.train() == "finished"
    assert batches and all(b.bc_action is not None for b in batches)
    b = batches[-1]
    task = config.stages[3].task_config(config.layout)
    wheel = task.wheel_speed(b.obs[:, 2])
    gas, brake = stage_controller(config.stages[3]).gas_brake(wheel, 74.2424)  # speed_n 0.5
    torch.testing.assert_close(b.bc_action[:, 1:], torch.stack([gas, brake], -1), atol=1e-5, rtol=0)
    torch.testing.assert_close(b.bc_action[:, 0], b.action[:, 0])  # steering: the stored one
    assert not torch.allclose(b.bc_action, b.action)


def test_td3_bc_on_the_entry_policy_pulls_towards_the_stages_start_through_a_resume(tmp_path):
    # bc.reference: entry_policy. The anchor is the actor the entry evaluation drove (after the
    # warm start); it is kept in the checkpoint, so a resumed stage keeps the same one.
    path = tmp_path / "anchored.yaml"
    path.write_text(
        SMOKE.read_text().replace("reference: speed_controller}", "reference: entry_policy}")
    )
    config = load_config(path)
    run_dir = tmp_path / "run"
    crashed_run(config, run_dir, crash_in("full_acceleration"))
    checkpoints = run_dir / "checkpoints"
    entry = load_checkpoint(checkpoints / "full_acceleration.entry.pt")["agent"]
    assert load_checkpoint(checkpoints / "masked_acceleration.pt")["agent"]["bc_anchor"] is None
    resumed = Run.from_checkpoint(checkpoints / "latest.pt")
    assert resumed.train() == "finished"
    final = load_checkpoint(checkpoints / "full_acceleration.pt")["agent"]
    assert final["bc_anchor"].keys() == entry["actor"].keys()
    assert all(torch.equal(final["bc_anchor"][k], entry["actor"][k]) for k in entry["actor"])
    assert not all(torch.equal(final["actor"][k], entry["actor"][k]) for k in entry["actor"])
    bad = tmp_path / "bad.yaml"
    bad.write_text(path.read_text().replace("bc: {alpha: 2.5, ", "bc: {"))
    with pytest.raises(ConfigError, match=r"bc\.alpha: required key missing"):
        load_config(bad)


def test_a_stage_with_an_actor_average_is_judged_on_it_and_hands_it_over(tmp_path, monkeypatch):
    # hand_over.actor_average on the smoke config's last stage, through a crash and resume:
    # every evaluation of the stage drives the average, which is in the checkpoints, and the
    # stage's checkpoint holds it as its actor.
    path = tmp_path / "averaged.yaml"
    path.write_text(
        SMOKE.read_text().replace(SMOKE_BC, SMOKE_BC + "    hand_over: {actor_average: 30}\n")
    )
    config = load_config(path)
    assert config.stages[3].hand_over.actor_average == 30
    driven = []
    evaluate_act = TD3.evaluate_act
    monkeypatch.setattr(
        TD3,
        "evaluate_act",
        lambda self, obs: driven.append(self.actor_average is not None) or evaluate_act(self, obs),
    )
    run_dir = tmp_path / "run"
    crashed_run(config, run_dir, crash_in("full_acceleration"))
    checkpoints = run_dir / "checkpoints"
    assert load_checkpoint(checkpoints / "latest.pt")["agent"]["actor_average"] is not None
    assert load_checkpoint(checkpoints / "masked_acceleration.pt")["agent"]["actor_average"] is None
    driven.clear()
    resumed = Run.from_checkpoint(checkpoints / "latest.pt")
    adopted = []
    adopt = resumed.agent.adopt_actor_average

    def spy():
        adopted.append(copy.deepcopy(resumed.agent.actor_average.state_dict()))
        adopt()

    monkeypatch.setattr(resumed.agent, "adopt_actor_average", spy)
    assert resumed.train() == "finished"
    assert driven and all(driven)
    final = load_checkpoint(checkpoints / "full_acceleration.pt")["agent"]
    assert final["actor_average"] is None and len(adopted) == 1
    assert all(torch.equal(final["actor"][k], adopted[0][k]) for k in adopted[0])


def _fallback_config(tmp_path, criterion):
    """The smoke config's last stage with average_role: fallback and ``criterion``, running
    its whole budget of two evaluations after its entry."""
    path = tmp_path / "fallback.yaml"
    path.write_text(
        SMOKE.read_text().replace(
            SMOKE_BC,
            SMOKE_BC + "    hand_over: {weights: best, actor_average: 30, average_role: fallback}\n"
            f"    criteria: [{criterion}]\n",
        )
    )
    config = load_config(path)
    config.stages[3].max_steps = config.stages[3].min_steps = 600  # it runs its budget
    return config


def test_a_fallback_average_is_evaluated_when_the_actor_misses_and_can_be_handed_over(
    tmp_path, monkeypatch
):
    # hand_over.average_role: fallback. Every evaluation misses the criterion, so after the
    # entry (where the average is the actor) each is followed by one of the average, which
    # decides nothing but can be handed over: here it is made to score best at its first.
    config = _fallback_config(tmp_path, '{metric: avg_cte, op: "<=", value: -1}')
    import curriculum.selection as selection

    real_score = selection.selection_score
    monkeypatch.setattr(
        selection,
        "selection_score",
        lambda m, s: [float(m.get("policy") == "actor_average"), *real_score(m, s)],
    )
    judged, averages = [], []
    evaluate_act, evaluate_average = TD3.evaluate_act, Run._evaluate_average
    monkeypatch.setattr(
        TD3,
        "evaluate_act",
        lambda self, obs: (
            judged.append(self.actor_average is not None and self.average_judged)
            or evaluate_act(self, obs)
        ),
    )

    def spy(self, stage_steps):
        averages.append(copy.deepcopy(self.agent.actor_average.state_dict()))
        return evaluate_average(self, stage_steps)

    monkeypatch.setattr(Run, "_evaluate_average", spy)
    run_dir = tmp_path / "run"
    run = Run(config, run_dir)
    run.create()
    assert run.train() == "finished"
    assert judged and not any(judged)  # evaluate_act drove the actor, never the average
    history = json.loads((run_dir / "state.json").read_text())["history"]
    actions = [h["action"] for h in history]
    assert actions.count("candidate") == len(averages) == len(actions) // 2 >= 1
    assert actions[0] != "candidate" and actions[1] != "candidate"  # none on entry
    first = next(h for h in history if h["action"] == "candidate")
    assert first["metrics"]["policy"] == "actor_average"
    final = load_checkpoint(run_dir / "checkpoints" / "full_acceleration.pt")["agent"]
    assert final["actor_average"] is None
    assert all(torch.equal(final["actor"][k], averages[0][k]) for k in averages[0])
    result = json.loads((run_dir / "eval" / "full_acceleration.json").read_text())
    assert result["handed_over"].endswith("(the actor's moving average)")
    assert result["stage_steps"] == first["stage_steps"]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    tags = events.Tags()["scalars"]
    assert "eval_full_acceleration_average/avg_cte" in tags
    # The average's evaluations have their own tags, never the actor's.
    actor = [h["metrics"]["avg_cte"] for h in history if h["action"] != "candidate"]
    average = [h["metrics"]["avg_cte"] for h in history if h["action"] == "candidate"]
    logged = {
        tag: [e.value for e in events.Scalars(tag)]
        for tag in ("eval_full_acceleration/avg_cte", "eval_full_acceleration_average/avg_cte")
    }
    assert list(logged.values()) == [pytest.approx(actor), pytest.approx(average)]
    assert events.Scalars("eval/avg_cte")[-1].value == pytest.approx(actor[-1])


def test_a_fallback_average_is_not_evaluated_while_the_actor_meets_the_criteria(tmp_path):
    config = _fallback_config(tmp_path, '{metric: avg_reward_per_step, op: ">=", value: -1e9}')
    # Through a crash and resume: the average's role is in the checkpoint.
    run_dir = tmp_path / "run"
    crashed_run(config, run_dir, crash_in("full_acceleration"))
    latest = load_checkpoint(run_dir / "checkpoints" / "latest.pt")["agent"]
    assert latest["actor_average"] is not None and not latest["average_judged"]
    resumed = Run.from_checkpoint(run_dir / "checkpoints" / "latest.pt")
    assert not resumed.agent.average_judged
    assert resumed.train() == "finished"
    history = json.loads((run_dir / "state.json").read_text())["history"]
    assert len(history) >= 3 and all(h["action"] != "candidate" for h in history)


def test_a_fallback_average_needs_its_horizon_and_the_best_hand_over(tmp_path):
    base = {"name": "s", "kind": "fixed_speed", "max_steps": 1000}
    fallback = {"average_role": "fallback"}
    with pytest.raises(ValueError, match="set actor_average"):
        StageConfig(**base, hand_over={**fallback, "weights": "best"})
    with pytest.raises(ValueError, match="and weights: best"):
        StageConfig(**base, hand_over={**fallback, "actor_average": 100})
    ok = StageConfig(**base, hand_over={**fallback, "actor_average": 100, "weights": "best"})
    assert ok.hand_over.average_role == "fallback"


def _confirmed_config(tmp_path):
    """The smoke config's last stage choosing its best with confirm_episodes: 3, running its
    whole budget of two evaluations after its entry."""
    path = tmp_path / "confirmed.yaml"
    path.write_text(
        SMOKE.read_text().replace(
            SMOKE_BC, SMOKE_BC + "    hand_over: {weights: best, confirm_episodes: 3}\n"
        )
    )
    config = load_config(path)
    config.stages[3].max_steps = config.stages[3].min_steps = 600
    return config


def test_a_would_be_best_is_confirmed_on_more_tracks_and_dropped_if_it_fails(tmp_path, monkeypatch):
    # hand_over.confirm_episodes. Scores rise with the stage's steps, so each evaluation
    # would become the best and is driven on the 3 tracks after the 2 evaluation tracks; the
    # last one's confirmation is made to fail. The stage must then hand over the one before,
    # though the last scored higher on its own tracks.
    config = _confirmed_config(tmp_path)
    import curriculum.selection as selection

    monkeypatch.setattr(
        selection,
        "selection_score",
        lambda m, s: [-float(m.get("failed", 0)), float(m["stage_steps"])],
    )
    confirmations = []
    compute_metrics = selection.compute_metrics

    def failing_third(episodes):
        confirmations.append([e.seed for e in episodes])
        return {**compute_metrics(episodes), "failed": len(confirmations) == 3}

    monkeypatch.setattr(selection, "compute_metrics", failing_third)
    run_dir = tmp_path / "run"
    run = Run(config, run_dir)
    run.create()
    assert run.train() == "finished"
    ev = config.eval
    tracks = list(range(ev.seed, ev.seed + ev.episodes + 3))
    assert confirmations == [tracks] * 3  # the entry's and both evaluations'
    history = json.loads((run_dir / "state.json").read_text())["history"]
    confirmed = [h for h in history if h["action"] == "confirmation"]
    steps = [h["stage_steps"] for h in history if h["action"] != "confirmation"]
    assert [h["stage_steps"] for h in confirmed] == steps and len(steps) == 3
    assert [h["reason"].endswith("kept as the stage's best") for h in confirmed] == [
        True,
        True,
        False,
    ]
    result = json.loads((run_dir / "eval" / "full_acceleration.json").read_text())
    assert result["handed_over"] == f"best evaluation, stage step {steps[1]:,}"
    assert len(result["per_episode"]) == 5  # the best's metrics are over all its tracks
    assert load_checkpoint(run_dir / "checkpoints" / "latest.pt")["last_score"] == [-1.0, steps[2]]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    assert len(events.Scalars("eval_full_acceleration_confirmed/avg_cte")) == 3
    assert len(events.Scalars("eval_full_acceleration/avg_cte")) == 3  # the actor's alone


def test_an_evaluation_below_the_best_is_not_confirmed(tmp_path, monkeypatch):
    config = _confirmed_config(tmp_path)
    import curriculum.selection as selection

    monkeypatch.setattr(selection, "selection_score", lambda m, s: [-float(m["stage_steps"])])
    confirmations = []
    compute_metrics = selection.compute_metrics
    monkeypatch.setattr(
        selection, "compute_metrics", lambda e: confirmations.append(e) or compute_metrics(e)
    )
    run = Run(config, tmp_path / "run")
    run.create()
    assert run.train() == "finished"
    assert len(confirmations) == 1  # the entry's: the later ones score below it


def test_weights_already_driven_on_the_tracks_are_not_driven_again(tmp_path, monkeypatch):
    # The last stage's actor is frozen for its whole budget, so its three evaluations (and the
    # confirmations of the would-be bests) drive the same weights on the same tracks. Driven
    # once, they must give a run identical to one that drives every time.
    import curriculum.runner as runner

    kept_by_default = runner.DRIVES_KEPT

    def train(name, kept):
        monkeypatch.setattr(runner, "DRIVES_KEPT", kept)
        config = _confirmed_config(tmp_path)
        config.stages = [config.stages[0], config.stages[3]]
        config.stages[0].max_steps = 300
        config.stages[1].entry.freeze_actor_steps = 600
        drives = []
        evaluate = runner.evaluate_agent

        def spy(agent, stage, layout, seeds, *args, **kwargs):
            drives.append((stage.name, tuple(seeds)))
            return evaluate(agent, stage, layout, seeds, *args, **kwargs)

        monkeypatch.setattr(runner, "evaluate_agent", spy)
        run = Run(config, tmp_path / name)
        run.create()
        assert run.train() == "finished"
        state = json.loads((tmp_path / name / "state.json").read_text())
        best = load_checkpoint(tmp_path / name / "checkpoints" / "full_acceleration.pt")
        return drives, state, best["agent"]["actor"]

    every, state, actor = train("every", kept=0)
    once, state_once, actor_once = train("once", kept=kept_by_default)
    last = [d for d in every if d[0] == "full_acceleration"]
    assert len(last) >= 4  # three evaluations and at least the entry's confirmation
    assert [d for d in once if d[0] == "full_acceleration"] == list(dict.fromkeys(last))
    for key in ("history", "completed_stages", "last_eval", "env_steps", "gradient_steps"):
        assert state_once[key] == state[key]
    assert all(torch.equal(actor_once[k], actor[k]) for k in actor)


def test_confirm_episodes_needs_the_best_hand_over():
    with pytest.raises(ValueError, match="confirm_episodes .* set weights: best"):
        stage(hand_over={"confirm_episodes": 10})
    confirmed = stage(hand_over={"confirm_episodes": 10, "weights": "best"})
    assert confirmed.hand_over.confirm_episodes == 10


def test_state_json_is_never_ahead_of_latest_pt(tmp_path, monkeypatch):
    # A kill between the two writes must leave state.json saying no more than a resume will
    # start from. The resume drill once caught state.json at 52,920 env steps over a latest.pt
    # at 47,889: state.json had been written first.
    seen = []
    write_state = Run._write_state

    def checked(self, error=None):
        latest = self.dir / "checkpoints" / "latest.pt"
        if latest.exists():
            seen.append((self.trainer.env_steps, load_checkpoint(latest)["trainer"]["env_steps"]))
        write_state(self, error)

    monkeypatch.setattr(Run, "_write_state", checked)
    run = Run(load_config(SMOKE), tmp_path / "run")
    run.create()
    assert run.train() == "finished"
    assert len(seen) >= 8 and all(state == saved for state, saved in seen)


# Killed from inside, with SIGKILL (no handler, no clean-up), in sampled_speed's first
# iteration: latest.pt is the one written between the first two stages, from which a resume
# enters sampled_speed as the uninterrupted run did. (A kill inside a stage is resumed too, but
# the episodes then in progress start afresh: docs/architecture.md, "What a resume restores".)
KILLED_IN_SAMPLED_SPEED = """
import os, signal, sys
from curriculum.config import load_config
from curriculum.runner import Run

def progress(info):
    if info["stage"] == "sampled_speed":
        os.kill(os.getpid(), signal.SIGKILL)

run = Run(load_config(sys.argv[1]), sys.argv[2], progress=progress)
run.create()
run.train()
"""
WALL_CLOCK = {"elapsed_s", "time_s", "collect_s", "learn_s"}


def without_wall_clock(data):
    """A run's JSON less its wall-clock fields: what a resumed run must repeat exactly."""
    if isinstance(data, dict):
        return {k: without_wall_clock(v) for k, v in data.items() if k not in WALL_CLOCK}
    if isinstance(data, list):
        return [without_wall_clock(v) for v in data]
    return data


def final_metrics(run_dir: Path) -> dict[str, object]:
    """state.json and every eval/<stage>.json, without wall-clock fields."""
    files = [run_dir / "state.json", *sorted((run_dir / "eval").glob("*.json"))]
    return {f.name: without_wall_clock(json.loads(f.read_text())) for f in files}


def test_sigkill_then_resume(tmp_path):
    run_dir = tmp_path / "killed"
    killed = subprocess.run(
        [sys.executable, "-c", KILLED_IN_SAMPLED_SPEED, str(SMOKE), str(run_dir)],
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    latest = run_dir / "checkpoints" / "latest.pt"
    saved = load_checkpoint(latest)  # the last complete checkpoint loads
    assert (saved["stage_name"], saved["stage_entered"]) == ("sampled_speed", False)
    assert main(["resume", str(run_dir)]) == 0
    state = json.loads((run_dir / "state.json").read_text())
    assert state["status"] == "finished"
    assert len(state["completed_stages"]) == 4
    assert not list((run_dir / "checkpoints").glob(".*.tmp"))
    # and it ends as the run that was never killed: every metric, every evaluation.
    whole = tmp_path / "whole"
    assert main(["run", str(SMOKE), "--run-dir", str(whole)]) == 0
    resumed, uninterrupted = final_metrics(run_dir), final_metrics(whole)
    assert len(resumed) == 5 and resumed.keys() == uninterrupted.keys()
    for name in resumed:
        assert resumed[name] == uninterrupted[name], name


def test_taking_a_run_dir_removes_what_a_killed_checkpoint_write_left(tmp_path):
    # What a SIGKILL inside _atomic_write leaves; whoever takes the run dir's lock next (here
    # `curriculum resume`) deletes it.
    run_dir = tmp_path / "run"
    crashed_run(load_config(SMOKE), run_dir, crash_in("fixed_speed"))
    left = [run_dir / "checkpoints" / ".latest.pt.x1y2.tmp", run_dir / ".state.json.a.tmp"]
    for path in left:
        path.write_bytes(b"half a checkpoint")
    kept = run_dir / "eval" / "notes.tmp"  # not a temporary file of ours: left alone
    kept.parent.mkdir(exist_ok=True)
    kept.write_text("mine")
    assert main(["resume", str(run_dir)]) == 0
    assert not any(path.exists() for path in left) and kept.exists()
    assert load_checkpoint(run_dir / "checkpoints" / "latest.pt")["status"] == "finished"


def test_taking_a_run_dir_keeps_a_live_writers_temporary_file(tmp_path, monkeypatch):
    # `curriculum eval RUN --json RUN/x.json` and the report's caches write into a run dir
    # without its lock; a run that takes the lock meanwhile must not delete their file.
    from curriculum import checkpoint
    from curriculum.run_dir import run_lock

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    dead, live = int(gone.stdout), os.getpid()
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    killed = run_dir / f".latest.pt.{dead}.k3j2.tmp"
    writing = run_dir / "eval" / f".final_test.json.{live}.q9w8.tmp"
    writing.parent.mkdir()
    for path in (killed, writing):
        path.write_text("half")
    with run_lock(run_dir):
        assert writing.exists() and not killed.exists()
    # and what _atomic_write names its files, which the writer itself renames away
    seen = []
    monkeypatch.setattr(checkpoint.os, "replace", lambda a, b: seen.append(Path(a).name))
    checkpoint.write_json(run_dir / "x.json", {})
    assert seen[0].startswith(f".x.json.{live}.") and checkpoint._writer_alive(seen[0])
    for name in seen:
        (run_dir / name).unlink()


def test_resume_refuses_a_changed_config(tmp_path, capsys):
    run_dir = tmp_path / "run"
    crashed_run(load_config(SMOKE), run_dir, crash_in("fixed_speed"))
    changed = tmp_path / "changed.yaml"
    changed.write_text(SMOKE.read_text().replace("batch_size: 64", "batch_size: 32"))
    assert main(["resume", str(run_dir), "--config", str(changed)]) == 2
    err = capsys.readouterr().err
    assert "agent.batch_size: saved 64 -> given 32" in err and "--force" in err
    assert main(["run", str(SMOKE), "--run-dir", str(run_dir), "--resume"]) == 0


@pytest.fixture
def smoke_stage_checkpoint(tmp_path):
    """checkpoints/fixed_speed.pt of a smoke run stopped in sampled_speed's first iteration."""
    source = tmp_path / "source"
    crashed_run(load_config(SMOKE), source, crash_in_first_iteration("sampled_speed"))
    return source / "checkpoints" / "fixed_speed.pt"


def test_from_stage_with_init(tmp_path, smoke_stage_checkpoint):
    init = smoke_stage_checkpoint
    target = tmp_path / "target"
    args = [
        "run",
        str(SMOKE),
        "--run-dir",
        str(target),
        "--from-stage",
        "full_acceleration",
        "--init",
        str(init),
    ]
    assert main(args) == 0
    state = json.loads((target / "state.json").read_text())
    assert [c["stage"] for c in state["completed_stages"]] == ["full_acceleration"]
    # The loaded policy drives from the first step, without smoke.yaml's 300 uniform-random
    # warm-up steps (tests/test_trainer.py), also after a resume.
    resumed = Run.from_checkpoint(target / "checkpoints" / "latest.pt")
    assert resumed.trainer.skip_warmup
    assert not Run.from_checkpoint(init).trainer.skip_warmup
    # masked_acceleration's n_step is in force from that stage on, also when the run starts
    # later.
    assert resumed.trainer.n_step == load_config(SMOKE).stages[2].learner.n_step == 3
    assert (
        main(
            [
                "run",
                str(SMOKE),
                "--run-dir",
                str(tmp_path / "t2"),
                "--from-stage",
                "nope",
                "--init",
                str(init),
            ]
        )
        == 2
    )
    assert not (tmp_path / "t2").exists()


def test_a_stage_started_from_the_previous_stage_repeats_the_whole_run(tmp_path):
    # What makes a one-stage ablation exact: `--from-stage S --init <run>/checkpoints/<stage
    # before S>.pt` trains S as the whole run did (docs/experiments.md uses it for the last
    # stage's probes). The masked stage hands over its best evaluation, as in full.yaml, so the
    # checkpoint holds those weights with the run's own random streams.
    data = read_yaml(SMOKE)
    data["stages"][2]["hand_over"] = {"weights": "best"}
    config = tmp_path / "smoke_best.yaml"
    config.write_text(yaml.safe_dump(data))
    whole, part = tmp_path / "whole", tmp_path / "part"
    assert main(["run", str(config), "--run-dir", str(whole)]) == 0
    init = whole / "checkpoints" / "masked_acceleration.pt"
    args = ["--from-stage", "full_acceleration", "--init", str(init)]
    assert main(["run", str(config), "--run-dir", str(part), *args]) == 0

    def last_stage(run_dir: Path) -> tuple[list[dict], dict]:
        history = json.loads((run_dir / "state.json").read_text())["history"]
        final = load_checkpoint(run_dir / "checkpoints" / "full_acceleration.pt")["agent"]
        return [h["metrics"] for h in history], final

    (history_w, agent_w), (history_p, agent_p) = last_stage(whole), last_stage(part)
    assert len(history_w) >= 2 and history_p == [
        {**m, "env_steps": p["env_steps"]} for m, p in zip(history_w, history_p, strict=True)
    ]
    # The agent's whole state, tensor by tensor: networks, targets, optimiser moments, RNGs.
    tensors_w, tensors_p = state_tensors(agent_w), state_tensors(agent_p)
    assert tensors_w.keys() == tensors_p.keys()
    for network in TD3._MODULES:  # every network and its target
        assert {f"{network}.{k}" for k in agent_w[network]} <= tensors_w.keys()
    assert "actor_optim.state.0.exp_avg" in tensors_w  # moments, not only the weights
    assert [k for k in tensors_w if not torch.equal(tensors_w[k], tensors_p[k])] == []


def state_tensors(state, prefix: str = "") -> dict[str, torch.Tensor]:
    """Every tensor in a nested state dict (dicts, lists, tuples), by its dotted path."""
    items = state.items() if isinstance(state, dict) else enumerate(state)
    found = {}
    for key, value in items:
        if isinstance(value, torch.Tensor):
            found[f"{prefix}{key}"] = value
        elif isinstance(value, dict | list | tuple):
            found |= state_tensors(value, f"{prefix}{key}.")
    return found


def test_from_stage_into_a_cleared_stage_takes_another_buffer_size(
    tmp_path, capsys, smoke_stage_checkpoint
):
    init = smoke_stage_checkpoint
    bigger = tmp_path / "bigger.yaml"
    bigger.write_text(SMOKE.read_text().replace("buffer_size: 2000", "buffer_size: 3000"))
    assert bigger.read_text() != SMOKE.read_text()

    def start(stage: str, run_dir: str) -> int:
        args = ["run", str(bigger), "--run-dir", str(tmp_path / run_dir), "--from-stage", stage]
        return main([*args, "--init", str(init)])

    # masked_acceleration clears its replay on entry: the saved 2000-slot buffer is not read.
    assert start("masked_acceleration", "cleared") == 0
    resumed = Run.from_checkpoint(tmp_path / "cleared" / "checkpoints" / "latest.pt")
    assert resumed.buffer.capacity == 3000
    # sampled_speed relabels what it is given, so the saved buffer must fit.
    assert start("sampled_speed", "relabelled") == 2
    assert "replay buffer shape mismatch" in capsys.readouterr().err


def test_validate_good_and_broken(tmp_path, capsys):
    assert main(["validate", str(SMOKE)]) == 0
    broken = tmp_path / "broken.yaml"
    broken.write_text(SMOKE.read_text().replace("kind: masked_acceleration", "kind: masked"))
    assert main(["validate", str(broken)]) == 2
    assert "stages[2](masked_acceleration).kind" in capsys.readouterr().err
    clash = tmp_path / "clash.yaml"
    clash.write_text(
        SMOKE.read_text().replace(
            "task: {stall_penalty: 0}", "task: {stall_penalty: 0, lookahead: [5]}"
        )
    )
    assert main(["validate", str(clash)]) == 2
    assert "the run's layout fixes" in capsys.readouterr().err


def test_ctrl_c_writes_a_checkpoint_and_resumes(tmp_path):
    run_dir = tmp_path / "run"
    calls = []

    def interrupt(info):
        calls.append(info["env_steps"])
        if len(calls) == 3:
            raise KeyboardInterrupt

    run = Run(load_config(SMOKE), run_dir, progress=interrupt)
    run.create()
    with pytest.raises(KeyboardInterrupt):
        run.train()
    saved = load_checkpoint(run_dir / "checkpoints" / "latest.pt")
    assert saved["status"] == "interrupted"
    assert saved["trainer"]["env_steps"] == calls[-1]  # written at the moment of the Ctrl-C
    assert json.loads((run_dir / "state.json").read_text())["status"] == "interrupted"
    assert main(["resume", str(run_dir)]) == 0
    assert json.loads((run_dir / "state.json").read_text())["status"] == "finished"


def test_sigterm_inside_a_replay_write_stops_at_the_next_safe_point(tmp_path, monkeypatch):
    # Sent after a write linked its rows but before it counted them: raised there, the
    # checkpoint would hold links past the buffer's end, and the run could not resume.
    run = Run(load_config(SMOKE), tmp_path / "run")
    link, calls = run.buffer._link, []

    def link_then_sigterm(*args):
        link(*args)
        calls.append(1)
        if len(calls) == 150:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(run.buffer, "_link", link_then_sigterm)
    run.create()
    with pytest.raises(KeyboardInterrupt):
        run.train()
    saved = load_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")
    assert saved["status"] == "interrupted"
    assert saved["buffer"]["size"] == saved["trainer"]["env_steps"] > 150  # every row counted
    resumed = Run.from_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")
    assert len(resumed.buffer) == saved["buffer"]["size"]
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler was put back


def test_hand_over_best_carries_the_best_evaluations_weights(tmp_path, monkeypatch):
    import curriculum.selection as selection

    # Rank evaluations so the stage's first one is its best, whatever the policy does.
    monkeypatch.setattr(selection, "selection_score", lambda m, stage: [-float(m["stage_steps"])])
    config = load_config(SMOKE)
    first = config.stages[0]
    best = first.hand_over.model_copy(update={"weights": "best"})
    stages = [first.model_copy(update={"hand_over": best}), config.stages[1]]
    config = config.model_copy(update={"stages": stages})
    run = Run(config, tmp_path / "run")
    last = {}
    end_stage = run._end_stage

    streams = {}

    def spy(decision):
        last.setdefault(run.stage.name, copy.deepcopy(run.agent.actor.state_dict()))
        before = run.agent.act_generator.get_state().clone()
        end_stage(decision)
        streams.setdefault(
            run.completed[-1]["stage"], (before, run.agent.act_generator.get_state())
        )

    monkeypatch.setattr(run, "_end_stage", spy)
    run.create()
    run.train()
    ckpt = tmp_path / "run" / "checkpoints"
    handed = load_checkpoint(ckpt / "fixed_speed.pt")
    best = load_checkpoint(ckpt / "fixed_speed.best.pt")
    for key, value in best["agent"]["actor"].items():
        assert torch.equal(handed["agent"]["actor"][key], value)
    report = json.loads((tmp_path / "run" / "eval" / "fixed_speed.json").read_text())
    assert report["stage_steps"] == best["last_eval"]["stage_steps"]
    assert report["handed_over"] == f"best evaluation, stage step {report['stage_steps']:,}"
    assert run.completed[0]["handed_over"] == report["handed_over"]
    # The hand-over takes the best evaluation's weights, not its random streams: the next
    # stage's exploration noise goes on from where the run was.
    before, after = streams["fixed_speed"]
    assert torch.equal(before, after)
    assert not torch.equal(after, best["agent"]["act_generator"])
    # The stage trained on after its first evaluation, so its last weights were other ones.
    assert run.completed[0]["stage_steps"] > report["stage_steps"]
    assert not torch.equal(last["fixed_speed"]["0.weight"], best["agent"]["actor"]["0.weight"])
    # ... and those last weights are kept for probing how the stage ended.
    trained = load_checkpoint(ckpt / "fixed_speed.last.pt")["agent"]["actor"]
    assert all(torch.equal(trained[k], v) for k, v in last["fixed_speed"].items())


def test_latest_checkpoint_knows_the_best_evaluation_it_was_saved_at(tmp_path):
    # Found by the SIGKILL drill: latest.pt was saved before best_score was updated, so a
    # run resumed from it took its next (worse) evaluation for the stage's best.
    from curriculum.scheduler import selection_score

    def crash_after_first_eval(info):
        if info["last_eval"] is not None:
            raise Crash

    run = crashed_run(load_config(SMOKE), tmp_path / "run", crash_after_first_eval)
    latest = load_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")
    best = load_checkpoint(tmp_path / "run" / "checkpoints" / "fixed_speed.best.pt")
    first = run.config.stages[0]
    assert latest["best_score"] == selection_score(latest["last_eval"], first)
    assert best["last_eval"] == latest["last_eval"]
    resumed = Run.from_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")
    assert resumed.selection.best_score == selection_score(latest["last_eval"], first)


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


def speed_command_smoke(tmp_path) -> Path:
    """The smoke config with its last stage's gas and brake as speed commands."""
    text = (
        SMOKE.read_text()
        .replace(
            SMOKE_BC,
            "    bc: {alpha: 2.5, reference: speed_controller, actions: steer}\n"
            "    speed_command: {rate: 3, leak: 0.1, speed_range: [30, 90]}\n",
        )
        .replace(
            "    learner: {reward_offset: 20}\n",
            "    learner:\n      reward_offset: 20\n"
            "      exploration_noise_scale: [1, 3, 3]\n"
            "      exploration_noise_correlation: [0, 0.98, 0.98]\n"
            "      actor_preactivation: 0.001\n",
        )
    )
    path = tmp_path / "command.yaml"
    path.write_text(text)
    return path


def test_a_speed_command_stage_starts_from_the_steady_command(tmp_path, monkeypatch):
    from tasks.action_mask import SpeedCommandWrapper

    config = load_config(speed_command_smoke(tmp_path))
    run = Run(config, tmp_path / "run", progress=crash_in_first_iteration("full_acceleration"))
    fits = []
    imitate = run.agent.imitate

    def fit_spy(obs, action, dims, *args):
        fits.append((run.buffer.stored().action.clone(), action.clone(), np.asarray(dims)))
        return imitate(obs, action, dims, *args)

    monkeypatch.setattr(run.agent, "imitate", fit_spy)
    run.create()
    with pytest.raises(Crash):
        run.train()
    ((stored, target, dims),) = fits
    # The masked stage's pedal positions were rewritten as the steady command (the one that
    # keeps the speed), and the warm start fitted gas and brake to it; the steering stayed.
    assert (stored[:, 1:] == 0.5).all() and (target[:, 1:] == 0.5).all()
    assert torch.equal(target[:, 0], stored[:, 0]) and dims.tolist() == [False, True, True]
    assert run.agent.bc_mask == (True, False, False)  # TD3+BC pulls the steering only
    assert run.agent.noise_scale == (1.0, 3.0, 3.0)  # the commands explore more widely
    assert run.agent.noise_correlation == (0.0, 0.98, 0.98)  # and for longer stretches
    assert run.agent.actor_preactivation == 0.001  # the stage's, the agent's being 0
    env = stage_env_fn(config.stages[3], config.layout)()
    while not isinstance(env, SpeedCommandWrapper):
        env = env.env  # the stage's env (training and evaluation) drives through it
    assert env.rate == 3.0 and (env.low, env.high) == (30.0, 90.0)
    # The classical controllers drive the same stage on their own pedals.
    from curriculum.evaluate import classical_driver

    _, env_fn, _ = classical_driver(config.stages[3], config.layout, "constant_speed")
    env = env_fn()
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(3))
    assert info["applied_action"][1] > 0  # the speed controller's gas, not a command


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ((", actions: steer}", "}"), None),
        (("bc: {alpha: 2.5, reference: speed_controller, ", "bc: {"), r"bc\.alpha: required"),
        (
            ("{stall_penalty: 0}\n", "{stall_penalty: 0, speed_change_prob: 0.01}\n"),
            "speed_change_prob: 0",
        ),
        (("speed_range: [30, 90]", "speed_range: [90, 30]"), "low < high"),
    ],
)
def test_speed_command_config_is_checked(tmp_path, change, message):
    path = speed_command_smoke(tmp_path)
    text = path.read_text()
    assert change[0] in text
    path.write_text(text.replace(*change))
    if message is None:
        assert load_config(path).stages[3].bc.actions == "learned"
        return
    with pytest.raises(ConfigError, match=message):
        load_config(path)


def test_speed_command_only_on_a_full_acceleration_stage():
    with pytest.raises(ValueError, match="speed_command is how the agent drives"):
        stage(kind="masked_acceleration", speed_command={"rate": 3})
    with pytest.raises(ValueError, match=r"bc\.alpha\s+Field required"):
        stage(kind="full_acceleration", bc={"actions": "steer"})
    with pytest.raises(ValueError, match="one multiple per action"):
        stage(kind="full_acceleration", learner={"exploration_noise_scale": [1, 3]})
    with pytest.raises(ValueError, match="one correlation in \\[0, 1\\) per action"):
        stage(kind="full_acceleration", learner={"exploration_noise_correlation": [0, 1, 1]})


def test_a_config_written_before_issue_45_loads_unless_a_removed_option_was_on():
    """Resolved configs from before (run directories, checkpoints) name the removed options
    at their off values: they load as the same config; one set otherwise is refused."""
    data = load_config(SMOKE).model_dump(mode="json")
    old = copy.deepcopy(data)
    old["agent"].update(actor_smoothness=0.0, actor_smoothness_std=0.05)
    old["agent"]["actor_preactivation_margin"] = 0.0
    for stage in old["stages"]:
        stage.update(actor_preactivation_margin=None, rank_by="avg_reward_per_step")
        stage.update(bc_alpha_final=None, constraint=None, demonstration=None)
    old["stages"][-1]["speed_command"] = {"tie_pedals": False}
    data["stages"][-1]["speed_command"] = {}
    assert parse_config(old) == parse_config(data)
    old["stages"][1]["rank_by"] = "avg_cte"
    old["stages"][-1]["speed_command"]["tie_pedals"] = True
    with pytest.raises(ConfigError, match="removed in issue 45") as refused:
        parse_config(old)
    assert "stages[1].rank_by ('avg_cte')" in str(refused.value)
    assert "stages[3].speed_command.tie_pedals (True)" in str(refused.value)


@pytest.mark.parametrize("key", ["exploration_noise_scale", "exploration_noise_correlation"])
def test_per_action_exploration_must_fit_the_agents_actions(tmp_path, key):
    # A steering-only agent (no layout: one action) given values for [steer, gas, brake].
    text = (
        "name: t\nagent: {batch_size: 16, buffer_size: 200, warmup_steps: 20}\n"
        "eval: {every_steps: 100, episodes: 1}\nstages:\n"
        "  - {name: fixed_speed, kind: fixed_speed, max_steps: 100, "
        f"learner: {{{key}: [0, 0.5, 0.5]}}}}\n"
    )
    path = tmp_path / "t.yaml"
    path.write_text(text)
    run = Run(load_config(path), tmp_path / "run")
    run.create()
    with pytest.raises(ValueError, match=f"{key} has 3 values for the agent's 1 actions"):
        run.train()


def test_a_stage_is_evaluated_under_its_eval_task(tmp_path, monkeypatch, smoke):
    import curriculum.runner as runner

    config = smoke.config(1, max_steps=300, eval_task={"speed": 30})
    assert config.stages[0].task_config().speed == 50  # trained as before
    evaluated = []
    evaluate = runner.evaluate_agent

    def spy(agent, stage, *args, **kwargs):
        evaluated.append(stage.task_config().speed)
        return evaluate(agent, stage, *args, **kwargs)

    monkeypatch.setattr(runner, "evaluate_agent", spy)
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


@pytest.mark.parametrize(
    "eval_task, message",
    [
        ({"sped": 30}, r"eval_task: sped: .*unknown key"),
        ({"speed": -1}, r"eval_task: speed: Input should be greater than 0"),
        ({"speed_mode": "fixed"}, r"eval_task: speed_mode is set by the stage's kind"),
    ],
)
def test_a_bad_eval_task_is_named(eval_task, message):
    data = read_yaml(SMOKE)
    data["stages"][0]["eval_task"] = eval_task
    with pytest.raises(ConfigError, match=message):
        parse_config(data)


def test_a_task_may_not_set_the_speed_mode_its_kind_sets():
    data = read_yaml(SMOKE)
    data["stages"][0]["task"] = {"speed_mode": "fixed"}
    with pytest.raises(ConfigError, match=r"task: speed_mode is set by the stage's kind"):
        parse_config(data)


def test_a_bad_eval_task_is_named_beside_a_bad_task():
    # Both errors at once: eval_task's keys are checked alone while the task is invalid.
    data = read_yaml(SMOKE)
    data["stages"][0]["task"] = {"sped": 30}
    data["stages"][0]["eval_task"] = {"speed_mode": "fixed"}
    with pytest.raises(ConfigError) as error:
        parse_config(data)
    assert "task: sped" in str(error.value)
    assert "eval_task: speed_mode is set by the stage's kind" in str(error.value)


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


def test_learner_settings_are_in_force_from_the_stage_that_sets_them():
    data = read_yaml(SMOKE)
    data["agent"].update(lr_final_fraction=0.5, actor_preactivation=0.01)
    data["stages"][1]["learner"] = {"tau": 0.004, "exploration_noise_scale": [1, 2, 2]}
    data["stages"][3]["learner"] = {"reward_offset": 20, "tau": 0.002, "lr_final_fraction": 1}
    config = parse_config(data)
    first, second, masked, last = (config.learner_settings(i) for i in range(4))
    # The agent's own, but for exploration noise and tau: those are its schedule's.
    assert (first.lr_final_fraction, first.actor_preactivation, first.n_step) == (0.5, 0.01, 1)
    assert (first.exploration_noise, first.tau, first.exploration_noise_scale) == (None,) * 3
    assert (second.tau, second.exploration_noise_scale, second.n_step) == (0.004, (1, 2, 2), 1)
    assert (masked.tau, masked.exploration_noise_scale, masked.n_step) == (0.004, (1, 2, 2), 3)
    assert (last.tau, last.n_step, last.reward_offset, last.lr_final_fraction) == (0.002, 3, 20, 1)
    assert last.exploration_noise is None and last.actor_preactivation == 0.01


def test_a_config_written_before_the_stage_blocks_loads_and_a_hand_written_one_is_told_where():
    """A resolved config from before the blocks (a run directory's config.yaml) names every
    flat key: it loads as the same config. A hand-written flat key is refused with its place
    now."""
    new = load_config(SMOKE)
    old = new.model_dump(mode="json")
    for stage in old["stages"]:
        bc = stage.pop("bc") or {"alpha": None, "reference": "stored", "actions": "learned"}
        blocks = {block: stage.pop(block) for block in ("entry", "hand_over", "learner")}
        stage["hand_over"] = blocks["hand_over"].pop("weights")
        blocks["bc"] = bc
        for old_key, place in MOVED_STAGE_KEYS.items():
            block, key = place.split(".")
            stage[old_key] = blocks[block][key]
    assert parse_config(old) == new
    data = read_yaml(SMOKE)
    data["stages"][3].update(bc_alpha=2.5, hand_over="best")
    with pytest.raises(ConfigError) as error:
        parse_config(data)
    assert "stages[3](full_acceleration).bc_alpha: unknown key; it is bc.alpha now" in str(
        error.value
    )
    assert "write hand_over: {weights: best}" in str(error.value)
