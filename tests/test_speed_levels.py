"""Speed levels: a stage's speeds growing within it on a threshold (StageConfig.speed_levels)."""

from __future__ import annotations

import json

import pytest
from run_helpers import Crash, make_stage

from curriculum.config import ConfigError, parse_config
from curriculum.runner import Run
from curriculum.scheduler import StageScheduler

LEVELS = [[30, 40], [50, 60], [70, 80]]
ALWAYS = [{"metric": "avg_reward_per_step", "op": ">=", "value": -1e9}]
NEVER = [{"metric": "avg_reward_per_step", "op": ">=", "value": 1e9}]


def levelled_stage(**kw):
    base = dict(kind="sampled_speed", speed_levels={"ranges": LEVELS, "advance": ALWAYS})
    base.update(kw)
    return make_stage(**base)


def feed(scheduler, values, step=100):
    return [
        scheduler.observe({"avg_cte": v, "avg_reward_per_step": 9.0}, stage_steps=(k + 1) * step)
        for k, v in enumerate(values)
    ]


def test_levels_advance_and_only_the_last_promotes():
    s = StageScheduler(levelled_stage())
    decisions = []
    for value in [0.1, 0.1, 0.1]:  # the stage's own criterion (avg CTE <= 0.5) holds throughout
        (d,) = feed(s, [value], step=100 * (len(decisions) + 1))
        decisions.append(d)
        if d.level_up:
            s.advance_level()
    assert [(d.action, d.level_up) for d in decisions] == [
        ("continue", True),
        ("continue", True),
        ("promote", False),
    ]
    assert decisions[0].reason.startswith("speed level 1 of 3, speed_range [30, 40]")
    assert [h["speed_level"] for h in s.history] == [0, 1, 2]


def test_a_stage_that_never_advances_ends_on_its_budget_naming_its_level():
    s = StageScheduler(levelled_stage(speed_levels={"ranges": LEVELS, "advance": NEVER}))
    decisions = feed(s, [0.1] * 10)
    assert [d.action for d in decisions] == ["continue"] * 9 + ["promote"]
    assert not any(d.level_up for d in decisions)
    assert "used at speed level 1 of 3" in decisions[-1].reason
    assert "avg_reward_per_step=9 not >= 1e+09" in decisions[-1].reason


def test_the_level_survives_a_state_round_trip():
    a = StageScheduler(levelled_stage())
    feed(a, [0.1])
    a.advance_level()
    b = StageScheduler(levelled_stage())
    b.load_state_dict(a.state_dict())
    assert b.level == 1


def test_a_levelled_stage_is_its_last_level_outside_training():
    stage = levelled_stage()
    assert stage.task_config().speed_range == (70, 80)
    assert stage.at_level(0).task_config().speed_range == (30, 40)
    assert stage.at_level(1).evaluated().task_config().speed_range == (50, 60)
    assert make_stage().at_level(3) == make_stage()  # no levels: the stage itself


@pytest.mark.parametrize(
    "change, message",
    [
        ({"kind": "fixed_speed"}, "sampled_speed or masked_acceleration stage's"),
        ({"task": {"speed_range": [10, 20]}}, "remove task.speed_range"),
        ({"eval_task": {"speed_range": [10, 20]}}, "remove eval_task.speed_range"),
    ],
)
def test_speed_levels_are_refused_where_they_cannot_set_the_speeds(change, message):
    with pytest.raises(ValueError, match=message):
        levelled_stage(**change)


def test_a_config_error_names_the_bad_level():
    data = {
        "name": "x",
        "stages": [
            {
                "name": "s",
                "kind": "sampled_speed",
                "max_steps": 100,
                "speed_levels": {"ranges": [[30, 40], [60, 50]], "advance": ALWAYS},
            }
        ],
    }
    with pytest.raises(ConfigError, match=r"speed_levels.ranges.*level 1"):
        parse_config(data, "levels.yaml")


