"""Crashes between two writes of one step (issue 46, cases 1, 2 and 10): the crash is injected
right after the first write, the run is resumed from what is on disk, and it must end as the
run that was never interrupted."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import pytest
from run_helpers import WALL_CLOCK, final_metrics

import curriculum.selection as selection
from curriculum import checkpoint
from curriculum.checkpoint import load_checkpoint
from curriculum.cli import main
from curriculum.config import parse_config
from curriculum.run_dir import RunDir
from curriculum.runner import Run

# The mean return of the last training episodes: a resume inside a stage drops the episodes
# in progress (docs/architecture.md, "What a resume restores"), so it can differ there.
DROPPED_EPISODES = {"recent_return"}


class Crash(BaseException):
    """The injected crash (a BaseException, so no handler of the run's takes it)."""


def score(metrics, stage):
    """The stage's evaluations ranked by their distance from stage step 600: fixed_speed's
    second evaluation (of three, at 432, 666 and 900 stage steps) is its best, so a
    `hand_over.weights: best` stage writes its best checkpoint twice and hands over the second."""
    return [-abs(float(metrics["stage_steps"]) - 600.0)]


@pytest.fixture(scope="module")
def ranked():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(selection, "selection_score", score)
        yield


@pytest.fixture(scope="module")
def config(ranked, smoke):
    data = smoke.data(2)
    data["stages"][0].update(max_steps=900, hand_over={"weights": "best"})
    return parse_config(data)


@pytest.fixture(scope="module")
def whole(config, tmp_path_factory) -> Path:
    """The run never interrupted."""
    run_dir = tmp_path_factory.mktemp("whole") / "run"
    run = Run(config, run_dir)
    run.create()
    assert run.train() == "finished"
    return run_dir


def crash_after(monkeypatch, method: str, hit) -> None:
    """Make ``RunDir.<method>`` raise Crash right after the write for which ``hit(path or
    stage name, payload)`` is true."""
    original = getattr(RunDir, method)

    def write(self, where, payload):
        original(self, where, payload)
        if hit(where, payload):
            raise Crash

    monkeypatch.setattr(RunDir, method, write)


def crash_then_resume(config, run_dir: Path, monkeypatch) -> Run:
    run = Run(config, run_dir)
    run.create()
    with pytest.raises(Crash):
        run.train()
    monkeypatch.undo()
    return Run.from_checkpoint(run_dir / "checkpoints" / "latest.pt")


@pytest.mark.parametrize("stage", ["fixed_speed", "sampled_speed"])
@pytest.mark.parametrize("write", ["stage checkpoint", "eval json"])
def test_a_crash_as_a_stage_ends_resumes_to_the_same_run(
    tmp_path, monkeypatch, config, whole, stage, write
):
    # Case 1: the stage's checkpoint (or its eval JSON) is written, latest.pt not yet moved
    # on. The resume must end the stage as it had ended, not train it again.
    if write == "stage checkpoint":
        crash_after(monkeypatch, "save", lambda path, _: path.name == f"{stage}.pt")
    else:
        crash_after(monkeypatch, "write_eval", lambda name, _: name == stage)
    resumed = crash_then_resume(config, tmp_path / "run", monkeypatch)
    assert resumed.train() == "finished"
    assert final_metrics(tmp_path / "run") == final_metrics(whole)


def best_consistent(run_dir: Path, stage) -> None:
    """What a resume from latest.pt takes for the stage's best, score and weights agree."""
    resumed = Run.from_checkpoint(run_dir / "checkpoints" / "latest.pt")
    resumed.selection.commit()
    best = load_checkpoint(run_dir / "checkpoints" / f"{stage.name}.best.pt")
    assert resumed.selection.best_score == score(best["last_eval"], stage)


@pytest.mark.parametrize("window", ["best written", "latest written"])
def test_a_crash_between_the_best_checkpoint_and_latest_resumes_to_the_same_run(
    tmp_path, monkeypatch, config, whole, window
):
    # Case 2: fixed_speed's second evaluation is its best; the crash comes right after its
    # best checkpoint (or latest.pt) is written.
    run_dir = tmp_path / "run"
    stage = config.stages[0]

    def second_best(path: Path, payload) -> bool:
        at = payload.get("last_eval") or {}
        is_best = at.get("stage_steps") == 666 and at.get("stage") == "fixed_speed"
        if window == "best written":
            return is_best and path.name.startswith("fixed_speed.best")
        return is_best and path.name == "latest.pt"

    crash_after(monkeypatch, "save", second_best)
    crash_then_resume(config, run_dir, monkeypatch)
    best_consistent(run_dir, stage)
    resumed = Run.from_checkpoint(run_dir / "checkpoints" / "latest.pt")
    assert resumed.train() == "finished"
    keys = WALL_CLOCK | DROPPED_EPISODES
    assert final_metrics(run_dir, keys) == final_metrics(whole, keys)
    assert not list((run_dir / "checkpoints").glob("*.pending"))


def test_a_full_disk_says_so_and_marks_the_run_failed(tmp_path, monkeypatch, capfd, smoke):
    # Case 10: ENOSPC while fixed_speed's checkpoint is written at the stage's end.
    write = checkpoint._atomic_write

    def no_room(f):
        raise OSError(errno.ENOSPC, "No space left on device")  # as a file's write says it

    def full(path, data):
        write(path, no_room if path.name == "fixed_speed.pt" else data)

    monkeypatch.setattr(checkpoint, "_atomic_write", full)
    run_dir = tmp_path / "run"
    config = smoke.write(tmp_path / "smoke.yaml", 2)
    assert main(["run", str(config), "--run-dir", str(run_dir)]) == 1
    err = capfd.readouterr().err
    latest = run_dir / "checkpoints" / "latest.pt"
    assert "Traceback" not in err
    assert "disk full (ENOSPC) writing" in err and "fixed_speed.pt" in err
    assert f"the last complete checkpoint is {latest}" in " ".join(err.split())
    state = json.loads((run_dir / "state.json").read_text())
    assert state["status"] == "failed" and "ENOSPC" in state["error"]
    # and the resume ends the stage as it had ended
    monkeypatch.undo()
    assert main(["resume", str(run_dir)]) == 0
    assert json.loads((run_dir / "state.json").read_text())["status"] == "finished"
