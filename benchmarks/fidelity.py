"""How faithful PathFollowing-v0 is to the authors' environment: trace replays and actors.

    python benchmarks/fidelity.py            # about two minutes on 2 cores

Prints markdown for docs/results.md:
- every trace in shared/paper_artifacts/traces/ replayed under both segment rules: initial
  observation, observations within 1e-5, rewards within 1e-6 (relative) on the steps whose
  observation and the 19 before it matched, and the step each episode ended on;
- the authors' published actors on tracks 0-9: fixed speed; sampled speed at Table 2's
  recorded speeds and on uniform draws; gas/brake;
- the sampled actor's average CTE against speed (tracks 0-2, first 600 steps), beside the
  figures REFERENCE.md gives for the authors' own environment.
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import numpy as np

from agents.pretrained import as_policy, load_paper_actor
from tasks.evaluation import evaluate, make_env
from tasks.metrics import compute_metrics
from tasks.traces import load_traces, replay

ARTIFACTS = Path(__file__).resolve().parents[2] / "shared" / "paper_artifacts"
TABLE2_SPEEDS = np.random.RandomState(0).uniform(10, 80, size=10)  # REFERENCE.md, Speed modes
# REFERENCE.md: the sampled actor's average CTE in the authors' env, tracks 0-2, 600 steps.
AUTHORS_PROFILE = {12: "1.32-1.39", 25: "1.54-1.57", 40: "0.67-0.78", 50: "0.11-0.16",
                   65: "0.99-1.05", 78: "1.02-1.26"}  # fmt: skip


def trace_table(artifacts: Path) -> None:
    traces = load_traces(artifacts / "traces")
    print("| trace | steps | rule | initial obs | obs matched | eligible rewards matched | "
          "ends (ours / recorded) |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for rule in ("paper", "nearest"):
        total = matched = 0
        for t in traces:
            r = replay(t, segment_rule=rule)
            good, eligible = r.eligible_rewards_matched
            total += len(r.obs_match)
            matched += int(r.obs_match.sum())
            print(
                f"| {t.key} | {len(t.actions)} | {rule} | {'yes' if r.initial_obs_match else 'no'}"
                f" | {r.obs_fraction:.1%} | {good}/{eligible} | {r.end_step} / "
                f"{r.recorded_end_step} |"
            )
        print(f"| all, {rule} | {total} | {rule} | | {matched / total:.2%} | | |")


def actor_rows(artifacts: Path, rule: str) -> None:
    def run(name, mode, speeds=None, seeds=range(10)):
        policy = as_policy(load_paper_actor(artifacts / "policies" / f"{name}_actor.pth"))
        env_fn = functools.partial(make_env, {"speed_mode": mode, "segment_rule": rule})
        return compute_metrics(evaluate(policy, seeds, env_fn, speeds=speeds))

    uniform = np.random.default_rng(0).uniform(10, 80, size=10)
    rows = [
        ("fixed speed, 50 rad/s", run("fixed_speed", "fixed")),
        ("sampled, Table 2's speeds", run("sampled_speed", "sampled", TABLE2_SPEEDS)),
        ("sampled, uniform [10, 80] (rng 0)", run("sampled_speed", "sampled", uniform)),
        ("gas/brake", run("acceleration", "acceleration")),
    ]
    for label, m in rows:
        print(
            f"| {label} | {rule} | {m['avg_cte']:.3f} | {m['cte_variance']:.3f} | "
            f"{m['avg_reward_per_step']:.3f} | {m['avg_reward']:.0f} | "
            f"{m['off_road_episodes']}/10 |"
        )


def speed_profile(artifacts: Path) -> None:
    policy = as_policy(load_paper_actor(artifacts / "policies" / "sampled_speed_actor.pth"))
    print("| speed (rad/s) | authors' env | ours, per track 0 / 1 / 2 |")
    print("| --- | --- | --- |")
    for v in AUTHORS_PROFILE:
        env_fn = functools.partial(make_env, {"speed_mode": "sampled"}, max_episode_steps=600)
        episodes = evaluate(policy, range(3), env_fn, speeds=[v] * 3)
        ours = " / ".join(f"{np.abs(e.cte).mean():.2f}" for e in episodes)
        print(f"| {v} | {AUTHORS_PROFILE[v]} | {ours} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--artifacts", type=Path, default=ARTIFACTS)
    args = parser.parse_args()
    print("## Trace replays\n")
    trace_table(args.artifacts)
    print("\n## Published actors, tracks 0-9\n")
    print("| actor | segment rule | avg CTE | CTE variance | reward/step | avg reward | off road |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for rule in ("paper", "nearest"):
        actor_rows(args.artifacts, rule)
    print("\n## The sampled actor against speed (tracks 0-2, first 600 steps)\n")
    speed_profile(args.artifacts)


if __name__ == "__main__":
    main()
