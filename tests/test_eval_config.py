"""`curriculum eval RUN` evaluates on the config its checkpoint stored, not the editable
config.yaml, says so in one line where they differ, and works without config.yaml (issue 46,
case 4)."""

from __future__ import annotations

import json

import pytest
import yaml

from curriculum.cli import main


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory, smoke):
    root = tmp_path_factory.mktemp("eval_config")
    config = smoke.write(root / "one_stage.yaml", 1, max_steps=300)
    run_dir = root / "run"
    assert main(["run", str(config), "--run-dir", str(run_dir)]) == 0
    return run_dir


def evaluated(run_dir, out, capsys) -> tuple[dict, str]:
    capsys.readouterr()
    assert main(["eval", str(run_dir), "--episodes", "2", "--json", str(out)]) == 0
    said = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning")]
    metrics = json.loads(out.read_text())
    return {k: metrics[k] for k in ("avg_cte", "avg_reward", "per_episode")}, "\n".join(said)


def test_eval_takes_the_checkpoints_config_and_warns_of_an_edited_one(
    finished_run, tmp_path, capsys
):
    before, warned = evaluated(finished_run, tmp_path / "before.json", capsys)
    assert warned == ""
    saved = (finished_run / "config.yaml").read_text()
    edited = yaml.safe_load(saved)
    edited["stages"][0]["eval_task"] = {"speed": 80}  # another task than the stage trained on
    (finished_run / "config.yaml").write_text(yaml.safe_dump(edited, sort_keys=False))
    try:
        after, warned = evaluated(finished_run, tmp_path / "after.json", capsys)
    finally:
        (finished_run / "config.yaml").write_text(saved)
    assert after == before
    assert len(warned.splitlines()) == 1, warned
    assert "config.yaml" in warned and "stages[0].eval_task" in warned
    assert "the checkpoint's" in warned


def test_eval_works_without_config_yaml(finished_run, tmp_path, capsys):
    before, _ = evaluated(finished_run, tmp_path / "before.json", capsys)
    saved = (finished_run / "config.yaml").read_text()
    (finished_run / "config.yaml").unlink()
    try:
        after, warned = evaluated(finished_run, tmp_path / "after.json", capsys)
        assert main(["eval", str(finished_run), "--episodes", "1", "--best"]) == 0
    finally:
        (finished_run / "config.yaml").write_text(saved)
    assert after == before and warned == ""
