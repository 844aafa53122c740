"""Which evaluation a finished run's last stage would hand over under other criteria.

A stage that runs its whole budget (``min_steps == max_steps``, as the lap-time stage does) trains
the same whatever its criteria; they only choose, with ``hand_over.weights: best``, the evaluation
whose weights it hands over. This replays that choice over the run's own evaluations
(``state.json``'s history), as ``curriculum.runner.Run._end_stage`` makes it: the first evaluation
with the highest ``selection_score``, unless the last one scores as high. Under
``hand_over.average_role: fallback`` the average was evaluated only where the actor missed the
criteria as run, so a wider criterion sees only those of its evaluations.

    python benchmarks/probes/hand_over_under.py RUN... --add max_cte '<=' 5

``--stage NAME`` replays an earlier stage instead, from the history its end-of-stage checkpoint
(``checkpoints/<stage>.pt``) keeps.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from curriculum.checkpoint import load_checkpoint
from curriculum.config import Criterion, StageConfig, load_config
from curriculum.scheduler import selection_score


def pick(history: list[dict], stage: StageConfig) -> dict:
    """The evaluation (metrics dict) ``hand_over.weights: best`` ends ``stage`` with. The
    actor's moving average's evaluations (``hand_over.average_role: fallback``) compete, but
    the stage ends on the actor's last."""
    scores = [selection_score(m, stage) for m in history]
    best = max(range(len(history)), key=lambda k: (scores[k], -k))
    last = max(k for k, m in enumerate(history) if m.get("policy") != "actor_average")
    return history[last] if scores[last] >= scores[best] else history[best]


def describe(m: dict) -> str:
    lap = m.get("mean_lap_time_s")
    lap = "no lap" if lap is None else f"{lap:.2f} s"
    who = " (the average)" if m.get("policy") == "actor_average" else ""
    return (
        f"{m['stage_steps']:>6,} steps{who}: {lap}, CTE {m['avg_cte']:.3f}, "
        f"max {m['max_cte']:.2f}, {m['off_road_episodes']} off road"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="finished run directories")
    parser.add_argument(
        "--add", nargs=3, action="append", default=[], metavar=("METRIC", "OP", "VALUE"),
        help="a criterion added to the stage's (repeatable)",
    )  # fmt: skip
    parser.add_argument("--stage", help="an earlier stage, from checkpoints/<stage>.pt")
    args = parser.parse_args()
    extra = [Criterion(metric=m, op=op, value=float(v)) for m, op, v in args.add]
    for run in args.runs:
        config = load_config(run / "config.yaml")
        if args.stage is None:
            stage = config.stages[-1]
            state = json.loads((run / "state.json").read_text())
        else:
            stages = {s.name: s for s in config.stages}
            if args.stage not in stages:
                raise SystemExit(f"{run}: no stage {args.stage!r} (it has {', '.join(stages)})")
            stage = stages[args.stage]
            try:  # load_checkpoint names a missing or unreadable file
                state = load_checkpoint(run / "checkpoints" / f"{stage.name}.pt")["scheduler"]
            except (FileNotFoundError, ValueError) as e:
                raise SystemExit(f"{e}; has the stage ended?") from None
        history = [h["metrics"] for h in state["history"]]
        if not history or history[-1].get("stage") != stage.name:
            raise SystemExit(f"{run}: its stage {stage.name} has not been evaluated")
        if stage.hand_over.confirm_episodes:
            # Other criteria would confirm other evaluations, on tracks the history lacks.
            raise SystemExit(
                f"{run}: its stage {stage.name} confirms would-be bests on more tracks "
                "(confirm_episodes); only a rerun can tell what other criteria hand over"
            )
        other = stage.model_copy(update={"criteria": [*stage.criteria, *extra]})
        print(f"{run} ({stage.name}):\n  as run:  {describe(pick(history, stage))}")
        print(f"  changed: {describe(pick(history, other))}")


if __name__ == "__main__":
    main()
