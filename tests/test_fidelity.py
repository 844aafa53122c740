"""PathFollowing-v0 is the authors' environment, step for step (the traces and what a faithful
environment must match: tests/data/README.md), and their published actors drive it as they
drove their own (at Table 2's speeds, docs/reference.md). The actors are not in the repository:
those two tests need PAPER_ACTORS_DIR."""

import functools

import numpy as np
import pytest

from agents.pretrained import as_policy, load_paper_actor
from tasks.evaluation import evaluate, make_env
from tasks.metrics import compute_metrics
from tasks.traces import TABLE2_SPEEDS, load_traces, replay

TRACKS = range(10)


@pytest.fixture(scope="module")
def traces(traces_dir):
    return load_traces(traces_dir)


@pytest.fixture(scope="module")
def replays(traces):
    return {t.key: replay(t) for t in traces}


def test_every_mode_has_traces(traces):
    assert {t.mode for t in traces} == {"fixed", "sampled", "acceleration"}


def test_initial_observations_match(replays):
    assert [k for k, r in replays.items() if not r.initial_obs_match] == []


def test_observations_match_on_99_percent_of_steps(replays):
    matched = sum(int(r.obs_match.sum()) for r in replays.values())
    steps = sum(len(r.obs_match) for r in replays.values())
    assert matched / steps >= 0.99
    assert min(r.obs_fraction for r in replays.values()) >= 0.99


def test_rewards_match_wherever_the_variance_window_matched(replays):
    for key, r in replays.items():
        matched, eligible = r.eligible_rewards_matched
        assert matched == eligible, key
        assert eligible >= 0.9 * len(r.obs_match), key  # the check is not vacuous


def test_every_episode_ends_on_the_recorded_step(replays):
    for key, r in replays.items():
        assert r.end_step == r.recorded_end_step, key
    assert sum(r.end_step is not None for r in replays.values()) >= 3  # off-road endings


def test_the_true_nearest_segment_is_not_the_authors_rule(traces):
    # The other rule, kept for comparison, reproduces far fewer observations.
    fractions = [replay(t, segment_rule="nearest").obs_fraction for t in traces[:3]]
    assert max(fractions) < 0.95


def paper_metrics(actors, name, mode, speeds=None):
    policy = as_policy(load_paper_actor(actors / f"{name}_actor.pth"))
    env_fn = functools.partial(make_env, {"speed_mode": mode})
    episodes = evaluate(policy, TRACKS, env_fn, speeds=speeds)
    return compute_metrics(episodes)


def test_fixed_speed_actor(paper_actors):
    m = paper_metrics(paper_actors, "fixed_speed", "fixed")
    assert m["off_road_episodes"] == 0
    assert 0.15 <= m["avg_cte"] <= 0.22
    assert m["avg_reward_per_step"] >= 9.85


def test_sampled_speed_actor_at_table2_speeds(paper_actors):
    m = paper_metrics(paper_actors, "sampled_speed", "sampled", speeds=TABLE2_SPEEDS)
    assert [round(e["target_speed"], 6) for e in m["per_episode"]] == list(
        np.round(TABLE2_SPEEDS, 6)
    )
    assert m["off_road_episodes"] == 0
    assert 0.45 <= m["avg_cte"] <= 0.70
