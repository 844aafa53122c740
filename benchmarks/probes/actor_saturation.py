"""How far into its tanh an actor is, at the states its replay buffer holds.

    python benchmarks/probes/actor_saturation.py runs/sampled_speed/checkpoints/latest.pt

For each checkpoint: per action output, the median |pre-tanh activation| over the stored
states and the fraction of them where |tanh| > 0.99. Where the tanh is flat its slope, and
with it every gradient the critics send the actor, is ~0 (tanh'(3) = 0.01, tanh'(10) = 8e-9),
so an actor far into it cannot be trained back out (why `agent.actor_preactivation` exists).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from curriculum.runner import Run


def probe(path: Path) -> str:
    run = Run.from_checkpoint(path, run_dir=path.parent.parent)
    agent, obs = run.agent, run.buffer.stored().obs
    with torch.no_grad():
        pre = agent.pre_activation(obs)  # (n, act_dim)
    median = pre.abs().median(dim=0).values.tolist()
    flat = (pre.tanh().abs() > 0.99).float().mean(dim=0).tolist()
    outputs = ", ".join(
        f"output {i}: median |pre| {m:.3g}, {f:.0%} with |tanh| > 0.99"
        for i, (m, f) in enumerate(zip(median, flat, strict=True))
    )
    return f"{path}  {len(obs)} states; {outputs}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", type=Path, nargs="+")
    args = parser.parse_args()
    for path in args.checkpoints:
        print(probe(path))


if __name__ == "__main__":
    main()
