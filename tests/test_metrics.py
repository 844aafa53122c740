import numpy as np
import pytest

from tasks.metrics import EpisodeRecord, compute_metrics


def record(cte, reward, off_road=False, lap=False, tiles=10):
    n = len(cte)
    return EpisodeRecord(
        seed=0,
        cte=np.array(cte, float),
        reward=np.array(reward, float),
        speed=np.full(n, 2.0),
        off_road=off_road,
        lap_complete=lap,
        num_tiles=tiles,
        tiles_visited=tiles if lap else 3,
    )


def test_paper_metrics_by_hand():
    a = record([0.7, -0.7, 1.4], [10.0, 9.0, 8.0], lap=True, tiles=3)
    b = record([0.0, 7.7], [10.0, -1000.0], off_road=True, tiles=5)
    m = compute_metrics([a, b])
    cte_n = np.array([0.1, -0.1, 0.2, 0.0, 1.1])
    assert m["avg_cte"] == pytest.approx(np.mean(np.abs(cte_n)) * 7)
    assert m["cte_variance"] == pytest.approx(np.var(cte_n) * 7)  # times w, not w^2 (sic)
    assert m["avg_reward"] == pytest.approx((27.0 - 990.0) / 2)
    assert m["avg_reward_per_step"] == pytest.approx((27.0 - 990.0) / 5)
    assert m["avg_tile_reward"] == pytest.approx((27.0 / 3 + -990.0 / 5) / 2)
    assert m["lap_completion_rate"] == 0.5 and m["off_road_episodes"] == 1
    assert m["mean_lap_time_s"] is None and m["laps_completed"] == 1  # DNF: one lap of two
    assert m["per_episode"][0]["lap_time_s"] == pytest.approx(3 / 50)
    assert m["mean_speed"] == 2.0 and m["episodes"] == 2
    assert m["per_episode"][1]["lap_time_s"] is None
    assert m["max_cte"] == pytest.approx(7.7)
    # The largest |cte|, left of the line too.
    assert compute_metrics([a, record([-3.5, 1.0], [1.0, 1.0])])["max_cte"] == pytest.approx(3.5)


def test_needs_episodes():
    with pytest.raises(ValueError):
        compute_metrics([])


def test_evaluate_records_each_episodes_own_track():
    import functools

    from tasks.evaluation import evaluate, make_env

    env_fn = functools.partial(make_env, max_episode_steps=30)
    records = evaluate(lambda obs: np.zeros((len(obs), 1)), [3, 4], env_fn, record_positions=True)
    for r in records:
        env = env_fn()
        env.reset(seed=r.seed)
        np.testing.assert_array_equal(r.track, np.array(env.unwrapped.track))
        assert r.positions.shape == (r.steps, 2)
    assert not np.array_equal(records[0].track[:5], records[1].track[:5])


def test_evaluate_steps_a_finished_episode_no_more_and_drives_each_as_alone():
    """Episodes side by side are the episodes driven one by one, bit for bit; an env whose
    episode ended is not stepped again (no autoreset onto a new track)."""
    import gymnasium as gym

    from tasks.evaluation import evaluate, make_env

    class Counted(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.steps = 0

        def step(self, action):
            self.steps += 1
            return super().step(action)

    built, limits = [], iter([20, 45, 30])

    def env_fn():
        built.append(Counted(make_env(max_episode_steps=next(limits))))
        return built[-1]

    def policy(obs):  # steers by the heading error, row by row
        return np.clip(-obs[:, :1], -1, 1)

    together = evaluate(policy, [3, 4, 5], env_fn)
    assert [e.steps for e in built] == [r.steps for r in together] == [20, 45, 30]
    for limit, r in zip((20, 45, 30), together, strict=True):
        (alone,) = evaluate(policy, [r.seed], lambda n=limit: make_env(max_episode_steps=n))
        for field in ("cte", "reward", "speed", "arc_length"):
            np.testing.assert_array_equal(getattr(alone, field), getattr(r, field))


def test_lap_time_statistics_only_where_every_lap_was_completed():
    laps = [record([0.0] * n, [1.0] * n, lap=True) for n in (100, 150, 400)]
    m = compute_metrics(laps)
    assert m["mean_lap_time_s"] == pytest.approx(650 / 3 / 50)
    assert m["median_lap_time_s"] == pytest.approx(3.0)
    assert (m["min_lap_time_s"], m["max_lap_time_s"]) == (pytest.approx(2.0), pytest.approx(8.0))
    for episodes in (
        [record([0.0] * 5, [1.0] * 5, off_road=True)],
        [*laps, record([0.0] * 50, [1.0] * 50, off_road=True)],
    ):
        none = compute_metrics(episodes)
        assert none["median_lap_time_s"] is None and none["min_lap_time_s"] is None
