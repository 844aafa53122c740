"""How closely an exported policy (``curriculum export``) acts and drives as its checkpoint.

Exports a run's (or checkpoint's) policy into ``--out``, then prints (1) the exported
TorchScript and ONNX files' largest action difference from the checkpoint's policy on
observations from its own episodes (the export's check), and (2) the metrics of the checkpoint
and of each exported file on the same held-out test tracks, with every difference, beside the
checkpoint's own metrics with each track driven alone (float rounding in a batch of 1).

    python benchmarks/export_agreement.py runs/full_seed0 --out /tmp/full-export
    python benchmarks/export_agreement.py /tmp/smoke --out /tmp/smoke-export --episodes 10
"""

from __future__ import annotations

import argparse
import json
import time

from curriculum.evaluate import EvalTarget, held_out_tracks, open_checkpoint
from curriculum.export import CHECK_OBSERVATIONS, export_checkpoint
from curriculum.exported import FILES
from tasks.metrics import compute_metrics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", help="run directory or checkpoint")
    parser.add_argument("--out", required=True, help="export directory to write")
    parser.add_argument("--stage")
    parser.add_argument("--best", action="store_true")
    parser.add_argument("--episodes", type=int, default=10, help="test tracks to drive")
    parser.add_argument("--observations", type=int, default=CHECK_OBSERVATIONS)
    args = parser.parse_args()

    start = time.perf_counter()
    checkpoint = open_checkpoint(args.source, args.stage, args.best)
    sidecar = export_checkpoint(checkpoint, args.out, best=args.best, check=args.observations)
    print(
        f"exported {checkpoint.path} [{checkpoint.stage.name}] in "
        f"{time.perf_counter() - start:.1f} s"
    )
    print(json.dumps(sidecar["check"], indent=1))

    seeds = held_out_tracks(args.episodes)
    target = EvalTarget.open(args.source, stage=args.stage, best=args.best)
    reference, _ = target.evaluate(seeds)
    # The checkpoint's own rounding: torch sums a batch of 1 in another order than one of 10,
    # so its laps driven one track at a time differ from its laps driven side by side.
    alone = compute_metrics([e for seed in seeds for e in target.evaluate([seed])[1]])
    drivers = {"checkpoint, each track alone": alone}
    for fmt, name in FILES.items():
        drivers[fmt] = EvalTarget.open(f"{args.out}/{name}").evaluate(seeds)[0]
    for label, metrics in drivers.items():
        differ = {
            k: (reference[k], v)
            for k, v in metrics.items()
            if k != "per_episode" and v != reference[k]
        }
        episodes = sum(
            a != b for a, b in zip(reference["per_episode"], metrics["per_episode"], strict=True)
        )
        print(
            f"{label} on tracks {seeds[0]}..{seeds[-1]}: "
            f"{len(differ)} metrics differ, {episodes} of {len(seeds)} episodes differ"
        )
        for k, (a, b) in differ.items():
            print(f"  {k}: checkpoint {a!r}, {label} {b!r}, difference {b - a:+.3g}")
    print("checkpoint:", json.dumps({k: v for k, v in reference.items() if k != "per_episode"}))


if __name__ == "__main__":
    main()
