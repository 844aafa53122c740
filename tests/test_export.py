"""`curriculum export` on the smoke run: the TorchScript and ONNX files act as the checkpoint's
policy, drive to its metrics through the evaluation, describe themselves in the sidecar, and
every bad input is refused in one line before any work (issue 48)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from curriculum.cli import main
from curriculum.evaluate import EvalTarget, held_out_tracks, open_checkpoint
from curriculum.export import TOLERANCE, ExportedActor, episode_observations, reference_policy
from curriculum.exported import OnnxPolicy, TorchScriptPolicy, open_export
from curriculum.stage_env import stage_env_fn

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
FLOATS = (
    "cte_variance",
    "avg_reward",
    "avg_reward_per_step",
    "avg_tile_reward",
    "avg_cte",
    "max_cte",
    "mean_speed",
)


def one_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, text
    assert "Traceback" not in text
    return lines[0]


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("runs") / "smoke"
    assert main(["run", str(SMOKE), "--run-dir", str(run_dir)]) == 0
    return run_dir


@pytest.fixture(scope="module")
def exported(smoke_run, tmp_path_factory) -> Path:
    """The smoke run's final policy exported in both formats, checked on 10,000 observations."""
    out = tmp_path_factory.mktemp("export") / "final"
    assert main(["export", str(smoke_run), "--out", str(out)]) == 0
    return out


def drive_alike(ours: dict, theirs: dict, exact: bool) -> None:
    """Same episodes (steps, endings) and metrics: equal, or close. Not to float rounding: the
    closed loop carries an action's 7th-digit difference into another trajectory, which moved
    the speed-command smoke run's CTE variance by 2%."""
    keep = ("seed", "steps", "off_road", "stalled", "lap_complete", "tiles_visited")
    assert [{k: e[k] for k in keep} for e in ours["per_episode"]] == [
        {k: e[k] for k in keep} for e in theirs["per_episode"]
    ]
    for key, value in theirs.items():
        if key == "per_episode" and not exact:
            continue  # its steps and endings are compared above
        if exact or key not in FLOATS:
            assert ours[key] == value, key
        else:
            assert ours[key] == pytest.approx(value, rel=0.05, abs=1e-9), key


def test_the_exported_files_act_as_the_checkpoint(smoke_run, exported):
    sidecar = json.loads((exported / "policy.json").read_text())
    check = sidecar["check"]
    assert check["observations"] == 10_000
    for fmt in ("torchscript", "onnx"):
        assert max(check["max_abs_diff"][fmt].values()) <= TOLERANCE, fmt
    # Checked again here, with each runtime as a user would load it.
    checkpoint = open_checkpoint(smoke_run)
    agent = checkpoint.agent()
    env_fn = stage_env_fn(checkpoint.stage.evaluated(), checkpoint.config.layout)
    obs, _ = episode_observations(agent.evaluate_act, env_fn, 2_000, first=2_000_000_000)
    expected = agent.evaluate_act(obs)  # the final stage's policy drives all three actions
    for run in (OnnxPolicy(exported / "policy.onnx"), TorchScriptPolicy(exported / "policy.pt")):
        assert np.abs(run(obs) - expected).max() <= TOLERANCE
        assert np.abs(run(obs[:1]) - expected[:1]).max() <= TOLERANCE


def test_the_onnx_file_drives_to_the_checkpoints_metrics(smoke_run, exported):
    seeds = held_out_tracks(3)
    theirs, _ = EvalTarget.open(smoke_run).evaluate(seeds)
    onnx = EvalTarget.open(exported)  # the directory: its ONNX file
    assert onnx.label.startswith(f"{exported / 'policy.onnx'} (onnx)")
    drive_alike(onnx.evaluate(seeds)[0], theirs, exact=False)
    # TorchScript runs torch's own kernels: the same actions, bit for bit, the same laps.
    drive_alike(EvalTarget.open(exported / "policy.pt").evaluate(seeds)[0], theirs, exact=True)


