"""The choice of weights: the best evaluation, its confirmation, the moving average, the
hand-over."""

from __future__ import annotations

import copy
import json

import pytest
import torch
from run_helpers import SMOKE, SMOKE_BC, Crash, crash_in, crashed_run, without_wall_clock

from agents.td3 import TD3
from curriculum.checkpoint import load_checkpoint
from curriculum.config import load_config
from curriculum.runner import Run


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
    from curriculum.stage_eval import StageEvaluator

    evaluate_act, evaluate_average = TD3.evaluate_act, StageEvaluator.evaluate_average
    monkeypatch.setattr(
        TD3,
        "evaluate_act",
        lambda self, obs: (
            judged.append(self.actor_average is not None and self.average_judged)
            or evaluate_act(self, obs)
        ),
    )

    def spy(self, stage_steps):
        averages.append(copy.deepcopy(self.run.agent.actor_average.state_dict()))
        return evaluate_average(self, stage_steps)

    monkeypatch.setattr(StageEvaluator, "evaluate_average", spy)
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
    import curriculum.stage_eval as stage_eval

    kept_by_default = stage_eval.DRIVES_KEPT

    def train(name, kept):
        monkeypatch.setattr(stage_eval, "DRIVES_KEPT", kept)
        config = _confirmed_config(tmp_path)
        config.stages = [config.stages[0], config.stages[3]]
        config.stages[0].max_steps = 300
        config.stages[1].entry.freeze_actor_steps = 600
        drives = []
        evaluate = stage_eval.evaluate_agent

        def spy(agent, stage, layout, seeds, *args, **kwargs):
            drives.append((stage.name, tuple(seeds)))
            return evaluate(agent, stage, layout, seeds, *args, **kwargs)

        monkeypatch.setattr(stage_eval, "evaluate_agent", spy)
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
        assert without_wall_clock(state_once[key]) == without_wall_clock(state[key])
    assert all(torch.equal(actor_once[k], actor[k]) for k in actor)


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
