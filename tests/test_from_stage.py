"""A run started at a stage of another run (--from-stage with --init)."""

from __future__ import annotations

import json
from pathlib import Path

import torch
import yaml
from run_helpers import SMOKE, state_tensors

from agents.td3 import TD3
from curriculum.checkpoint import load_checkpoint, save_checkpoint
from curriculum.cli import main
from curriculum.config import load_config, read_yaml
from curriculum.runner import Run


def test_from_stage_with_init(tmp_path, smoke_stage_checkpoint):
    init = smoke_stage_checkpoint
    target = tmp_path / "target"
    args = [
        "run",
        str(SMOKE),
        "--run-dir",
        str(target),
        "--from-stage",
        "full_acceleration",
        "--init",
        str(init),
    ]
    assert main(args) == 0
    state = json.loads((target / "state.json").read_text())
    assert [c["stage"] for c in state["completed_stages"]] == ["full_acceleration"]
    # The loaded policy drives from the first step, without smoke.yaml's 300 uniform-random
    # warm-up steps (tests/test_trainer.py), also after a resume.
    resumed = Run.from_checkpoint(target / "checkpoints" / "latest.pt")
    assert resumed.trainer.skip_warmup
    assert not Run.from_checkpoint(init).trainer.skip_warmup
    # Where it started from survives a resume; a checkpoint from before the key restores None.
    assert resumed.started_from == state["started_from"]
    assert state["started_from"]["checkpoint"] == str(init)
    old = load_checkpoint(init)
    del old["started_from"]
    save_checkpoint(tmp_path / "old.pt", old)
    assert Run.from_checkpoint(tmp_path / "old.pt", run_dir=tmp_path / "old").started_from is None
    # masked_acceleration's n_step is in force from that stage on, also when the run starts
    # later.
    assert resumed.trainer.n_step == load_config(SMOKE).stages[2].learner.n_step == 3
    assert (
        main(
            [
                "run",
                str(SMOKE),
                "--run-dir",
                str(tmp_path / "t2"),
                "--from-stage",
                "nope",
                "--init",
                str(init),
            ]
        )
        == 2
    )
    assert not (tmp_path / "t2").exists()


def whole_and_part(tmp_path: Path, data: dict, name: str) -> tuple[Path, Path]:
    """``data`` (a smoke config) run whole, then its last stage alone from the whole run's
    masked-stage checkpoint: the two run directories."""
    config = tmp_path / f"{name}.yaml"
    config.write_text(yaml.safe_dump(data))
    whole, part = tmp_path / f"{name}_whole", tmp_path / f"{name}_part"
    assert main(["run", str(config), "--run-dir", str(whole)]) == 0
    init = whole / "checkpoints" / "masked_acceleration.pt"
    args = ["--from-stage", "full_acceleration", "--init", str(init)]
    assert main(["run", str(config), "--run-dir", str(part), *args]) == 0
    return whole, part


def test_a_stage_started_from_the_previous_stage_repeats_the_whole_run(tmp_path):
    # What makes a one-stage ablation exact: `--from-stage S --init <run>/checkpoints/<stage
    # before S>.pt` trains S as the whole run did (docs/experiments.md uses it for the last
    # stage's probes). The masked stage hands over its best evaluation, as in full.yaml, so the
    # checkpoint holds those weights with the run's own random streams.
    data = read_yaml(SMOKE)
    data["stages"][2]["hand_over"] = {"weights": "best"}
    whole, part = whole_and_part(tmp_path, data, "smoke_best")
    init = whole / "checkpoints" / "masked_acceleration.pt"

    def last_stage(run_dir: Path) -> tuple[list[dict], dict]:
        history = json.loads((run_dir / "state.json").read_text())["history"]
        final = load_checkpoint(run_dir / "checkpoints" / "full_acceleration.pt")["agent"]
        return [h["metrics"] for h in history], final

    (history_w, agent_w), (history_p, agent_p) = last_stage(whole), last_stage(part)
    assert len(history_w) >= 2 and history_p == [
        {**m, "env_steps": p["env_steps"]} for m, p in zip(history_w, history_p, strict=True)
    ]
    # The agent's whole state, tensor by tensor: networks, targets, optimiser moments, RNGs.
    tensors_w, tensors_p = state_tensors(agent_w), state_tensors(agent_p)
    assert tensors_w.keys() == tensors_p.keys()
    for network in TD3._MODULES:  # every network and its target
        assert {f"{network}.{k}" for k in agent_w[network]} <= tensors_w.keys()
    assert "actor_optim.state.0.exp_avg" in tensors_w  # moments, not only the weights
    assert [k for k in tensors_w if not torch.equal(tensors_w[k], tensors_p[k])] == []
    # The part records what the stages before it cost, so a report's whole-run env steps and
    # wall time are the whole run's, not the last stage's alone.
    from curriculum.experiments.report import _whole_run

    state_w, state_p = (json.loads((d / "state.json").read_text()) for d in (whole, part))
    masked_end = state_w["completed_stages"][2]
    assert state_p["started_from"] == {
        "checkpoint": str(init),
        "stage": "masked_acceleration",
        "env_steps": masked_end["env_steps"],
        "elapsed_s": masked_end["elapsed_s"],
        "elapsed_at": "stage end",
    }
    assert _whole_run(state_p, "env_steps") == state_w["env_steps"] > state_p["env_steps"]
    assert _whole_run(state_p, "elapsed_s") > state_p["elapsed_s"]


