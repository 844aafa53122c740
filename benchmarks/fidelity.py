"""How faithful PathFollowing-v0 is to the authors' environment: trace replays and actors.

    PAPER_ACTORS_DIR=DIR python benchmarks/fidelity.py    # about two minutes on 2 cores

Prints markdown for docs/results.md:
- every trace in tests/data/ (described in its README) replayed under both segment rules: initial
  observation, observations within 1e-5, rewards within 1e-6 (relative) on the steps whose
  observation and the 19 before it matched, and the step each episode ended on;
- the authors' published actors on tracks 0-9: fixed speed; sampled speed at Table 2's
  recorded speeds and on uniform draws; gas/brake;
- the sampled actor's average CTE against speed (tracks 0-2, first 600 steps), beside the
  figures measured in the authors' own environment.

The actors are not in the repository (tests/data/README.md): ``--actors`` or
``PAPER_ACTORS_DIR`` names their folder; without it only the trace table is printed.
"""

from __future__ import annotations

import argparse
import functools
import os
from pathlib import Path

import numpy as np

from agents.pretrained import as_policy, load_paper_actor
from tasks.evaluation import evaluate, make_env
from tasks.metrics import compute_metrics
from tasks.traces import TABLE2_SPEEDS, load_traces, replay

TRACES = Path(__file__).resolve().parents[1] / "tests" / "data"
# The sampled actor's average CTE in the authors' own env, tracks 0-2, first 600 steps.
AUTHORS_PROFILE = {12: "1.32-1.39", 25: "1.54-1.57", 40: "0.67-0.78", 50: "0.11-0.16",
                   65: "0.99-1.05", 78: "1.02-1.26"}  # fmt: skip


def trace_table(directory: Path) -> None:
    traces = load_traces(directory)
    print(
        "| trace | steps | initial obs | obs within 1e-5 | rewards within 1e-6 where the obs "
        "and the 19 before matched | episode end, ours / recorded | obs, `nearest` rule |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")  # fmt: skip
    total = {"paper": [0, 0], "nearest": [0, 0]}
    for t in traces:
        paper, nearest = replay(t), replay(t, segment_rule="nearest")
        for rule, r in (("paper", paper), ("nearest", nearest)):
            total[rule][0] += int(r.obs_match.sum())
            total[rule][1] += len(r.obs_match)
        good, eligible = paper.eligible_rewards_matched
        end = "-" if paper.end_step is None else paper.end_step
        recorded = "-" if paper.recorded_end_step is None else paper.recorded_end_step
        print(
            f"| {t.key} | {len(t.actions):,} | {'same' if paper.initial_obs_match else 'differs'}"
            f" | {paper.obs_fraction:.1%} | {good:,} of {eligible:,} | {end} / {recorded} | "
            f"{nearest.obs_fraction:.1%} |"
        )
    (m, n), (mn, nn) = total["paper"], total["nearest"]
    print(f"| all | {n:,} | | {m / n:.2%} | | | {mn / nn:.2%} |")
    print("\n(-: the recording stops before the episode ends)")


def actor_rows(actors: Path) -> None:
    uniform = np.random.default_rng(0).uniform(10, 80, size=10)
    rows = [
        ("fixed speed, 50 rad/s", "fixed_speed", "fixed", None),
        ("sampled, Table 2's 10 speeds", "sampled_speed", "sampled", TABLE2_SPEEDS),
        ("sampled, 10 uniform draws from [10, 80]", "sampled_speed", "sampled", uniform),
        ("gas/brake", "acceleration", "acceleration", None),
    ]
    print("| actor | avg CTE | CTE variance | reward/step | off road | avg CTE, `nearest` rule |")
    print("| --- | --- | --- | --- | --- | --- |")
    for label, name, mode, speeds in rows:
        policy = as_policy(load_paper_actor(actors / f"{name}_actor.pth"))
        m = {}
        for rule in ("paper", "nearest"):
            env_fn = functools.partial(make_env, {"speed_mode": mode, "segment_rule": rule})
            m[rule] = compute_metrics(evaluate(policy, range(10), env_fn, speeds=speeds))
        p = m["paper"]
        print(
            f"| {label} | {p['avg_cte']:.3f} | {p['cte_variance']:.3f} | "
            f"{p['avg_reward_per_step']:.3f} | {p['off_road_episodes']}/10 | "
            f"{m['nearest']['avg_cte']:.3f} |"
        )


def speed_profile(actors: Path) -> None:
    policy = as_policy(load_paper_actor(actors / "sampled_speed_actor.pth"))
    print("| speed (rad/s) | authors' env | ours, per track 0 / 1 / 2 |")
    print("| --- | --- | --- |")
    for v in AUTHORS_PROFILE:
        env_fn = functools.partial(make_env, {"speed_mode": "sampled"}, max_episode_steps=600)
        episodes = evaluate(policy, range(3), env_fn, speeds=[v] * 3)
        ours = " / ".join(f"{np.abs(e.cte).mean():.2f}" for e in episodes)
        print(f"| {v} | {AUTHORS_PROFILE[v]} | {ours} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--traces", type=Path, default=TRACES, help="default: tests/data")
    parser.add_argument(
        "--actors",
        type=Path,
        default=os.environ.get("PAPER_ACTORS_DIR"),
        help="the folder of the published actors (default: $PAPER_ACTORS_DIR)",
    )
    args = parser.parse_args()
    print("## Trace replays\n")
    trace_table(args.traces)
    if args.actors is None:
        print("\n(no --actors or PAPER_ACTORS_DIR: the published actors' tables are left out)")
        return
    print("\n## Published actors, tracks 0-9\n")
    actor_rows(args.actors)
    print("\n## The sampled actor against speed (tracks 0-2, first 600 steps)\n")
    speed_profile(args.actors)


if __name__ == "__main__":
    main()
