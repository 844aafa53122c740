"""The command line refuses what it cannot do before any work, in one line, and a run killed or
interrupted early is left in a state the next command explains (issue 46, cases 7, 8, 12)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from curriculum.cli import main
from curriculum.run_dir import RunDir

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
PID = ["eval", str(SMOKE), "--controller", "pid", "--episodes", "1"]


def one_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, text
    assert "Traceback" not in text
    return lines[0]


@pytest.fixture
def never_evaluate(monkeypatch):
    """Any evaluation fails the test: a refusal must come before it."""
    from curriculum.evaluate import EvalTarget

    def opened(*args, **kwargs):
        raise AssertionError("the command got as far as opening the evaluation target")

    monkeypatch.setattr(EvalTarget, "open", opened)


# ------------------------------------------------------------------ case 7: `.` as a run dir
def test_run_into_dot_and_resume_dot(tmp_path, monkeypatch, capsys, smoke):
    config = smoke.write(tmp_path / "one_stage.yaml", 1, max_steps=300)
    here = tmp_path / "run"
    here.mkdir()
    monkeypatch.chdir(here)
    assert main(["run", str(config), "--run-dir", "."]) == 0
    assert (here / "eval" / "fixed_speed.json").is_file()
    # The lock is beside the directory, as for any other name, and went with its holder.
    assert RunDir(".").lock == tmp_path / "run.lock"
    assert not list(tmp_path.glob("*.lock")) and not list(here.glob("*.lock"))
    capsys.readouterr()
    assert main(["resume", "."]) == 0
    said = " ".join(capsys.readouterr().err.split())  # rich wraps long lines
    assert f"the run in {here} has already finished" in said


def test_overwrite_of_the_directory_one_stands_in_is_refused(tmp_path, monkeypatch, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(SMOKE), "--run-dir", ".", "--overwrite"]) == 2
    assert "would delete the directory you are in" in one_line(capsys.readouterr().err)
    assert (tmp_path / "notes.txt").read_text() == "mine"


# ------------------------------------------------------------------ case 8: eval's arguments
@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--episodes", "0"], "--episodes: must be at least 1"),
        (["--episodes", "-1"], "--episodes: must be at least 1"),
        (["--seed", "-5"], "--seed: must be at least 0"),
        (["--video-scale", "0"], "--video-scale: must be above 0"),
        (["--video-fps", "0"], "--video-fps: must be in (0, 50]"),
        (["--video-fps", "60"], "--video-fps: must be in (0, 50]"),
        (["--video-seconds", "-1"], "--video-seconds: must be at least 0.02"),
        (["--video-seconds", "nan"], "--video-seconds: must be at least 0.02"),
        (["--video", "lap.avi"], "--video: lap.avi: give a file ending in .mp4, .gif"),
        (["--plot", "laps.txt"], "--plot: laps.txt: give a file ending in .png"),
        (["--speed-profile", "speed"], "--speed-profile: speed: give a file ending in .png"),
    ],
)
def test_eval_refuses_a_bad_value_before_evaluating(args, named, never_evaluate, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([*PID, *args])
    assert exit_.value.code == 2
    assert named in one_line(capsys.readouterr().err)


@pytest.mark.parametrize("flag", ["--json", "--plot", "--video", "--speed-profile"])
def test_eval_refuses_an_output_it_could_not_write_before_evaluating(
    flag, tmp_path, never_evaluate, capsys
):
    name = {"--json": "m.json", "--video": "lap.mp4"}.get(flag, "laps.png")
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    cases = {
        tmp_path / "missing" / name: "does not exist",
        a_file / name: "is not a directory",
    }
    if flag == "--json":
        cases[tmp_path] = "is a directory"
    for out, problem in cases.items():
        with pytest.raises(SystemExit) as exit_:
            main([*PID, flag, str(out)])
        assert exit_.value.code == 2
        line = one_line(capsys.readouterr().err)
        assert f"argument {flag}: " in line and problem in line


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into any folder")
def test_eval_refuses_an_unwritable_folder(tmp_path, never_evaluate, capsys):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    with pytest.raises(SystemExit):
        main([*PID, "--json", str(locked / "m.json")])
    assert "is not writable" in one_line(capsys.readouterr().err)


# ------------------------------------------------------------------ case 12: configs, Ctrl-C
def test_a_directory_given_as_config_is_named_a_directory(tmp_path, capsys):
    assert main(["validate", str(tmp_path)]) == 2
    assert f"{tmp_path} is a directory" in one_line(capsys.readouterr().err)


def test_a_binary_config_is_not_a_yaml_text_file(tmp_path, capsys):
    path = tmp_path / "model.pt"
    path.write_bytes(b"\x80\x02\xff\xfe binary")
    assert main(["validate", str(path)]) == 2
    assert f"{path}: not a YAML text file" in one_line(capsys.readouterr().err)


def _cli(tmp_path: Path, prelude: str, *args: str) -> subprocess.CompletedProcess:
    """``curriculum ARGS`` as the console script runs it from a terminal, after ``prelude``
    (Python). A process a non-interactive shell starts in the background (pytest under ``&`` or
    nohup) inherits SIGINT ignored, where no Ctrl-C reaches it; a terminal's command has
    Python's own handler, which the child is given first."""
    code = "import signal\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n"
    code += textwrap.dedent(prelude) + "\nimport sys\nfrom curriculum.cli import main\n"
    code += "sys.exit(main(sys.argv[1:]))\n"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        check=False,
        cwd=tmp_path,
        env=env,
        timeout=300,
    )