def test_a_stage_started_so_reduces_tau_when_the_whole_run_did(tmp_path):
    # The paper's tau reduction waits for `min_steps` of the run's env steps. A stage started
    # from a checkpoint counts its own from 0, and without the steps before it reduced tau
    # later than the whole run did, so the two parted (full.yaml's seed 61, 2026-12-25).
    data = read_yaml(SMOKE)
    probe = tmp_path / "probe.yaml"
    probe.write_text(yaml.safe_dump(data))
    assert main(["run", str(probe), "--run-dir", str(tmp_path / "probe")]) == 0
    state = json.loads((tmp_path / "probe" / "state.json").read_text())
    masked_end = state["completed_stages"][2]["env_steps"]
    # Due within the last stage of the whole run, never within a 300-step run of it alone.
    data["agent"]["tau_reduction"] = {
        "reward_threshold": -1e9,
        "min_steps": masked_end + 100,
        "value": 0.0003,
    }
    whole, part = whole_and_part(tmp_path, data, "smoke_tau")
    runs = [Run.from_checkpoint(d / "checkpoints" / "latest.pt") for d in (whole, part)]
    assert [r.agent.tau for r in runs] == [0.0003, 0.0003]
    assert runs[1].trainer.steps_before == masked_end
    histories = [json.loads((d / "state.json").read_text())["history"] for d in (whole, part)]
    metrics = [[{**h["metrics"], "env_steps": 0} for h in hist] for hist in histories]
    assert metrics[0] == metrics[1]


def test_from_stage_into_a_cleared_stage_takes_another_buffer_size(
    tmp_path, capsys, smoke_stage_checkpoint
):
    init = smoke_stage_checkpoint
    bigger = tmp_path / "bigger.yaml"
    bigger.write_text(SMOKE.read_text().replace("buffer_size: 2000", "buffer_size: 3000"))
    assert bigger.read_text() != SMOKE.read_text()

    def start(stage: str, run_dir: str) -> int:
        args = ["run", str(bigger), "--run-dir", str(tmp_path / run_dir), "--from-stage", stage]
        return main([*args, "--init", str(init)])

    # masked_acceleration clears its replay on entry: the saved 2000-slot buffer is not read.
    assert start("masked_acceleration", "cleared") == 0
    resumed = Run.from_checkpoint(tmp_path / "cleared" / "checkpoints" / "latest.pt")
    assert resumed.buffer.capacity == 3000
    # sampled_speed relabels what it is given, so the saved buffer must fit.
    assert start("sampled_speed", "relabelled") == 2
    assert "replay buffer shape mismatch" in capsys.readouterr().err


def test_run_set_changes_the_stage_it_starts(tmp_path, smoke_stage_checkpoint, capsys):
    # How a last stage's setting is ablated on its own (docs/results.md): the run starts from
    # the stage before it, with one key changed, and its config.yaml records the change.
    target = tmp_path / "target"
    start = ["--from-stage", "full_acceleration", "--init", str(smoke_stage_checkpoint)]
    steps = load_config(SMOKE).stages[3].max_steps + 100
    sets = ["--set", f"stages.3.max_steps={steps}", "--set", "stages.3.learner.tau=0.02"]
    assert main(["run", str(SMOKE), "--run-dir", str(target), *start, *sets]) == 0
    saved = load_config(target / "config.yaml").stages[3]
    assert (saved.max_steps, saved.learner.tau) == (steps, 0.02)
    state = json.loads((target / "state.json").read_text())
    assert state["completed_stages"][-1]["stage_steps"] >= steps

    for bad, why in [
        ("stages.3.learner.tau=0.02,0.05", "gives 2 values; a run takes one"),
        ("stages.9.max_steps=10", "indexes a list of 4 item(s)"),
        ("stages.3.learner.tua=0.02", "learner.tua: unknown key"),
        ("tau", "expected KEY=V1,V2"),
    ]:
        other = tmp_path / "refused"
        assert main(["run", str(SMOKE), "--run-dir", str(other), *start, "--set", bad]) == 2
        assert why in capsys.readouterr().err and not other.exists()


def test_the_report_says_a_from_stage_run_never_ran_the_stages_before_it(
    tmp_path, smoke_stage_checkpoint
):
    from curriculum.experiments.report import stage_ends_markdown
    from curriculum.experiments.run_groups import RunRecord

    target = tmp_path / "target"
    args = ["run", str(SMOKE), "--run-dir", str(target), "--from-stage", "full_acceleration"]
    assert main([*args, "--init", str(smoke_stage_checkpoint)]) == 0
    record = RunRecord("part", target, load_config(target / "config.yaml"), seed=0)
    rows = {row.split(" | ")[1]: row for row in stage_ends_markdown({"part": [record]})[2:]}
    assert "not run" in rows["fixed_speed"] and "0 of 0" not in rows["fixed_speed"]
    assert "not run" not in rows["full_acceleration"]
