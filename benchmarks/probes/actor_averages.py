"""Would an average of the actor's recent weights drive better than the actor itself? The
lap-time stage's evaluations swing between fast laps far off the line and slow laps near it.

    python benchmarks/probes/actor_averages.py configs/full.yaml --seed 7 \
        --init runs/full_seed7/checkpoints/masked_acceleration.pt --run-dir /tmp/avg_s7 \
        --horizons 3000 10000

Trains the config's last stage as ``curriculum run CONFIG --seed N --from-stage <last>
--init INIT`` does (which repeats the whole run's last stage exactly), while keeping
exponential moving averages of the actor's weights, one per horizon (in gradient steps: each
update moves the average 1/horizon of the way to the actor), from the stage's first actor
update on. At each of the stage's evaluations it also evaluates every average on the same
evaluation tracks and appends one JSON line to ``<run-dir>.averages.jsonl``. Training is
untouched: the run's own history is the table run's to the last digit.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import torch

import curriculum.stage_eval as stage_eval
from agents.td3 import TD3
from curriculum.cli import main as cli_main
from curriculum.config import load_config

KEYS = ("mean_lap_time_s", "avg_cte", "max_cte", "off_road_episodes", "avg_reward_per_step")


def _summary(metrics: dict[str, Any]) -> dict[str, Any]:
    return {k: metrics[k] for k in KEYS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", type=Path)
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--init", type=Path, required=True, help="the previous stage's .pt")
    parser.add_argument("--run-dir", type=Path, required=True)
    parser.add_argument("--horizons", type=int, nargs="+", default=[3000, 10000])
    args = parser.parse_args()
    last = load_config(args.config).stages[-1]
    out = args.run_dir.with_name(args.run_dir.name + ".averages.jsonl")
    averages: dict[int, list[torch.Tensor]] = {}

    update = TD3.update

    def averaging_update(self: TD3, batch: Any) -> dict[str, float | None]:
        result = update(self, batch)
        if not self.freeze_actor and self.learn_mask and any(self.learn_mask):
            params = [p.detach() for p in self.actor.parameters()]
            with torch.no_grad():
                for h in args.horizons:
                    if h not in averages:
                        averages[h] = [p.clone() for p in params]
                    else:
                        torch._foreach_lerp_(averages[h], params, 1.0 / h)
        return result

    evaluate_agent = stage_eval.evaluate_agent

    def evaluating_averages(agent: TD3, stage: Any, layout: Any, seeds: list[int], **kw: Any):
        metrics, episodes = evaluate_agent(agent, stage, layout, seeds, **kw)
        if stage.name != last.name:
            return metrics, episodes
        row: dict[str, Any] = {"gradient_steps": agent.num_updates, "online": _summary(metrics)}
        own = [p.detach().clone() for p in agent.actor.parameters()]
        try:
            for h, weights in averages.items():
                with torch.no_grad():
                    torch._foreach_copy_(list(agent.actor.parameters()), weights)
                row[f"ema{h}"] = _summary(evaluate_agent(agent, stage, layout, seeds)[0])
        finally:
            with torch.no_grad():
                torch._foreach_copy_(list(agent.actor.parameters()), own)
        with out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        return metrics, episodes

    TD3.update = averaging_update
    stage_eval.evaluate_agent = evaluating_averages
    cli_main(
        ["run", str(args.config), "--seed", str(args.seed), "--run-dir", str(args.run_dir),
         "--from-stage", last.name, "--init", str(args.init)]
    )  # fmt: skip


if __name__ == "__main__":
    main()
