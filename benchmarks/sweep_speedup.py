"""Sweep wall time against the same seeds one after another, and a SIGKILL drill of the sweep.

    python benchmarks/sweep_speedup.py configs/fixed_speed.yaml --seeds 0-9 \
        --set stages.0.max_steps=4000

1. Runs every seed with `curriculum run CONFIG --seed N` one after another (the way without a
   sweep), then the same seeds with `curriculum sweep CONFIG --jobs 2`, and prints both wall
   times and their ratio (issue 17's goal: at most 0.6), and whether the two gave the same
   final test metrics seed for seed.
2. Unless ``--no-drill``: starts the sweep again into a fresh directory, SIGKILLs the driver's
   whole process group at ``--kill-at`` of the sequential time per seed times the seeds / 2
   (mid-sweep), starts it again, and checks that it completes, that every seed's final test
   metrics equal the uninterrupted sweep's, and that no seed finished before the kill was
   trained again (its final_test.json untouched).
Prints one JSON object; exit status 1 if a check failed.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from curriculum.experiments.sweep_plan import parse_seeds, plan_sweep


def cli(*args: str, log=subprocess.DEVNULL, wait: bool = True):
    cmd = [sys.executable, "-m", "curriculum.cli", *args]
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    if wait:
        proc.wait()
    return proc


def final_metrics(run_dir: Path) -> dict:
    data = json.loads((run_dir / "final_test.json").read_text())
    return {k: v for k, v in data.items() if k not in ("source",)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("config", type=Path)
    p.add_argument("--seeds", default="0-9")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--kill-at", type=float, default=0.5, help="fraction of the sweep's time")
    p.add_argument("--no-drill", action="store_true")
    p.add_argument("--work-dir", type=Path, default=None)
    args = p.parse_args()
    seeds = parse_seeds(args.seeds)
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="sweep_speedup_"))
    work.mkdir(parents=True, exist_ok=True)
    # One config file for both ways, the --set values applied, so they train the same thing.
    (task,) = plan_sweep(args.config, [seeds[0]], sets=args.sets, sweep_dir=work / "plan")
    config = work / "config.yaml"
    config.write_text(yaml.safe_dump(task.config.model_dump(mode="json"), sort_keys=False))
    out: dict = {"config": str(args.config), "sets": args.sets, "seeds": seeds, "work": str(work)}

    start = time.perf_counter()
    for seed in seeds:
        run_dir = work / "sequential" / f"seed{seed}"
        cli("run", str(config), "--seed", str(seed), "--run-dir", str(run_dir), "--overwrite")
        cli(
            "eval", str(run_dir), "--seed", "1000001000", "--json", str(run_dir / "final_test.json")
        )
    out["sequential_s"] = time.perf_counter() - start

    sweep_args = ("sweep", str(config), "--seeds", args.seeds, "--jobs", str(args.jobs))
    start = time.perf_counter()
    sweep_dir = work / "sweep"
    with open(work / "sweep.log", "w") as log:
        rc = cli(*sweep_args, "--sweep-dir", str(sweep_dir), log=log).returncode
    out["sweep_s"] = time.perf_counter() - start
    out["sweep_rc"] = rc
    out["ratio"] = out["sweep_s"] / out["sequential_s"]
    name = task.config.name
    same = [
        final_metrics(work / "sequential" / f"seed{s}")["avg_cte"]
        == final_metrics(sweep_dir / f"{name}_seed{s}")["avg_cte"]
        for s in seeds
    ]
    out["same_final_avg_cte_as_sequential"] = all(same)
    ok = rc == 0 and out["ratio"] <= 0.6

    if not args.no_drill:
        drill = work / "drill"
        with open(work / "drill.log", "w") as log:
            proc = cli(*sweep_args, "--sweep-dir", str(drill), log=log, wait=False)
            time.sleep(args.kill_at * out["sweep_s"])
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        done = {
            s: (drill / f"{name}_seed{s}" / "final_test.json").stat().st_mtime_ns
            for s in seeds
            if (drill / f"{name}_seed{s}" / "final_test.json").is_file()
        }
        out["finished_before_kill"] = sorted(done)
        time.sleep(5)  # Ray's orphaned workers exit within seconds; the run locks cover it
        with open(work / "drill_restart.log", "w") as log:
            rc2 = cli(*sweep_args, "--sweep-dir", str(drill), log=log).returncode
        out["restart_rc"] = rc2
        out["finished_seeds_untouched"] = all(
            (drill / f"{name}_seed{s}" / "final_test.json").stat().st_mtime_ns == t
            for s, t in done.items()
        )
        out["drill_same_as_sweep"] = all(
            final_metrics(drill / f"{name}_seed{s}") == final_metrics(sweep_dir / f"{name}_seed{s}")
            for s in seeds
        )
        ok = ok and rc2 == 0 and out["finished_seeds_untouched"] and out["drill_same_as_sweep"]
    print(json.dumps(out, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