def test_the_sidecar_describes_inputs_outputs_and_source(smoke_run, exported):
    sidecar = json.loads((exported / "policy.json").read_text())
    assert [f["name"] for f in sidecar["observation"]] == [
        "heading_error",
        "cte",
        "speed",
        "heading_change_20",
    ]
    speed = sidecar["observation"][2]
    assert speed["unit"] == "rad/s" and speed["scale"] == pytest.approx(0.99 / 150)
    assert sidecar["observation"][3]["distance_ahead"] == 20 and sidecar["lookahead"] == [20]
    assert [(a["name"], a["low"], a["high"], a["driven_by"]) for a in sidecar["action"]] == [
        ("steer", -1, 1, "policy"),
        ("gas", 0, 1, "policy"),
        ("brake", 0, 1, "policy"),
    ]
    assert sidecar["masked"] == [] and sidecar["after_the_graph"]["kind"] == "none"
    source = sidecar["source"]
    assert source["stage"] == "full_acceleration" and source["best"] is False
    assert source["checkpoint"] == str(smoke_run / "checkpoints" / "full_acceleration.pt")
    assert re.fullmatch(r"[0-9a-f]{40}", source["commit"] or "0" * 40)


def test_a_masked_stage_leaves_gas_and_brake_to_the_receiver(smoke_run, tmp_path):
    out = tmp_path / "masked"
    argv = ["export", str(smoke_run), "--stage", "masked_acceleration", "--out", str(out)]
    assert main([*argv, "--check", "500"]) == 0
    sidecar = json.loads((out / "policy.json").read_text())
    assert sidecar["masked"] == ["gas", "brake"]
    after = sidecar["after_the_graph"]
    assert after["kind"] == "speed_controller" and after["speed_controller"]["gas_gain"] == 0.1
    obs = np.random.default_rng(0).normal(size=(64, 4)).astype(np.float32)
    action = open_export(out).policy(obs)
    assert (action[:, 1:] == 0).all() and np.abs(action[:, 0]).max() > 0
    seeds = held_out_tracks(2)
    theirs, _ = EvalTarget.open(smoke_run, stage="masked_acceleration").evaluate(seeds)
    drive_alike(EvalTarget.open(out).evaluate(seeds)[0], theirs, exact=False)


def test_a_forced_speed_stage_sends_steering_alone(smoke_run, tmp_path):
    out = tmp_path / "fixed"
    argv = ["export", str(smoke_run), "--stage", "fixed_speed", "--out", str(out)]
    assert main([*argv, "--format", "torchscript", "--check", "500"]) == 0
    sidecar = json.loads((out / "policy.json").read_text())
    assert sidecar["files"] == {"torchscript": "policy.pt"}
    assert sidecar["after_the_graph"]["kind"] == "forced_speed"
    assert [a["driven_by"] for a in sidecar["action"]] == ["policy", "unused", "unused"]
    checkpoint = open_checkpoint(smoke_run, "fixed_speed")
    agent = checkpoint.agent()
    obs = np.random.default_rng(1).normal(size=(64, 4)).astype(np.float32)
    action = open_export(out).policy(obs)
    assert (action[:, 1:] == 0).all()
    assert np.array_equal(action, reference_policy(agent, [True, False, False])(obs))


def test_speed_commands_are_left_to_the_receiver(smoke, tmp_path):
    """The final stage of configs/full.yaml: gas and brake command a target speed."""
    data = smoke.data(slice(2, 4))
    data["stages"][1]["speed_command"] = {"rate": 3, "leak": 0.1, "speed_range": [40, 100]}
    config = tmp_path / "command.yaml"
    config.write_text(json.dumps(data))
    run_dir = tmp_path / "run"
    assert main(["run", str(config), "--run-dir", str(run_dir)]) == 0
    out = tmp_path / "out"
    assert main(["export", str(run_dir), "--out", str(out), "--check", "1000"]) == 0
    after = json.loads((out / "policy.json").read_text())["after_the_graph"]
    assert after["kind"] == "speed_command" and after["speed_command"]["leak"] == 0.1
    seeds = held_out_tracks(2)
    theirs, _ = EvalTarget.open(run_dir).evaluate(seeds)
    drive_alike(EvalTarget.open(out / "policy.onnx").evaluate(seeds)[0], theirs, exact=False)


