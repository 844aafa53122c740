"""What is already written is not lost, and a failed write says so in one line: --overwrite
deletes only a run directory, an OSError creating a run or saving it on Ctrl-C ends in one
line, and a sweep's or a peer's resume of a truncated latest.pt says what remains (issue 46)."""

from __future__ import annotations

import errno

import pytest

from curriculum.cli import main
from curriculum.run_dir import RunDir
from curriculum.runner import Run


def one_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, text
    assert "Traceback" not in text
    return lines[0]


def test_overwrite_refuses_a_directory_that_holds_no_run(tmp_path, capsys, smoke):
    config = smoke.write(tmp_path / "one_stage.yaml", 1, max_steps=300)
    home = tmp_path / "home"
    (home / "photos").mkdir(parents=True)
    (home / "photos" / "a.jpg").write_text("mine")
    (home / "notes.txt").write_text("mine")
    assert main(["run", str(config), "--run-dir", str(home), "--overwrite"]) == 2
    line = " ".join(one_line(capsys.readouterr().err).split())
    assert "--overwrite deletes only a run directory" in line and str(home) in line
    assert (home / "notes.txt").read_text() == "mine" and (home / "photos" / "a.jpg").is_file()
    # A run directory is still replaced, and an empty one or empty folders taken.
    run = Run(smoke.config(1), tmp_path / "run")
    run.create()
    Run(smoke.config(1), tmp_path / "run").create(overwrite=True)
    (tmp_path / "folders" / "tb").mkdir(parents=True)
    Run(smoke.config(1), tmp_path / "folders").create(overwrite=True)


def test_a_run_directory_that_cannot_be_written_is_one_line(tmp_path, capsys, smoke, monkeypatch):
    config = smoke.write(tmp_path / "one_stage.yaml", 1, max_steps=300)
    from pathlib import Path

    def full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_text", full)
    assert main(["run", str(config), "--run-dir", str(tmp_path / "run")]) == 2
    line = one_line(capsys.readouterr().err)
    assert "cannot create the run directory" in line and "No space left on device" in line


def test_a_failed_save_after_ctrl_c_is_one_line(tmp_path, capsys, smoke, monkeypatch):
    config = smoke.write(tmp_path / "one_stage.yaml", 1, max_steps=600)
    from curriculum.stop import StopSignals

    checks = []

    def ctrl_c_at_the_second_iteration(self):
        checks.append(1)
        if len(checks) == 2:
            raise KeyboardInterrupt

    saved = Run.save

    def full_on_the_way_out(self, path, *args, **kwargs):
        if self.status == "interrupted":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return saved(self, path, *args, **kwargs)

    monkeypatch.setattr(StopSignals, "check", ctrl_c_at_the_second_iteration)
    monkeypatch.setattr(Run, "save", full_on_the_way_out)
    assert main(["run", str(config), "--run-dir", str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    said = " ".join(err.split())
    assert "interrupted, and saving failed: disk full (ENOSPC)" in said


@pytest.fixture
def truncated_latest(tmp_path, smoke):
    """A run directory whose latest.pt was cut short (its other checkpoints kept)."""
    run = Run(smoke.config(1, max_steps=300), tmp_path / "run")
    run.create()
    assert run.train() == "finished"
    latest = RunDir(run.dir).latest
    latest.write_bytes(latest.read_bytes()[:1000])
    return run


def test_a_sweeps_resume_of_a_truncated_latest_says_what_remains(truncated_latest):
    from curriculum.experiments import sweep_task
    from curriculum.experiments.sweep_plan import SweepError, SweepTask

    run = truncated_latest
    (run.dir / "state.json").write_text('{"status": "running"}')
    run.dir.rename(run.dir.parent / "smoke_seed0")  # where the sweep keeps seed 0's run
    task = SweepTask("smoke", "td3", 0, {}, run.config, "smoke.yaml", run.dir.parent)
    assert task.run_dir == run.dir.parent / "smoke_seed0"
    with pytest.raises(SweepError, match="is truncated or damaged") as refused:
        sweep_task._train(task, False, sweep_task._Pusher(None, "k"))
    assert "fixed_speed.pt" in str(refused.value) and "--overwrite" in str(refused.value)


def test_a_peers_resume_of_a_truncated_latest_says_what_remains(tmp_path):
    from curriculum.experiments.peers import PeerError, _resumable

    paths = RunDir(tmp_path / "peer")
    paths.checkpoints.mkdir(parents=True)
    paths.latest.write_bytes(b"PK\x03\x04 cut short")
    with pytest.raises(PeerError, match="is truncated or damaged"):
        _resumable(paths, "sb3_td3", None, {})
