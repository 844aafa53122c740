"""`curriculum run/eval/validate` end to end on the smoke config, and every config error."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from curriculum.checkpoint import load_checkpoint
from curriculum.cli import main
from curriculum.config import ConfigError, load_config
from curriculum.runner import Run, RunError

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
EVAL_KEYS = {
    "cte_variance",
    "avg_reward",
    "avg_reward_per_step",
    "avg_tile_reward",
    "avg_cte",
    "lap_completion_rate",
    "off_road_episodes",
    "mean_speed",
    "episodes",
}


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "smoke"
    assert main(["run", str(SMOKE), "--run-dir", str(run_dir)]) == 0
    return run_dir


def test_run_says_where_its_wall_time_went(tmp_path, capsys, smoke):
    path = smoke.write(tmp_path / "one_stage.yaml", 1, max_steps=300)  # a run of seconds
    assert main(["run", str(path), "--run-dir", str(tmp_path / "run")]) == 0
    out = " ".join(capsys.readouterr().err.split())  # with the progress bar, on stderr
    state = json.loads((tmp_path / "run" / "state.json").read_text())
    assert f"wall time {state['elapsed_s'] / 60:.1f} min (entering stages" in out
    assert f"learning {state['time_s']['learning'] / 60:.1f}, evaluating" in out


def test_run_takes_its_torch_threads_from_the_command_line(tmp_path, capsys, smoke):
    path = smoke.write(tmp_path / "one_stage.yaml", 1, max_steps=100)
    threads = torch.get_num_threads()
    try:
        args = ["run", str(path), "--run-dir", str(tmp_path / "run"), "--torch-threads", "2"]
        assert main(args) == 0
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)  # the rest of the suite runs as it began
    assert load_config(tmp_path / "run" / "config.yaml").torch_threads == 2  # resumes with 2
    bad = ["run", str(path), "--run-dir", str(tmp_path / "bad"), "--torch-threads", "0"]
    assert main(bad) == 2
    assert "torch_threads: Input should be greater than 0" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_run_writes_the_run_directory(smoke_run):
    assert (smoke_run / "config.yaml").is_file()
    assert list((smoke_run / "tb").glob("events.out.tfevents.*"))
    stages = ["fixed_speed", "sampled_speed", "masked_acceleration", "full_acceleration"]
    for name in stages:
        payload = load_checkpoint(smoke_run / "checkpoints" / f"{name}.pt")
        assert payload["stage_name"] == name
        evaluation = json.loads((smoke_run / "eval" / f"{name}.json").read_text())
        assert EVAL_KEYS <= set(evaluation) and evaluation["episodes"] == 2
    assert load_checkpoint(smoke_run / "checkpoints" / "latest.pt")["status"] == "finished"
    for name in stages:  # each stage's best evaluation so far, for `eval --best`
        assert load_checkpoint(smoke_run / "checkpoints" / f"{name}.best.pt")["stage_name"] == name
    state = json.loads((smoke_run / "state.json").read_text())
    assert state["status"] == "finished" and state["env_steps"] >= 1500
    assert [s["stage"] for s in state["completed_stages"]] == stages
    assert {"avg_cte", "off_road_episodes"} <= set(state["history"][-1]["metrics"])
    reasons = [s["reason"] for s in state["completed_stages"]]
    assert reasons[0].startswith("budget") and reasons[1].startswith("all criteria held")
    # The resolved config is complete: it loads, with every default filled in.
    resolved = load_config(smoke_run / "config.yaml")
    assert resolved.agent.batch_size == 64 and resolved.agent.gamma == 0.99


def test_mirror_symmetric_actor_uses_the_tasks_signs(tmp_path):
    # smoke.yaml observes [heading, cte, speed, heading change 20 ahead] and drives
    # [steer, gas, brake]: mirroring flips heading, cte, the bend and the steering only.
    config = load_config(SMOKE)
    config = config.model_copy(
        update={"agent": config.agent.model_copy(update={"mirror_symmetry": "actor"})}
    )
    agent = Run(config, tmp_path / "run").agent
    obs = torch.rand(16, 4).numpy() * 2 - 1
    mirrored = agent.act(obs * [-1.0, -1.0, 1.0, -1.0], 0.0)
    expected = agent.act(obs, 0.0) * [-1.0, 1.0, 1.0]
    assert abs(mirrored - expected).max() < 1e-6 and abs(expected[:, 0]).max() > 1e-4


def test_eval_a_chosen_stage(smoke_run, capsys):
    assert main(["eval", str(smoke_run), "--stage", "fixed_speed", "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "[fixed_speed]" in out and "Table 1" in out
    assert main(["eval", str(smoke_run), "--stage", "nope"]) == 2
    assert (
        main(
            [
                "eval",
                str(smoke_run),
                "--stage",
                "sampled_speed",
                "--best",
                "--seed",
                "7",
                "--episodes",
                "1",
            ]
        )
        == 0
    )
    assert "sampled_speed.best.pt" in capsys.readouterr().out


def test_eval_prints_table_and_writes_json(smoke_run, tmp_path, capsys):
    out = tmp_path / "eval.json"
    plot = tmp_path / "laps.png"
    code = main(
        [
            "eval",
            str(smoke_run),
            "--episodes",
            "2",
            "--seed",
            "5",
            "--json",
            str(out),
            "--plot",
            str(plot),
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "Average reward per timestep" in printed and "Table 3" in printed
    data = json.loads(out.read_text())
    assert EVAL_KEYS <= set(data) and data["seeds"] == [5, 6]
    assert len(data["per_episode"]) == 2 and plot.stat().st_size > 1000


def test_eval_under_the_other_segment_rule(smoke_run, tmp_path, capsys):
    # The same weights on the same tracks, scored under the true nearest segment: the label
    # says so, and the observations (hence the CTE the metrics average) differ.
    rows = {}
    for rule in ("paper", "nearest"):
        out = tmp_path / f"{rule}.json"
        args = ["eval", str(smoke_run), "--stage", "fixed_speed", "--episodes", "2"]
        assert main([*args, "--segment-rule", rule, "--json", str(out)]) == 0
        rows[rule] = json.loads(out.read_text())
    assert "segment_rule" not in rows["paper"]["source"]
    assert "(segment_rule nearest)" in rows["nearest"]["source"]
    assert rows["paper"]["avg_cte"] != rows["nearest"]["avg_cte"]
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["eval", str(SMOKE), "--controller", "pid", "--segment-rule", "closest"])
    assert "invalid choice" in capsys.readouterr().err


def test_eval_classical_controller(capsys):
    assert main(["eval", str(SMOKE), "--controller", "pid", "--episodes", "1"]) == 0
    assert "pid controller" in capsys.readouterr().out


def test_existing_run_dir_is_not_overwritten(smoke_run, capsys):
    before = (smoke_run / "checkpoints" / "latest.pt").read_bytes()
    assert main(["run", str(SMOKE), "--run-dir", str(smoke_run)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (smoke_run / "checkpoints" / "latest.pt").read_bytes() == before


def test_a_run_dir_in_use_by_another_process_is_refused(smoke_run, capsys):
    # Another process holds the lock, as a run still training (or saving after Ctrl-C) does.
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom curriculum.run_dir import run_lock\n"
         f"with run_lock({str(smoke_run)!r}):\n    print('held', flush=True)\n"
         "    time.sleep(60)\n"],
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline() == "held\n"
        before = (smoke_run / "checkpoints" / "latest.pt").read_bytes()
        for argv in (
            ["run", str(SMOKE), "--run-dir", str(smoke_run), "--overwrite"],
            ["resume", str(smoke_run)],
            ["run", str(SMOKE), "--run-dir", str(smoke_run), "--resume"],
        ):
            assert main(argv) == 2
            err = capsys.readouterr().err
            assert f"in use by another process (pid {holder.pid})" in " ".join(err.split())
            assert (smoke_run / "checkpoints" / "latest.pt").read_bytes() == before
    finally:
        holder.kill()
        holder.wait()
    # The kernel dropped the killed holder's lock: the run dir is free again.
    assert main(["resume", str(smoke_run)]) == 0
    assert "already finished" in capsys.readouterr().err


def write(tmp_path, text, name="bad.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("name: [unclosed\n", "not valid YAML"),
        ("- just\n- a list\n", "mapping"),
        (
            "name: x\nstages:\n  - {name: a, kind: fixed_speed, max_steps: 10, colour: red}\n",
            "stages[0](a).colour: unknown key",
        ),
        (
            "name: x\nagent: {batch_size: big}\nstages:\n  - {name: a, kind: fixed_speed, "
            "max_steps: 10}\n",
            "agent.batch_size: Input should be a valid integer",
        ),
        (
            "name: x\nstages:\n  - {name: a, kind: fixed_speed, max_steps: -100}\n",
            "stages[0](a).max_steps: Input should be greater than 0",
        ),
        (
            "name: x\nstages:\n  - {name: a, kind: warp_speed, max_steps: 10}\n",
            "'fixed_speed', 'sampled_speed'",
        ),
        (
            "name: x\nstages:\n  - {name: a, kind: fixed_speed, max_steps: 10, task: {speed: 0}}\n",
            "stages[0](a).task: speed: Input should be greater than 0",
        ),
        ("name: x\nstages: []\n", "stages: List should have at least 1 item"),
    ],
)
def test_config_errors_name_file_key_and_rule(tmp_path, capsys, text, expected):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(path) in str(err.value) and expected in str(err.value)
    assert main(["run", str(path), "--run-dir", str(tmp_path / "run")]) == 2
    captured = capsys.readouterr().err
    assert "Traceback" not in captured and expected.split(":")[0] in captured
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_missing_config_is_named(tmp_path, capsys):
    assert main(["validate", str(tmp_path / "nope.yaml")]) == 2
    assert "config file not found" in capsys.readouterr().err


def test_validate_prints_the_plan(capsys):
    assert main(["validate", str(SMOKE)]) == 0
    out = capsys.readouterr().out
    assert "masked_acceleration" in out and "avg_reward_per_step" in out and "-100000" in out


def test_validate_names_a_broken_stage_and_a_layout_clash(tmp_path, capsys):
    broken = tmp_path / "broken.yaml"
    broken.write_text(SMOKE.read_text().replace("kind: masked_acceleration", "kind: masked"))
    assert main(["validate", str(broken)]) == 2
    assert "stages[2](masked_acceleration).kind" in capsys.readouterr().err
    clash = tmp_path / "clash.yaml"
    clash.write_text(
        SMOKE.read_text().replace(
            "task: {stall_penalty: 0}", "task: {stall_penalty: 0, lookahead: [5]}"
        )
    )
    assert main(["validate", str(clash)]) == 2
    assert "the run's layout fixes" in capsys.readouterr().err


def test_nan_loss_stops_run_and_keeps_last_good_checkpoint(tmp_path):
    config = load_config(SMOKE)
    run_dir = tmp_path / "nan"
    latest = run_dir / "checkpoints" / "latest.pt"

    def poison(info):
        # Once the first evaluation has checkpointed, break a critic weight: the next
        # gradient step's loss is NaN.
        if info["last_eval"] is not None:
            with torch.no_grad():
                run.agent.critic1[0].weight[0, 0] = math.nan

    run = Run(config, run_dir, progress=poison)
    run.create()
    with pytest.raises(RunError, match="critic loss is nan"):
        run.train()
    payload = load_checkpoint(latest)
    assert torch.isfinite(payload["agent"]["critic1"]["0.weight"]).all()
    state = json.loads((run_dir / "state.json").read_text())
    assert state["status"] == "failed" and "nan" in state["error"]


def test_non_finite_weights_are_never_checkpointed(tmp_path):
    run = Run(load_config(SMOKE), tmp_path / "run")
    latest = tmp_path / "latest.pt"
    run.save(latest)
    good = latest.read_bytes()
    with torch.no_grad():
        run.agent.critic2_target[2].bias[0] = math.inf
    assert run.agent.non_finite_modules() == ["critic2_target"]
    with pytest.raises(FloatingPointError, match="critic2_target"):
        run.save(latest)
    assert latest.read_bytes() == good


def test_console_script_exit_codes(tmp_path):
    bad = write(tmp_path, "name: x\nstages: 3\n")
    result = subprocess.run(
        [sys.executable, "-m", "curriculum.cli", "validate", str(bad)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 2 and "stages" in result.stderr
    assert "Traceback" not in result.stderr


def test_configuration_reference_is_up_to_date():
    result = subprocess.run(
        [sys.executable, str(ROOT / "docs" / "gen_config_reference.py"), "--check"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stdout


def test_classical_controller_under_gas_and_brake(tmp_path):
    config = write(
        tmp_path,
        "name: a\nstages:\n  - {name: full, kind: full_acceleration, "
        "max_steps: 1000, max_episode_steps: 300}\n",
        "accel.yaml",
    )
    out = tmp_path / "pid.json"
    assert (
        main(["eval", str(config), "--controller", "pid", "--episodes", "2", "--json", str(out)])
        == 0
    )
    data = json.loads(out.read_text())
    # The PID steers while the speed-tracking controller drives: the car moves and stays on.
    assert data["off_road_episodes"] == 0 and data["mean_speed"] > 10


@pytest.mark.parametrize("controller", ["constant_speed", "curvature_planner"])
def test_eval_lap_time_anchors(tmp_path, controller):
    from agents.classical import TUNED_SPEED_PLANS

    config = write(
        tmp_path,
        "name: a\nstages:\n  - {name: full, kind: full_acceleration, max_steps: 1000}\n",
        "accel.yaml",
    )
    out = tmp_path / "anchor.json"
    args = ["eval", str(config), "--controller", controller, "--episodes", "2", "--json", str(out)]
    assert main(args) == 0
    data = json.loads(out.read_text())
    assert repr(TUNED_SPEED_PLANS[controller]) in data["source"]
    assert data["off_road_episodes"] == 0 and data["lap_completion_rate"] == 1.0
    # At the plan's speeds (68 rad/s is about 36 world units/s; the planner is faster), not
    # at the task's own target speeds (drawn from 10-80 rad/s).
    assert data["median_lap_time_s"] < 32 and data["mean_speed"] > 34


def test_eval_near_limit_anchor(tmp_path):
    from agents.classical import TUNED_NEAR_LIMIT

    config = write(
        tmp_path,
        "name: a\nstages:\n  - {name: full, kind: full_acceleration, max_steps: 1000}\n",
        "accel.yaml",
    )
    out = tmp_path / "anchor.json"
    args = ["eval", str(config), "--controller", "near_limit", "--episodes", "2"]
    assert main([*args, "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert str(TUNED_NEAR_LIMIT) in data["source"] and "a_lat=220.5" in data["source"]
    assert data["off_road_episodes"] == 0 and data["lap_completion_rate"] == 1.0
    # It drives all three actions near the car's limit, far faster than the speed plans.
    assert data["median_lap_time_s"] < 20 and data["mean_speed"] > 55


@pytest.mark.parametrize("controller", ["constant_speed", "near_limit"])
def test_eval_lap_time_anchor_needs_gas_and_brake(capsys, controller):
    assert main(["eval", str(SMOKE), "--stage", "fixed_speed", "--controller", controller])
    assert "drives gas and brake" in capsys.readouterr().err


def test_the_last_stage_reports_its_lap_time_on_entry_and_at_its_end(smoke_run):
    evaluation = json.loads((smoke_run / "eval" / "full_acceleration.json").read_text())
    state = json.loads((smoke_run / "state.json").read_text())
    entry = state["history"][0]  # the last stage's evaluations; the first is on entry
    assert evaluation["entry"]["avg_cte"] == entry["metrics"]["avg_cte"]
    assert evaluation["end"]["avg_cte"] == evaluation["avg_cte"]
    assert set(evaluation["entry"]) >= {"mean_lap_time_s", "median_lap_time_s", "mean_speed"}


def test_eval_draws_laps_by_speed_and_the_speed_profile(smoke_run, tmp_path, capsys):
    laps, profile = tmp_path / "laps.png", tmp_path / "profile.png"
    args = ["eval", str(smoke_run), "--episodes", "1", "--plot", str(laps), "--color-by", "speed"]
    assert main([*args, "--speed-profile", str(profile)]) == 0
    assert laps.stat().st_size > 1000 and profile.stat().st_size > 10_000
    assert main(["eval", str(smoke_run), "--stage", "fixed_speed", "--speed-profile", str(profile)])
    assert "forced wheel speed" in capsys.readouterr().err


def test_a_learned_policy_is_named_in_the_legend_by_its_config_and_seed(smoke_run):
    from curriculum.config import load_config
    from curriculum.evaluate import EvalTarget

    config = load_config(smoke_run / "config.yaml")
    target = EvalTarget.open(smoke_run)
    assert target.legend == f"learned: {config.name}, seed {config.seed}"
    assert str(smoke_run) in target.label  # the console and JSON keep the checkpoint's path


def test_the_speed_profile_draws_every_lap_time_anchor(smoke):
    from curriculum.evaluate import anchor_laps

    config = smoke.config()
    laps = anchor_laps(config.stages[-1], config.layout, 1_000_000_000)
    assert list(laps) == ["constant_speed", "curvature_planner", "near_limit"]
    assert all(len(lap.positions) == len(lap.speed) > 100 for lap in laps.values())
    assert laps["near_limit"].speed.max() > laps["curvature_planner"].speed.max()


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_eval_records_a_video(tmp_path, suffix, capsys):
    import imageio.v3 as iio

    out = tmp_path / f"lap{suffix}"
    # The PID controller, which stays on the road for the whole second.
    args = ["eval", str(SMOKE), "--controller", "pid", "--episodes", "1", "--video", str(out)]
    assert main([*args, "--video-seconds", "1", "--video-fps", "10", "--video-scale", "0.5"]) == 0
    assert "10 frames at 10 fps" in capsys.readouterr().err
    frames = iio.imread(out)  # (frames, height, width, 3): the renderer's 600x400, halved
    assert frames.shape == (10, 200, 304, 3)
    assert frames.std() > 10  # a drawn track, not a blank frame


def test_eval_video_needs_a_known_format(smoke_run, tmp_path, capsys):
    out = tmp_path / "lap.avi"
    with pytest.raises(SystemExit) as exit_:  # refused with the arguments, before evaluating
        main(["eval", str(smoke_run), "--episodes", "1", "--video", str(out)])
    assert exit_.value.code == 2
    assert "give a file ending in .mp4, .gif" in capsys.readouterr().err
    assert not out.exists()
