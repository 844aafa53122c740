"""Resume drill: SIGKILL a curriculum run at random moments, resume it each time, check the end.

    python benchmarks/resume_drill.py configs/full.yaml --kills 3 --seed 0

Starts `curriculum run CONFIG --run-dir DIR`, and at each of ``--kills`` moments drawn uniformly
over the expected run time (``--expected-s``, by default the config's total budget at the
throughput measured on this machine) sends SIGKILL to the whole process group, then continues
at once with `curriculum resume DIR`. After the last resume finishes it checks that state.json says
finished with every stage completed, that every file under checkpoints/ loads and that
every stage has its eval JSON. Prints one JSON object with what happened; exit status 1 if a
check failed.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from curriculum.checkpoint import load_checkpoint
from curriculum.config import load_config
from curriculum.runner import Run

STEPS_PER_S = 250.0  # this machine's full.yaml throughput, another job beside it


def spawn(args: list[str], log) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "curriculum.cli", *args]
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("config", type=Path)
    p.add_argument("--kills", type=int, default=3)
    p.add_argument("--seed", type=int, default=0, help="seeds the run and the kill moments")
    p.add_argument("--run-dir", type=Path, default=None)
    p.add_argument("--expected-s", type=float, default=None)
    args = p.parse_args()

    config = load_config(args.config)
    run_dir = args.run_dir or Path("runs") / f"{config.name}_drill_seed{args.seed}"
    budget = sum(s.max_steps for s in config.stages)
    expected = args.expected_s or budget / STEPS_PER_S
    rng = np.random.default_rng(args.seed)
    # Moments on the drill's wall clock, spread over the run's expected length; every kill
    # also costs the work since the last checkpoint, so the run ends after the last one.
    moments = np.sort(rng.uniform(0.05, 0.9, size=args.kills)) * expected

    log = open(run_dir.with_suffix(".log"), "ab")  # noqa: SIM115 (held for all children)
    events = []
    start = time.perf_counter()
    proc = spawn(
        ["run", str(args.config), "--run-dir", str(run_dir), "--seed", str(args.seed),
         "--overwrite"], log,
    )  # fmt: skip
    for moment in moments:
        try:
            proc.wait(timeout=max(moment - (time.perf_counter() - start), 0.0))
            events.append({"kill_at_s": None, "note": "run ended before this kill"})
            break
        except subprocess.TimeoutExpired:
            pass
        state = json.loads((run_dir / "state.json").read_text())
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        events.append({
            "kill_at_s": round(time.perf_counter() - start, 1),
            "stage": state["stage"],
            "env_steps_in_state_json": state["env_steps"],
        })  # fmt: skip
        latest = load_checkpoint(run_dir / "checkpoints" / "latest.pt")
        events[-1]["resumes_from_env_steps"] = latest["trainer"]["env_steps"]
        events[-1]["resumes_in_stage"] = latest["stage_name"]
        proc = spawn(["resume", str(run_dir)], log)
    rc = proc.wait()
    wall = time.perf_counter() - start

    problems = []
    if rc != 0:
        problems.append(f"last resume exited with {rc}")
    state = json.loads((run_dir / "state.json").read_text())
    done = [c["stage"] for c in state["completed_stages"]]
    if state["status"] != "finished":
        problems.append(f"status is {state['status']}")
    if done != [s.name for s in config.stages]:
        problems.append(f"completed stages {done}")
    loaded = []
    for ckpt in sorted((run_dir / "checkpoints").glob("*.pt")):
        try:
            Run.from_checkpoint(ckpt, run_dir=run_dir)
            loaded.append(ckpt.name)
        except Exception as e:  # report every failure, not just the first
            problems.append(f"{ckpt.name}: {e}")
    for s in config.stages:
        if not (run_dir / "eval" / f"{s.name}.json").is_file():
            problems.append(f"no eval/{s.name}.json")
    report = {
        "config": str(args.config),
        "run_dir": str(run_dir),
        "kills": events,
        "wall_s": round(wall, 1),
        "status": state["status"],
        "completed_stages": done,
        "env_steps": state["env_steps"],
        "checkpoints_loaded": loaded,
        "problems": problems,
    }
    print(json.dumps(report, indent=2))
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
