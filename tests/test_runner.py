"""The run loop's evaluation hooks: they see every evaluation, as state.json records it."""

from __future__ import annotations

import json

from curriculum.runner import Run


def test_evaluation_hooks_see_every_evaluation_and_change_nothing(tmp_path, smoke):
    config = smoke.config(2)
    seen = []
    run = Run(config, tmp_path / "hooked")
    run.evaluation_hooks.append(lambda metrics, decision: seen.append((metrics, decision)))
    run.create()
    assert run.train() == "finished"
    plain = Run(config, tmp_path / "plain")
    plain.create()
    assert plain.train() == "finished"

    # One call per evaluation, in order, with the metrics and decision the run kept.
    state = json.loads((tmp_path / "hooked" / "state.json").read_text())
    steps = [m["stage_steps"] for m, _ in seen if m["stage"] == config.stages[-1].name]
    assert steps == [h["stage_steps"] for h in state["history"]]
    assert [d.action for _, d in seen][-1] != "continue"  # the one that ended the run
    assert seen[-1][0]["avg_cte"] == state["last_eval"]["avg_cte"]
    # Watching changes nothing: the same final evaluation as an unhooked run.
    plain_state = json.loads((tmp_path / "plain" / "state.json").read_text())
    assert state["last_eval"]["avg_cte"] == plain_state["last_eval"]["avg_cte"]
