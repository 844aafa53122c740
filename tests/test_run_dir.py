"""The run directory's files (curriculum/run_dir.py), the checkpoint format
(curriculum/checkpoint.py) and the stop signals both kinds of run share (curriculum/stop.py)."""

import json
import os
import signal
import threading

import pytest
import torch

from curriculum.checkpoint import FORMAT, load_checkpoint, save_checkpoint
from curriculum.config import StageConfig
from curriculum.run_dir import RunDir, describe_progress
from curriculum.stop import ForcedStop, StopSignals


def test_a_checkpoint_of_another_format_is_refused_saying_which(tmp_path):
    old = tmp_path / "old.pt"
    torch.save({"format": 1, "agent": {}}, old)
    with pytest.raises(ValueError, match="format 1 by an older version.*train the run again"):
        load_checkpoint(old)
    foreign = tmp_path / "foreign.pt"
    torch.save({"agent": {}}, foreign)
    with pytest.raises(ValueError, match="not a checkpoint of this project"):
        load_checkpoint(foreign)
    ours = tmp_path / "ours.pt"
    save_checkpoint(ours, {"agent": {}})
    assert load_checkpoint(ours) == {"format": FORMAT, "agent": {}}


def test_state_json_keeps_the_last_evaluation_without_its_episodes(tmp_path):
    paths = RunDir(tmp_path / "run")
    last_eval = {"avg_cte": 0.5, "per_episode": [{"cte": 0.5}]}
    progress = describe_progress(
        StageConfig(name="s", kind="fixed_speed", max_steps=1000),
        0,
        1,
        stage_steps=10,
        env_steps=10,
        episodes=1,
        gradient_steps=5,
        recent_return=None,
        last_eval=last_eval,
        elapsed=1.0,
    )
    paths.write_state(progress, "running", "tiny", [], [], algo="sb3_td3")
    state = json.loads(paths.state.read_text())
    assert state["last_eval"] == {"avg_cte": 0.5} and "per_episode" in last_eval
    assert state["algo"] == "sb3_td3" and state["status"] == "running" and "error" not in state
    assert "time_s" not in state  # a peer's: only the curriculum's runs time their parts


def test_a_first_stop_signal_waits_for_a_safe_point_and_a_second_stops_at_once():
    before = signal.getsignal(signal.SIGTERM)
    with StopSignals() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.requested
        with pytest.raises(KeyboardInterrupt):
            stop.check()
        with pytest.raises(ForcedStop):
            os.kill(os.getpid(), signal.SIGTERM)  # the handler runs as kill returns
    assert signal.getsignal(signal.SIGTERM) is before


def test_stop_signals_outside_the_main_thread_install_no_handler():
    # Python allows signal handlers in the main thread only; a Ray task may run elsewhere.
    seen = []

    def work():
        with StopSignals() as stop:
            seen.append((stop.requested, signal.getsignal(signal.SIGTERM)))

    before = signal.getsignal(signal.SIGTERM)
    thread = threading.Thread(target=work)
    thread.start()
    thread.join()
    assert seen == [(False, before)]
