"""Helpers shared by the single-run tests: the smoke config's path, crashes injected into a run,
and comparisons of what two runs wrote."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest
import torch

from curriculum.config import StageConfig
from curriculum.runner import Run

ROOT = Path(__file__).resolve().parents[1]


SMOKE = ROOT / "configs" / "smoke.yaml"


SMOKE_BC = "    bc: {alpha: 2.5, reference: speed_controller}\n"  # its last stage's TD3+BC line


class Crash(Exception):
    pass


def crash_in(stage_name):
    """A progress callback that dies once `stage_name` has been evaluated once."""

    def progress(info):
        if (
            info["stage"] == stage_name
            and info["last_eval"]
            and info["last_eval"]["stage"] == stage_name
        ):
            raise Crash

    return progress


def crashed_run(config, run_dir, progress) -> Run:
    """A new run of ``config`` in ``run_dir``, trained until ``progress`` raises Crash."""
    run = Run(config, run_dir, progress=progress)
    run.create()
    with pytest.raises(Crash):
        run.train()
    return run


def crash_in_first_iteration(stage_name):
    def progress(info):
        if info["stage"] == stage_name:
            raise Crash

    return progress


# Killed from inside, with SIGKILL (no handler, no clean-up), in sampled_speed's first
# iteration: latest.pt is the one written between the first two stages, from which a resume
# enters sampled_speed as the uninterrupted run did. (A kill inside a stage is resumed too, but
# the episodes then in progress start afresh: docs/architecture.md, "What a resume restores".)
KILLED_IN_SAMPLED_SPEED = """
import os, signal, sys
from curriculum.config import load_config
from curriculum.runner import Run

def progress(info):
    if info["stage"] == "sampled_speed":
        os.kill(os.getpid(), signal.SIGKILL)

run = Run(load_config(sys.argv[1]), sys.argv[2], progress=progress)
run.create()
run.train()
"""


WALL_CLOCK = {"elapsed_s", "time_s", "collect_s", "learn_s"}


def without(data, keys):
    """A run's JSON less the fields named ``keys``, at any depth."""
    if isinstance(data, dict):
        return {k: without(v, keys) for k, v in data.items() if k not in keys}
    if isinstance(data, list):
        return [without(v, keys) for v in data]
    return data


def without_wall_clock(data):
    """A run's JSON less its wall-clock fields: what a resumed run must repeat exactly."""
    return without(data, WALL_CLOCK)


def final_metrics(run_dir: Path, keys=WALL_CLOCK) -> dict[str, object]:
    """state.json and every eval/<stage>.json, less ``keys`` (the wall-clock fields)."""
    files = [run_dir / "state.json", *sorted((run_dir / "eval").glob("*.json"))]
    return {f.name: without(json.loads(f.read_text()), keys) for f in files}


def state_tensors(state, prefix: str = "") -> dict[str, torch.Tensor]:
    """Every tensor in a nested state dict (dicts, lists, tuples), by its dotted path."""
    items = state.items() if isinstance(state, dict) else enumerate(state)
    found = {}
    for key, value in items:
        if isinstance(value, torch.Tensor):
            found[f"{prefix}{key}"] = value
        elif isinstance(value, dict | list | tuple):
            found |= state_tensors(value, f"{prefix}{key}.")
    return found


def make_stage(**kw) -> StageConfig:
    """A StageConfig with a name, kind, budget and one CTE criterion, changed by ``kw``."""
    base = dict(
        name="s",
        kind="fixed_speed",
        max_steps=1000,
        criteria=[{"metric": "avg_cte", "op": "<=", "value": 0.5}],
    )
    base.update(kw)
    return StageConfig(**base)


def speed_command_smoke(tmp_path) -> Path:
    """The smoke config with its last stage's gas and brake as speed commands."""
    text = (
        SMOKE.read_text()
        .replace(
            SMOKE_BC,
            "    bc: {alpha: 2.5, reference: speed_controller, actions: steer}\n"
            "    speed_command: {rate: 3, leak: 0.1, speed_range: [30, 90]}\n",
        )
        .replace(
            "    learner: {reward_offset: 20}\n",
            "    learner:\n      reward_offset: 20\n"
            "      exploration_noise_scale: [1, 3, 3]\n"
            "      exploration_noise_correlation: [0, 0.98, 0.98]\n"
            "      actor_preactivation: 0.001\n",
        )
    )
    path = tmp_path / "command.yaml"
    path.write_text(text)
    return path


def sigterm_after_first_evaluation(state_file: Path, timeout_s: float = 600) -> threading.Thread:
    """A started thread that sends this process SIGTERM (a scheduler's ``kill``) once
    ``state_file`` (a run's state.json) records an evaluation; join it after the stop."""

    def kill_after_first_eval() -> None:
        deadline = time.monotonic() + timeout_s  # a loaded machine can starve the niced task
        while time.monotonic() < deadline:
            if state_file.is_file() and json.loads(state_file.read_text())["last_eval"]:
                os.kill(os.getpid(), signal.SIGTERM)
                return
            time.sleep(0.2)

    killer = threading.Thread(target=kill_after_first_eval, daemon=True)
    killer.start()
    return killer
