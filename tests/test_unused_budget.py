"""StageConfig.takes_unused_budget: a stage that takes what the stages before it left of their
budgets, so the run takes the sum of them, through a crash and a resume."""

from __future__ import annotations

import json
import re

from run_helpers import crash_in, crashed_run

from curriculum.config import parse_config
from curriculum.experiments.ablation import stage_summary
from curriculum.runner import Run

PROMOTE = [{"metric": "avg_reward_per_step", "op": ">=", "value": -100000}]


def _config(smoke, takes: bool):
    data = smoke.data(2)
    first, second = data["stages"]
    # Ends on its criteria at its first evaluation, leaving most of its 1,500 steps unused.
    first.update(max_steps=1500, criteria=PROMOTE)
    second.update(max_steps=300, min_steps=300, criteria=[], takes_unused_budget=takes)
    return parse_config(data, str(smoke.path))


def test_with_extra_budget_grows_min_steps_only_where_it_was_the_whole_budget(smoke):
    config = _config(smoke, True)
    whole = config.stages[1].with_extra_budget(700)
    assert (whole.max_steps, whole.min_steps) == (1000, 1000)
    part = config.stages[1].model_copy(update={"min_steps": 100}).with_extra_budget(700)
    assert (part.max_steps, part.min_steps) == (1000, 100)
    assert config.stages[1].with_extra_budget(0) is config.stages[1]
    # The report's and the sweep's list of stages says so.
    assert stage_summary(config)[1] == "sampled_speed (300 steps + unused)"


def test_a_stage_takes_the_budget_left_unused_before_it_through_a_resume(tmp_path, smoke):
    run_dir = tmp_path / "run"
    # Dies in the second stage after its first evaluation; the resume must see the same budget.
    crashed_run(_config(smoke, True), run_dir, crash_in("sampled_speed"))
    state = json.loads((run_dir / "state.json").read_text())
    first = state["completed_stages"][0]
    assert first["action"] == "promote" and first["stage_steps"] < 1500
    budget = 300 + 1500 - first["stage_steps"]
    assert state["stage"] == "sampled_speed" and state["stage_budget"] == budget

    resumed = Run.from_checkpoint(run_dir / "checkpoints" / "latest.pt")
    assert resumed.stage.max_steps == resumed.scheduler.stage.max_steps == budget
    assert resumed.train() == "finished"
    second = json.loads((run_dir / "state.json").read_text())["completed_stages"][1]
    assert re.match(rf"budget of {budget} steps used", second["reason"]), second["reason"]
    assert second["stage_steps"] >= budget
    total = first["stage_steps"] + second["stage_steps"]
    assert total >= 1500 + 300

    # Without the option the same stage keeps its own 300 steps.
    plain = Run(_config(smoke, False), tmp_path / "plain")
    plain.create()
    assert plain.train() == "finished"
    stages = json.loads((tmp_path / "plain" / "state.json").read_text())["completed_stages"]
    assert stages[1]["reason"].startswith("budget of 300 steps used")