def test_the_graph_folds_in_the_mirror_symmetry(tmp_path):
    """The mirrored actor (configs/full.yaml's) exports with a batch of any size."""
    import torch

    from agents.config import TD3Config
    from agents.td3 import TD3
    from curriculum.export import _quiet_onnx_export

    signs = ([-1.0, -1.0, 1.0], [-1.0, 1.0, 1.0])
    agent = TD3(3, 3, [-1, 0, 0], [1, 1, 1], TD3Config(mirror_symmetry="actor"), mirror_signs=signs)
    module = ExportedActor(agent, [True] * 3).eval()
    (tmp_path / "m.onnx").write_bytes(_quiet_onnx_export(module, torch.zeros(2, 3)))
    obs = np.random.default_rng(2).normal(size=(7, 3)).astype(np.float32)
    action = OnnxPolicy(tmp_path / "m.onnx")(obs)
    assert np.abs(action - agent.evaluate_act(obs)).max() <= TOLERANCE
    mirrored = OnnxPolicy(tmp_path / "m.onnx")(obs * np.float32(signs[0]))
    assert np.abs(mirrored[:, 0] + action[:, 0]).max() <= TOLERANCE  # steering is odd


# ------------------------------------------------------------------ refusals, before any work
@pytest.fixture
def never_export(monkeypatch):
    import curriculum.export as export

    def exported(*args, **kwargs):
        raise AssertionError("the command got as far as exporting")

    monkeypatch.setattr(export, "export_checkpoint", exported)


def test_a_stage_the_run_lacks_is_refused(smoke_run, tmp_path, never_export, capsys):
    out = tmp_path / "out"
    assert main(["export", str(smoke_run), "--stage", "nope", "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert "no stage 'nope'" in line and "full_acceleration" in line
    assert not out.exists()


def test_an_unknown_format_is_refused(smoke_run, tmp_path, never_export, capsys):
    with pytest.raises(SystemExit) as e:
        main(["export", str(smoke_run), "--out", str(tmp_path / "o"), "--format", "tflite"])
    assert e.value.code == 2
    assert "invalid choice: 'tflite'" in one_line(capsys.readouterr().err)


def test_an_output_that_cannot_be_written_is_refused(smoke_run, tmp_path, never_export, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    for out, said in (
        (blocker, "is a file"),
        (blocker / "sub", "cannot write there"),
        (smoke_run, "is a run directory"),
    ):
        assert main(["export", str(smoke_run), "--out", str(out)]) == 2
        assert said in one_line(capsys.readouterr().err)


def test_onnx_missing_names_the_extra(smoke_run, tmp_path, never_export, monkeypatch, capsys):
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "onnx" else find_spec(name)
    )
    assert main(["export", str(smoke_run), "--out", str(tmp_path / "o")]) == 2
    line = one_line(capsys.readouterr().err)
    assert 'pip install -e ".[export]"' in line and "--format torchscript" in line


def test_eval_of_an_export_refuses_another_stage_or_best(exported, capsys):
    for extra, said in (
        (["--stage", "fixed_speed"], "holds stage 'full_acceleration'"),
        (["--best"], "is one exported policy"),
    ):
        assert main(["eval", str(exported), "--episodes", "1", *extra]) == 2
        assert said in one_line(capsys.readouterr().err)


def test_the_readme_example_runs_on_onnxruntime_alone(exported, monkeypatch):
    """README.md's example, with its file names pointing at the export."""
    text = (ROOT / "README.md").read_text()
    code = re.search(r"```python\n(import numpy as np, onnxruntime.*?)```", text, re.S).group(1)
    monkeypatch.chdir(exported.parent)
    (exported.parent / "policy").mkdir(exist_ok=True)
    for name in ("policy.onnx", "policy.json"):
        (exported.parent / "policy" / name).write_bytes((exported / name).read_bytes())
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert -1 <= scope["steer"] <= 1 and 0 <= scope["gas"] <= 1 and 0 <= scope["brake"] <= 1
