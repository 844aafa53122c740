"""PathFollowing-v0: layout, termination, seeding, vector envs, rendering and bad input."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d.car_racing import CarRacing

from tasks import InvalidActionError, PathFollowingEnv

KEYS = {
    "cte",
    "heading_error",
    "speed",
    "reward_terms",
    "off_road",
    "lap_complete",
    "tiles_visited",
    "num_tiles",
    "applied_action",
}


@pytest.mark.parametrize(
    ("mode", "obs_dim", "act_dim"), [("fixed", 2, 1), ("sampled", 3, 1), ("acceleration", 3, 3)]
)
def test_spaces_and_info(mode, obs_dim, act_dim):
    env = gym.make("PathFollowing-v0", speed_mode=mode)
    assert env.spec.max_episode_steps == 2000
    obs, info = env.reset(seed=0)
    assert obs.shape == (obs_dim,) and obs.dtype == np.float32
    assert env.action_space.shape == (act_dim,)
    assert KEYS <= set(info)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample() * 0)
    assert KEYS <= set(info) and np.isfinite(reward)
    assert obs[1] == pytest.approx(info["cte"] / 7, abs=1e-6)
    assert obs[0] == pytest.approx(info["heading_error"] * 2 / np.pi, abs=1e-6)


def test_speed_features():
    env = gym.make("PathFollowing-v0", speed_mode="sampled")
    obs, info = env.reset(seed=3)
    v = info["target_speed"]
    assert 10 <= v <= 80
    assert obs[2] == pytest.approx((v - 10) / 70 * 0.99 + 0.01)
    env = gym.make("PathFollowing-v0", speed_mode="acceleration")
    obs, info = env.reset(seed=3)
    obs, *_, info = env.step(np.array([0.0, 1.0, 0.0]))
    assert obs[2] == pytest.approx(info["wheel_speed"] / 150 * 0.99 + 0.01, rel=1e-6)


def test_wheel_speed_inverts_the_speed_feature():
    from tasks.config import TaskConfig

    for task in (TaskConfig(speed_mode="sampled"), TaskConfig(speed_obs_range=(5.0, 95.0))):
        speeds = np.array([0.0, 12.5, 66.0, 150.0])
        np.testing.assert_allclose(task.wheel_speed(task.speed_feature(speeds)), speeds, atol=1e-9)
    assert TaskConfig(speed_mode="acceleration").wheel_speed(0.445) == pytest.approx(65.909, 1e-4)


def test_fixed_speed_forces_wheel_speed():
    env = gym.make("PathFollowing-v0", speed=30.0)
    env.reset(seed=0)
    for _ in range(100):
        _, _, _, _, info = env.step(np.zeros(1))
    car = env.unwrapped.car
    assert info["target_speed"] == 30.0
    assert abs(car.wheels[0].omega - 30.0) < 3.0  # forced each step, friction moves it a little


def test_extra_features_are_appended():
    base = gym.make("PathFollowing-v0", speed_mode="sampled")
    extra = gym.make(
        "PathFollowing-v0", speed_mode="sampled", lookahead=(10.0, 30.0), observe_target_speed=True
    )
    o1, _ = base.reset(seed=4)
    o2, _ = extra.reset(seed=4)
    assert o2.shape == (6,)
    np.testing.assert_array_equal(o1, o2[:3])
    assert extra.unwrapped.obs_names[3:] == [
        "heading_change_10",
        "heading_change_30",
        "target_speed",
    ]
    assert np.all(np.abs(o2[3:5]) <= 1)


def test_off_road_terminates_with_penalty():
    env = gym.make("PathFollowing-v0")
    env.reset(seed=0)
    for step in range(500):  # noqa: B007 (step is read after the loop)
        _, reward, terminated, truncated, info = env.step(np.array([1.0]))
        if terminated:
            break
    assert terminated and not truncated and info["off_road"]
    assert abs(info["cte"]) > 7 and reward == -1000.0
    assert info["reward_terms"]["off_road"] == -1000.0
    assert step < 200


def test_time_limit_is_a_truncation():
    env = gym.make("PathFollowing-v0", max_episode_steps=50)
    env.reset(seed=0)
    for step in range(1, 51):  # noqa: B007
        _, _, terminated, truncated, info = env.step(np.zeros(1))
        assert not terminated
        if truncated:
            break
    assert step == 50 and truncated and not info["lap_complete"]


def test_lap_completion_truncates():
    env = gym.make("PathFollowing-v0", max_episode_steps=10_000)
    env.reset(seed=2)
    uenv = env.unwrapped
    # Visit every tile but one, as the contact listener would; the next step cannot finish.
    for tile in uenv.road[:-1]:
        tile.road_visited = True
    uenv.tile_visited_count = len(uenv.track) - 1
    _, _, terminated, truncated, info = env.step(np.zeros(1))
    assert not truncated and not info["lap_complete"]
    uenv.tile_visited_count = len(uenv.track)
    _, _, terminated, truncated, info = env.step(np.zeros(1))
    assert truncated and not terminated and info["lap_complete"]
    assert info["tiles_visited"] == info["num_tiles"]


def rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, *_ = env.step(a)
        out.append(obs)
    return np.array(out), np.array(env.unwrapped.track)


def test_seeding_reproduces_track_and_trajectory():
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, size=(100, 1))
    env = gym.make("PathFollowing-v0", speed_mode="sampled")
    a, track_a = rollout(env, 11, actions)
    b, track_b = rollout(gym.make("PathFollowing-v0", speed_mode="sampled"), 11, actions)
    c, track_c = rollout(env, 12, actions)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(track_a, track_b)
    assert track_a.shape != track_c.shape or not np.array_equal(track_a, track_c)
    # One seed gives one track whatever the speed mode.
    _, track_fixed = rollout(gym.make("PathFollowing-v0"), 11, actions[:1])
    np.testing.assert_array_equal(track_a, track_fixed)


@pytest.mark.parametrize("mode", ["fixed", "sampled", "acceleration"])
def test_reset_step_runs_at_the_new_episodes_speed(mode):
    # CarRacing's reset runs one physics step; the authors' runs it at the new episode's
    # speed, so a reset must not depend on the speed of the episode before it.
    env = gym.make("PathFollowing-v0", speed_mode=mode)
    env.reset(seed=3, options={"speed": 20.0})
    env.step(env.action_space.sample() * 0)
    after_other, info = env.reset(seed=3, options={"speed": 70.0})
    fresh, fresh_info = gym.make("PathFollowing-v0", speed_mode=mode).reset(
        seed=3, options={"speed": 70.0}
    )
    np.testing.assert_array_equal(after_other, fresh)
    assert info["wheel_speed"] == fresh_info["wheel_speed"]
    if mode != "acceleration":  # that step forced the wheels to 70 rad/s, not 20
        slower = gym.make("PathFollowing-v0", speed_mode=mode).reset(
            seed=3, options={"speed": 20.0}
        )[1]
        assert info["wheel_speed"] > slower["wheel_speed"] > 0
    # Drawn speeds too: the same seed gives the same first observation after any episode.
    if mode == "sampled":
        env.reset(seed=4)
        np.testing.assert_array_equal(
            env.reset(seed=3)[0], gym.make("PathFollowing-v0", speed_mode=mode).reset(seed=3)[0]
        )


def test_oscillation_term_starts_at_step_21():
    env = gym.make("PathFollowing-v0")
    env.reset(seed=0)
    steer = np.tile([0.6, -0.6], 15)[:, None]  # weave, so the CTE varies
    terms = [env.step(a)[4]["reward_terms"]["oscillation"] for a in steer]
    assert terms[:20] == [0.0] * 20
    assert all(t < 0 for t in terms[20:])


@pytest.mark.parametrize("vector_cls", [gym.vector.SyncVectorEnv, gym.vector.AsyncVectorEnv])
def test_vector_envs_autoreset(vector_cls):
    def make():
        return gym.make("PathFollowing-v0", max_episode_steps=30)

    envs = vector_cls([make, make])
    try:
        obs, _ = envs.reset(seed=[1, 2])
        assert obs.shape == (2, 2)
        for _ in range(30):
            obs, reward, terminated, truncated, info = envs.step(np.zeros((2, 1)))
        assert truncated.all()  # step 30 ended both episodes
        assert info["reward_terms"]["centre"].shape == (2,)
        obs, reward, terminated, truncated, info = envs.step(np.zeros((2, 1)))
        assert not truncated.any() and np.all(reward == 0)  # the autoreset step
    finally:
        envs.close()


def test_no_pixels_without_render_mode(monkeypatch):
    def forbidden(self, mode):
        raise AssertionError(f"drew a {mode} frame")

    monkeypatch.setattr(CarRacing, "_render", forbidden)
    env = gym.make("PathFollowing-v0")
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.zeros(1))


def test_rgb_array_render():
    env = gym.make("PathFollowing-v0", render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.zeros(1))
    frame = env.render()
    assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8
    assert frame.std() > 0
    env.close()


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.zeros(3), r"shape \(1,\)"),
        (np.zeros((1, 1)), "shape"),
        (np.array([np.nan]), "NaN or inf"),
        (np.array([np.inf]), "NaN or inf"),
        ("left", "numeric"),
    ],
)
def test_bad_actions_raise_and_env_survives(action, match):
    env = gym.make("PathFollowing-v0", disable_env_checker=True)
    env.reset(seed=0)
    env.step(np.zeros(1))
    with pytest.raises(InvalidActionError, match=match):
        env.step(action)
    with pytest.raises(ValueError):  # InvalidActionError is a ValueError too
        env.step(action)
    _, reward, *_ = env.step(np.zeros(1))
    assert np.isfinite(reward)


def test_bad_action_in_acceleration_mode():
    env = gym.make("PathFollowing-v0", speed_mode="acceleration")
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match=r"\[steer, gas, brake\]"):
        env.step(np.zeros(1))
    with pytest.raises(InvalidActionError, match="NaN"):
        env.step(np.array([0.0, np.nan, 0.0]))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"speed_mode": "turbo"}, "fixed.*sampled.*acceleration"),
        ({"speed": 0.0}, "greater than 0"),
        ({"speed": -5.0}, "greater than 0"),
        ({"speed_range": (60.0, 20.0)}, "min <= max"),
        ({"speed_distribution": "poisson"}, "uniform.*normal"),
        ({"spede": 50}, "Extra inputs"),
        ({"render_mode": "state_pixels"}, "render_mode"),
    ],
)
def test_bad_construction_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PathFollowingEnv(**kwargs)


def test_normal_speed_distribution_stays_in_range():
    env = gym.make(
        "PathFollowing-v0",
        speed_mode="sampled",
        speed_distribution="normal",
        speed_range=(20.0, 40.0),
    )
    speeds = [env.reset(seed=s)[1]["target_speed"] for s in range(20)]
    assert all(20 <= v <= 40 for v in speeds) and np.std(speeds) > 0


def test_within_episode_speed_profile():
    env = gym.make(
        "PathFollowing-v0",
        speed_mode="acceleration",
        speed_change_prob=0.05,
        speed_profile_range=(30.0, 60.0),
    )
    initial = env.reset(seed=0)[1]["target_speed"]
    targets = [env.step(np.array([0.0, 0.5, 0.0]))[4]["target_speed"] for _ in range(200)]
    redrawn = [v for v in targets if v != initial]  # the initial one comes from speed_range
    assert len(set(redrawn)) > 3
    assert all(30 <= v <= 60 for v in redrawn)


def test_stall_timeout_ends_an_episode_standing_still():
    env = gym.make("PathFollowing-v0", speed_mode="acceleration", stall_timeout=30)
    env.reset(seed=0)
    ended = []
    for _ in range(30):
        _, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0, 1.0]))
        ended.append(terminated)
    assert ended == [False] * 29 + [True] and not truncated
    assert info["stalled"] and not info["off_road"] and not info["lap_complete"]
    assert reward == -1000.0  # the off-road penalty replaces the step's reward
    env.reset(seed=0)  # with gas the car is past the threshold long before the timeout
    for _ in range(40):
        _, _, terminated, _, info = env.step(np.array([0.0, 0.5, 0.0]))
        assert not terminated and not info["stalled"]
    paper = gym.make("PathFollowing-v0", speed_mode="acceleration")
    paper.reset(seed=0)
    for _ in range(100):  # the paper's env never ends an episode for standing still
        assert not paper.step(np.array([0.0, 0.0, 1.0]))[2]
