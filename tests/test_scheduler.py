"""Promotion: criteria, patience, min_steps, the budget, and which evaluation is best."""

from __future__ import annotations

import pytest
from run_helpers import make_stage

from curriculum.scheduler import StageScheduler


def feed(scheduler, values, step=100):
    out = []
    for k, v in enumerate(values):
        out.append(scheduler.observe({"avg_cte": v}, stage_steps=(k + 1) * step))
    return out


def test_promotes_after_patience_consecutive_passes():
    decisions = feed(StageScheduler(make_stage(patience=3)), [0.4, 0.4, 0.9, 0.4, 0.4, 0.4])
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

    s = make_stage(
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
    no_criteria = make_stage(criteria=[])  # the ordering before criteria counted
    assert selection_score({"off_road_episodes": 0, "avg_reward_per_step": 9.0}, no_criteria) > (
        selection_score({"off_road_episodes": 1, "avg_reward_per_step": 9.9}, no_criteria)
    )


def test_min_steps_holds_promotion_back():
    decisions = feed(StageScheduler(make_stage(min_steps=250)), [0.1, 0.1, 0.1])
    assert [d.action for d in decisions] == ["continue", "continue", "promote"]
    assert "min_steps=250" in decisions[0].reason


@pytest.mark.parametrize("policy", ["stop", "promote"])
def test_budget_exhausted_either_way(policy):
    s = make_stage(max_steps=300, on_budget_exhausted=policy)
    decisions = feed(StageScheduler(s), [0.9, 0.9, 0.9])
    assert [d.action for d in decisions] == ["continue", "continue", policy]
    assert decisions[-1].reason.startswith("budget of 300 steps used; still failing: avg_cte=0.9")


def test_a_lap_time_criterion_fails_while_no_lap_is_completed():
    s = make_stage(criteria=[{"metric": "mean_lap_time_s", "op": "<=", "value": 30.0}])
    scheduler = StageScheduler(s)
    first = scheduler.observe({"mean_lap_time_s": None}, stage_steps=100)
    assert first.action == "continue" and "mean_lap_time_s=none not <= 30" in first.reason
    assert not first.checks[0]["held"]
    assert scheduler.observe({"mean_lap_time_s": 28.5}, stage_steps=200).action == "promote"


def test_no_criteria_runs_the_whole_budget():
    decisions = feed(StageScheduler(make_stage(criteria=[], max_steps=200)), [0.0, 0.0])
    assert [d.action for d in decisions] == ["continue", "promote"]


def test_scheduler_state_round_trip():
    a = StageScheduler(make_stage(patience=2))
    feed(a, [0.1])
    b = StageScheduler(make_stage(patience=2))
    b.load_state_dict(a.state_dict())
    assert feed(b, [0.1], step=200)[0].action == "promote"