CTRL_C_AT_TORCH_IMPORT = """
import os, signal, sys

class CtrlC:  # Ctrl-C the moment torch starts to import: the first second of every command
    def find_spec(self, name, path=None, target=None):
        if name == "torch":
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None

sys.meta_path.insert(0, CtrlC())
"""


def test_ctrl_c_in_the_first_second_exits_130_in_one_line(tmp_path):
    result = _cli(tmp_path, CTRL_C_AT_TORCH_IMPORT, "validate", str(SMOKE))
    assert result.returncode == 130, result.stderr
    assert "interrupted" in one_line(result.stderr)


def test_ctrl_c_while_the_run_builds_its_envs_exits_130_in_one_line(tmp_path):
    prelude = """
    import os, signal
    from curriculum import runner

    built = runner.Run.__init__
    def build(self, *args, **kwargs):  # Ctrl-C once the envs are built, before any training
        built(self, *args, **kwargs)
        os.kill(os.getpid(), signal.SIGINT)
    runner.Run.__init__ = build
    """
    result = _cli(tmp_path, prelude, "run", str(SMOKE), "--run-dir", "run")
    assert result.returncode == 130, result.stderr
    assert "interrupted" in one_line(result.stderr)
    assert not (tmp_path / "run").exists()


def _metrics(run_dir: Path) -> dict:
    data = json.loads((run_dir / "eval" / "fixed_speed.json").read_text())
    return {k: v for k, v in data.items() if k not in {"elapsed_s", "time_s"}}  # wall clock


def test_a_run_killed_before_its_first_checkpoint_is_resumed_afresh(tmp_path, capsys, smoke):
    config = smoke.write(tmp_path / "one_stage.yaml", 1, max_steps=300)
    assert main(["run", str(config), "--run-dir", str(tmp_path / "whole")]) == 0
    prelude = """
    import os
    from curriculum import runner
    runner.Run._save_latest_and_state = lambda self: os._exit(9)  # killed at its first save
    """
    killed = tmp_path / "killed"
    assert _cli(tmp_path, prelude, "run", str(config), "--run-dir", str(killed)).returncode == 9
    assert (killed / "config.yaml").is_file() and not (killed / "checkpoints/latest.pt").exists()
    capsys.readouterr()

    # `run` and `resume` agree: no training was saved, and resume starts the run afresh.
    assert main(["run", str(config), "--run-dir", str(killed)]) == 2
    line = one_line(capsys.readouterr().err)
    assert "no training was saved" in line and f"curriculum resume {killed}" in line
    assert main(["resume", str(killed)]) == 0
    assert "starting it afresh" in " ".join(capsys.readouterr().err.split())
    assert _metrics(killed) == _metrics(tmp_path / "whole")


def test_resume_does_not_start_afresh_over_files_it_did_not_write(tmp_path, capsys, smoke):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    smoke.write(run_dir / "config.yaml", 1)
    (run_dir / "notes.txt").write_text("mine")
    assert main(["resume", str(run_dir)]) == 2
    assert "nothing to resume" in one_line(capsys.readouterr().err)
    assert (run_dir / "notes.txt").read_text() == "mine"


def test_ctrl_c_before_the_run_takes_over_ctrl_c_claims_no_checkpoint(tmp_path, capsys, smoke):
    config = smoke.write(tmp_path / "one_stage.yaml", 1, max_steps=300)
    prelude = """
    import os, signal
    from torch.utils import tensorboard

    opened = tensorboard.SummaryWriter.__init__
    def open_(self, *args, **kwargs):  # Ctrl-C in Run.train, before its signal handlers
        opened(self, *args, **kwargs)
        os.kill(os.getpid(), signal.SIGINT)
    tensorboard.SummaryWriter.__init__ = open_
    """
    result = _cli(tmp_path, prelude, "run", str(config), "--run-dir", "run")
    assert result.returncode == 130, result.stderr
    said = " ".join(result.stderr.split())
    assert "checkpoint written" not in said and "nothing new was saved" in said
    assert not (tmp_path / "run" / "checkpoints" / "latest.pt").exists()
    assert main(["resume", str(tmp_path / "run")]) == 0  # as the message says: afresh
    assert (tmp_path / "run" / "eval" / "fixed_speed.json").is_file()
