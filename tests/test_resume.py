"""Crash and resume: what a checkpoint restores, stop signals, kills, leftover files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from run_helpers import KILLED_IN_SAMPLED_SPEED, SMOKE, crash_in, crashed_run, final_metrics

from curriculum.checkpoint import load_checkpoint
from curriculum.cli import main
from curriculum.config import ConfigError, load_config, parse_config
from curriculum.runner import Run
from curriculum.stage_env import stage_controller


def test_a_resumed_stage_keeps_its_actor_frozen_until_the_same_step(tmp_path, monkeypatch, smoke):
    data = smoke.data(2)
    data["stages"][1].update(max_steps=1200, min_steps=600, criteria=[])
    data["stages"][1].setdefault("entry", {})["freeze_actor_steps"] = 600
    # dies after the stage's first evaluation, while the actor is frozen
    crashed_run(parse_config(data), tmp_path / "run", crash_in("sampled_speed"))
    resumed = Run.from_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")
    seen = []  # (stage steps before the iteration, actor frozen)
    iteration = resumed.trainer.iteration

    def spy():
        seen.append((resumed.trainer.env_steps - resumed.stage_start, resumed.agent.freeze_actor))
        return iteration()

    monkeypatch.setattr(resumed.trainer, "iteration", spy)
    assert resumed.train() == "finished"
    assert 0 < seen[0][0] < 600 and seen[0][1]  # resumed mid-stage, still frozen
    assert [held for _, held in seen] == [steps < 600 for steps, _ in seen]
    assert not seen[-1][1]


class _NullWriter:
    def add_scalar(self, *a, **k):
        pass

    def add_text(self, *a, **k):
        pass


def test_resume_after_crash_restores_stage_and_counters(tmp_path):
    run_dir = tmp_path / "run"
    # dies mid-stage, after the stage's first evaluation
    crashed_run(load_config(SMOKE), run_dir, crash_in("fixed_speed"))
    saved = load_checkpoint(run_dir / "checkpoints" / "latest.pt")
    state = json.loads((run_dir / "state.json").read_text())
    assert saved["stage_name"] == "fixed_speed" == state["stage"] and saved["stage_entered"]

    resumed = Run.from_checkpoint(run_dir / "checkpoints" / "latest.pt")
    assert resumed.stage.name == "fixed_speed"
    assert resumed.trainer.env_steps == saved["trainer"]["env_steps"] == state["env_steps"]
    assert resumed.agent.num_updates == saved["agent"]["num_updates"] > 0
    assert len(resumed.buffer) == saved["buffer"]["size"]
    assert resumed.scheduler.history == saved["scheduler"]["history"] != []
    assert resumed.next_eval == saved["next_eval"]
    # Where the time went is kept across the resume, and its parts sum to no more than it.
    spent = state["time_s"]
    assert resumed.time_spent == saved["time_spent"] == spent
    assert min(spent[k] for k in ("collecting", "learning", "evaluating")) > 0
    assert sum(spent.values()) <= state["elapsed_s"] == saved["elapsed"]
    assert resumed.train() == "finished"
    for name in ("fixed_speed", "sampled_speed", "masked_acceleration", "full_acceleration"):
        load_checkpoint(run_dir / "checkpoints" / f"{name}.pt")
    final = json.loads((run_dir / "state.json").read_text())
    assert all(final["time_s"][k] > spent[k] for k in spent)  # three stages entered since
    # The run's last evaluation counts in its time: elapsed_s is taken after it.
    assert sum(final["time_s"].values()) <= final["elapsed_s"]
    assert final["elapsed_s"] == load_checkpoint(run_dir / "checkpoints" / "latest.pt")["elapsed"]


def test_a_resumed_stage_is_not_entered_again_nor_its_reductions_redone(tmp_path, monkeypatch):
    """Resumed inside its last stage, a run must neither enter that stage again (clear or
    relabel the buffer, warm-start the actor once more) nor let the agent's one-off
    reductions, due at every iteration here, replace the noise and tau the stage sets."""
    text = (
        SMOKE.read_text()
        .replace(
            "  min_gradient_steps: 50\n",
            "  min_gradient_steps: 50\n"
            "  noise_reduction: {reward_threshold: -1.0e9, value: 0.001}\n"
            "  tau_reduction: {reward_threshold: -1.0e9, min_steps: 0, value: 1.0e-4}\n",
        )
        .replace(
            "    learner: {reward_offset: 20}\n",
            "    learner: {reward_offset: 20, tau: 0.004, exploration_noise: 0.07}\n",
        )  # fmt: skip
    )
    path = tmp_path / "own.yaml"
    path.write_text(text)
    run_dir = tmp_path / "run"
    run = crashed_run(load_config(path), run_dir, crash_in("full_acceleration"))
    assert (run.agent.exploration_noise, run.agent.tau) == (0.07, 0.004)
    saved = load_checkpoint(run_dir / "checkpoints" / "latest.pt")
    resumed = Run.from_checkpoint(run_dir / "checkpoints" / "latest.pt")
    entries = []
    for name in ("clear", "relabel"):
        monkeypatch.setattr(resumed.buffer, name, lambda *a, name=name: entries.append(name))
    monkeypatch.setattr(resumed.entry, "_warm_start", lambda *a: entries.append("warm start"))
    sizes = []
    iteration = resumed.trainer.iteration

    def first_size_then_iterate():
        sizes.append(len(resumed.buffer))
        return iteration()

    monkeypatch.setattr(resumed.trainer, "iteration", first_size_then_iterate)
    assert resumed.train() == "finished"
    assert entries == []
    assert sizes[0] == saved["buffer"]["size"]
    assert resumed.trainer.iterations > saved["trainer"]["iterations"]  # it did train on
    assert (resumed.agent.exploration_noise, resumed.agent.tau) == (0.07, 0.004)


def test_a_resumed_stage_pulls_td3_bc_towards_the_speed_controller(tmp_path, monkeypatch):
    """bc.reference is rebuilt from the config, not the checkpoint: a run resumed in the
    stage must pull gas and brake towards the controller as the uninterrupted one does."""
    config = load_config(SMOKE)
    assert config.stages[3].bc.reference == "speed_controller"
    run_dir = tmp_path / "run"
    # after the stage's entry evaluation, checkpointed
    crashed_run(config, run_dir, crash_in("full_acceleration"))
    resumed = Run.from_checkpoint(run_dir / "checkpoints" / "latest.pt")
    assert resumed.stage.name == "full_acceleration" and resumed.trainer.bc_reference is None
    batches = []
    update = resumed.agent.update

    def spy(batch):
        batches.append(batch)
        return update(batch)

    monkeypatch.setattr(resumed.agent, "update", spy)
    assert resumed.train() == "finished"
    assert batches and all(b.bc_action is not None for b in batches)
    b = batches[-1]
    task = config.stages[3].task_config(config.layout)
    wheel = task.wheel_speed(b.obs[:, 2])
    gas, brake = stage_controller(config.stages[3]).gas_brake(wheel, 74.2424)  # speed_n 0.5
    torch.testing.assert_close(b.bc_action[:, 1:], torch.stack([gas, brake], -1), atol=1e-5, rtol=0)
    torch.testing.assert_close(b.bc_action[:, 0], b.action[:, 0])  # steering: the stored one
    assert not torch.allclose(b.bc_action, b.action)


def test_td3_bc_on_the_entry_policy_pulls_towards_the_stages_start_through_a_resume(tmp_path):
    # bc.reference: entry_policy. The anchor is the actor the entry evaluation drove (after the
    # warm start); it is kept in the checkpoint, so a resumed stage keeps the same one.
    path = tmp_path / "anchored.yaml"
    path.write_text(
        SMOKE.read_text().replace("reference: speed_controller}", "reference: entry_policy}")
    )
    config = load_config(path)
    run_dir = tmp_path / "run"
    crashed_run(config, run_dir, crash_in("full_acceleration"))
    checkpoints = run_dir / "checkpoints"
    entry = load_checkpoint(checkpoints / "full_acceleration.entry.pt")["agent"]
    assert load_checkpoint(checkpoints / "masked_acceleration.pt")["agent"]["bc_anchor"] is None
    resumed = Run.from_checkpoint(checkpoints / "latest.pt")
    assert resumed.train() == "finished"
    final = load_checkpoint(checkpoints / "full_acceleration.pt")["agent"]
    assert final["bc_anchor"].keys() == entry["actor"].keys()
    assert all(torch.equal(final["bc_anchor"][k], entry["actor"][k]) for k in entry["actor"])
    assert not all(torch.equal(final["actor"][k], entry["actor"][k]) for k in entry["actor"])
    bad = tmp_path / "bad.yaml"
    bad.write_text(path.read_text().replace("bc: {alpha: 2.5, ", "bc: {"))
    with pytest.raises(ConfigError, match=r"bc\.alpha: required key missing"):
        load_config(bad)


def test_state_json_is_never_ahead_of_latest_pt(tmp_path, monkeypatch):
    # A kill between the two writes must leave state.json saying no more than a resume will
    # start from. The resume drill once caught state.json at 52,920 env steps over a latest.pt
    # at 47,889: state.json had been written first.
    seen = []
    write_state = Run._write_state

    def checked(self, error=None):
        latest = self.dir / "checkpoints" / "latest.pt"
        if latest.exists():
            seen.append((self.trainer.env_steps, load_checkpoint(latest)["trainer"]["env_steps"]))
        write_state(self, error)

    monkeypatch.setattr(Run, "_write_state", checked)
    run = Run(load_config(SMOKE), tmp_path / "run")
    run.create()
    assert run.train() == "finished"
    assert len(seen) >= 8 and all(state == saved for state, saved in seen)


def test_sigkill_then_resume(tmp_path):
    run_dir = tmp_path / "killed"
    killed = subprocess.run(
        [sys.executable, "-c", KILLED_IN_SAMPLED_SPEED, str(SMOKE), str(run_dir)],
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    latest = run_dir / "checkpoints" / "latest.pt"
    saved = load_checkpoint(latest)  # the last complete checkpoint loads
    assert (saved["stage_name"], saved["stage_entered"]) == ("sampled_speed", False)
    assert main(["resume", str(run_dir)]) == 0
    state = json.loads((run_dir / "state.json").read_text())
    assert state["status"] == "finished"
    assert len(state["completed_stages"]) == 4
    assert not list((run_dir / "checkpoints").glob(".*.tmp"))
    # and it ends as the run that was never killed: every metric, every evaluation.
    whole = tmp_path / "whole"
    assert main(["run", str(SMOKE), "--run-dir", str(whole)]) == 0
    resumed, uninterrupted = final_metrics(run_dir), final_metrics(whole)
    assert len(resumed) == 5 and resumed.keys() == uninterrupted.keys()
    for name in resumed:
        assert resumed[name] == uninterrupted[name], name


def test_taking_a_run_dir_removes_what_a_killed_checkpoint_write_left(tmp_path):
    # What a SIGKILL inside _atomic_write leaves; whoever takes the run dir's lock next (here
    # `curriculum resume`) deletes it.
    run_dir = tmp_path / "run"
    crashed_run(load_config(SMOKE), run_dir, crash_in("fixed_speed"))
    left = [run_dir / "checkpoints" / ".latest.pt.x1y2.tmp", run_dir / ".state.json.a.tmp"]
    for path in left:
        path.write_bytes(b"half a checkpoint")
    kept = run_dir / "eval" / "notes.tmp"  # not a temporary file of ours: left alone
    kept.parent.mkdir(exist_ok=True)
    kept.write_text("mine")
    assert main(["resume", str(run_dir)]) == 0
    assert not any(path.exists() for path in left) and kept.exists()
    assert load_checkpoint(run_dir / "checkpoints" / "latest.pt")["status"] == "finished"


def test_taking_a_run_dir_keeps_a_live_writers_temporary_file(tmp_path, monkeypatch):
    # `curriculum eval RUN --json RUN/x.json` and the report's caches write into a run dir
    # without its lock; a run that takes the lock meanwhile must not delete their file.
    from curriculum import checkpoint
    from curriculum.run_dir import run_lock

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    dead, live = int(gone.stdout), os.getpid()
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    killed = run_dir / f".latest.pt.{dead}.k3j2.tmp"
    writing = run_dir / "eval" / f".final_test.json.{live}.q9w8.tmp"
    writing.parent.mkdir()
    for path in (killed, writing):
        path.write_text("half")
    with run_lock(run_dir):
        assert writing.exists() and not killed.exists()
    # and what _atomic_write names its files, which the writer itself renames away
    seen = []
    monkeypatch.setattr(checkpoint.os, "replace", lambda a, b: seen.append(Path(a).name))
    checkpoint.write_json(run_dir / "x.json", {})
    assert seen[0].startswith(f".x.json.{live}.") and checkpoint._writer_alive(seen[0])
    for name in seen:
        (run_dir / name).unlink()


def test_resume_refuses_a_changed_config(tmp_path, capsys):
    run_dir = tmp_path / "run"
    crashed_run(load_config(SMOKE), run_dir, crash_in("fixed_speed"))
    changed = tmp_path / "changed.yaml"
    changed.write_text(SMOKE.read_text().replace("batch_size: 64", "batch_size: 32"))
    assert main(["resume", str(run_dir), "--config", str(changed)]) == 2
    err = capsys.readouterr().err
    assert "agent.batch_size: saved 64 -> given 32" in err and "--force" in err
    assert main(["run", str(SMOKE), "--run-dir", str(run_dir), "--resume"]) == 0


def test_ctrl_c_writes_a_checkpoint_and_resumes(tmp_path):
    run_dir = tmp_path / "run"
    calls = []

    def interrupt(info):
        calls.append(info["env_steps"])
        if len(calls) == 3:
            raise KeyboardInterrupt

    run = Run(load_config(SMOKE), run_dir, progress=interrupt)
    run.create()
    with pytest.raises(KeyboardInterrupt):
        run.train()
    saved = load_checkpoint(run_dir / "checkpoints" / "latest.pt")
    assert saved["status"] == "interrupted"
    assert saved["trainer"]["env_steps"] == calls[-1]  # written at the moment of the Ctrl-C
    assert json.loads((run_dir / "state.json").read_text())["status"] == "interrupted"
    assert main(["resume", str(run_dir)]) == 0
    assert json.loads((run_dir / "state.json").read_text())["status"] == "finished"


def test_sigterm_inside_a_replay_write_stops_at_the_next_safe_point(tmp_path, monkeypatch):
    # Sent after a write linked its rows but before it counted them: raised there, the
    # checkpoint would hold links past the buffer's end, and the run could not resume.
    run = Run(load_config(SMOKE), tmp_path / "run")
    link, calls = run.buffer._link, []

    def link_then_sigterm(*args):
        link(*args)
        calls.append(1)
        if len(calls) == 150:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(run.buffer, "_link", link_then_sigterm)
    run.create()
    with pytest.raises(KeyboardInterrupt):
        run.train()
    saved = load_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")
    assert saved["status"] == "interrupted"
    assert saved["buffer"]["size"] == saved["trainer"]["env_steps"] > 150  # every row counted
    resumed = Run.from_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")
    assert len(resumed.buffer) == saved["buffer"]["size"]
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler was put back
