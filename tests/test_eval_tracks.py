"""The evaluation tracks that choose a run's weights never reach the held-out test tracks its
final figures are reported on (issue 46, case 6)."""

from __future__ import annotations

import pytest
import yaml

from curriculum.cli import main
from curriculum.config import ConfigError, parse_config
from curriculum.evaluate import TEST_SEED
from tasks.evaluation import EVAL_SEED_BASE


def one_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, text
    assert "Traceback" not in text
    return lines[0]


def test_evaluation_tracks_reaching_the_test_tracks_are_refused(tmp_path, capsys, smoke):
    data = smoke.data(1, max_steps=300)
    data["eval"].update(seed=TEST_SEED - 5, episodes=10)
    path = tmp_path / "reach.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["run", str(path), "--run-dir", str(tmp_path / "run")]) == 2
    line = " ".join(one_line(capsys.readouterr().err).split())
    assert "eval.seed" in line and f"from {EVAL_SEED_BASE} to {TEST_SEED - 10}" in line
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_confirmation_tracks_count_among_the_evaluation_tracks(smoke):
    data = smoke.data()
    data["stages"][3]["hand_over"] = {"weights": "best", "confirm_episodes": 10}
    data["eval"].update(seed=TEST_SEED - 11, episodes=2)  # 2 tracks fit, 2 + 10 reach it
    with pytest.raises(ConfigError) as refused:
        parse_config(data)
    assert f"eval.seed {TEST_SEED - 11}" in str(refused.value)
    assert "hand_over.confirm_episodes 10" in str(refused.value)
    assert f"to {TEST_SEED - 12}" in str(refused.value)
    data["eval"]["seed"] = TEST_SEED - 12
    assert parse_config(data).eval.seed == TEST_SEED - 12  # the last track, 12 before the test


def test_evaluation_tracks_past_the_test_tracks_are_refused_too(smoke):
    data = smoke.data()
    data["eval"]["seed"] = TEST_SEED + 1000  # where `curriculum eval --seed` reports
    with pytest.raises(ConfigError, match="eval.seed"):
        parse_config(data)
