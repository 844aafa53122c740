"""The authors' published actors drive PathFollowing-v0 as they drove their own environment.

In the authors' environment (REFERENCE.md) the fixed-speed actor scores an average CTE of 0.179
with no episode off road, the sampled-speed actor 0.585 with none off road.
"""

import functools

import pytest
import torch

from agents.pretrained import load_paper_actor
from tasks.evaluation import evaluate, make_env
from tasks.metrics import compute_metrics

TRACKS = range(10)


def paper_metrics(artifacts, name, mode):
    actor = load_paper_actor(artifacts / "policies" / f"{name}_actor.pth")

    @torch.no_grad()
    def policy(obs):
        return actor(torch.as_tensor(obs)).numpy()

    episodes = evaluate(policy, TRACKS, functools.partial(make_env, {"speed_mode": mode}))
    return compute_metrics(episodes)


@pytest.fixture(scope="module")
def sampled(artifacts):
    return paper_metrics(artifacts, "sampled_speed", "sampled")


def test_fixed_speed_actor(artifacts):
    m = paper_metrics(artifacts, "fixed_speed", "fixed")
    assert m["off_road_episodes"] == 0
    assert 0.15 <= m["avg_cte"] <= 0.22
    assert m["avg_reward_per_step"] >= 9.85


def test_sampled_speed_actor_stays_on_road(sampled):
    assert sampled["off_road_episodes"] == 0


@pytest.mark.xfail(
    strict=True,
    reason="With REFERENCE.md's speed feature, (v-10)/70*0.99+0.01 for a uniform v in [10, 80], "
    "the published sampled-speed actor steers with a steady offset away from v = 50 (average "
    "CTE about 1.0-1.2 on tracks 0-9, 100-109, 200-209). It steers best with the feature near "
    "0.55 at every speed, so its training environment fed it something else. See issue notes.",
)
def test_sampled_speed_actor_average_cte(sampled):
    assert 0.45 <= sampled["avg_cte"] <= 0.70