def two_stage_config():
    """A fixed-speed stage, then a sampled one whose speeds move up a level at every
    evaluation: the level changes are what is tested, not what is learned."""
    stage = {"max_episode_steps": 100, "max_steps": 600}
    return parse_config(
        {
            "name": "levels",
            "layout": {"observe_speed": True, "speed_obs_range": [0, 150]},
            "agent": {"batch_size": 32, "buffer_size": 2000, "warmup_steps": 100},
            "eval": {"every_steps": 150, "episodes": 1},
            "stages": [
                {"name": "fixed", "kind": "fixed_speed", **stage, "max_steps": 150},
                {
                    "name": "levelled",
                    "kind": "sampled_speed",
                    **stage,
                    "speed_levels": {"ranges": LEVELS, "advance": ALWAYS},
                    "criteria": ALWAYS,
                    "hand_over": {"weights": "best"},
                },
            ],
        }
    )


def watch_levels(run):
    """(scheduler level, training envs' speed_range, speeds the envs drew) at each evaluation."""
    seen = []

    def hook(metrics, decision):
        if run.stage.name == "levelled":
            envs = [e.unwrapped for e in run.trainer.envs.envs]
            seen.append(
                (run.scheduler.level, envs[0].config.speed_range, [e.target_speed for e in envs])
            )

    run.evaluation_hooks.append(hook)
    return seen


def test_a_run_trains_each_level_at_its_speeds_then_promotes_from_the_last(tmp_path):
    run = Run(two_stage_config(), tmp_path / "run")
    run.create()
    seen = watch_levels(run)
    assert run.train() == "finished"
    assert [(level, tuple(r)) for level, r, _ in seen] == [
        (0, (30, 40)),
        (1, (50, 60)),
        (2, (70, 80)),
    ]
    for _, (lo, hi), speeds in seen:  # the speeds driven were the level's
        assert all(lo <= v <= hi for v in speeds)
    done = json.loads((tmp_path / "run" / "state.json").read_text())["completed_stages"][-1]
    assert done["stage"] == "levelled" and done["reason"].startswith("all criteria held")
    evaluation = json.loads((tmp_path / "run" / "eval" / "levelled.json").read_text())
    assert evaluation["stage_steps"] > 300  # handed over from the last level, not an easier one


def test_a_resumed_stage_goes_on_at_the_level_it_had_reached(tmp_path):
    def crash_at_second_level(info):
        last = info["last_eval"]
        if last and last["stage"] == "levelled" and run.scheduler.level == 1:
            raise Crash

    run = Run(two_stage_config(), tmp_path / "run", progress=crash_at_second_level)
    run.create()
    with pytest.raises(Crash):
        run.train()
    resumed = Run.from_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")
    assert resumed.scheduler.level == 1
    assert resumed.stage.task["speed_range"] == (50, 60)
    seen = watch_levels(resumed)
    assert resumed.train() == "finished"
    assert [level for level, _, _ in seen] == [1, 2]
    assert seen[0][1] == (50, 60)


def test_validate_shows_the_levels_before_the_criteria(tmp_path, capsys):
    import yaml

    from curriculum.cli import main

    path = tmp_path / "levels.yaml"
    path.write_text(yaml.safe_dump(two_stage_config().model_dump(mode="json")))
    assert main(["validate", str(path)]) == 0
    rows = [line.split("│") for line in capsys.readouterr().out.splitlines() if "│" in line]
    first = next(k for k, row in enumerate(rows) if row[1].strip() == "levelled")
    criteria = " ".join(row[5].strip() for row in rows[first:])  # the cell's wrapped lines
    assert criteria.startswith(
        "speed_range [30, 40] -> [50, 60] -> [70, 80], up a level on avg_reward_per_step"
    )


def test_advance_checks_are_logged_apart_from_the_stages_criteria(tmp_path):
    # Below the last level the checks are the level's advance criteria; on TensorBoard they
    # must not draw on the same curves as the stage's own criteria.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from curriculum.logger import RunLogger

    scheduler = StageScheduler(levelled_stage(criteria=NEVER))
    logger = RunLogger(tmp_path)
    logger.open()
    decision = feed(scheduler, [0.1])[0]
    logger.criteria(decision.checks, 1)
    scheduler.advance_level()
    scheduler.advance_level()
    logger.criteria(feed(scheduler, [0.1])[0].checks, 2)
    logger.close()
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    assert [e.step for e in events.Scalars("advance/avg_reward_per_step/held")] == [1]
    assert [e.step for e in events.Scalars("criteria/avg_reward_per_step/held")] == [2]
