"""Reward terms against hand-computed values, and the env's reward against its own history."""

import gymnasium as gym
import numpy as np
import pytest

from tasks import TERM_NAMES, TaskConfig
from tasks.rewards import raw_terms, weight_vector

PAPER = TaskConfig()


def terms(**kw):
    base = dict(cte_n=0.0, cte_variance=None, off_road=False, gas=0.0, brake=0.0, speed_n=0.5)
    base.update(kw)
    base.setdefault("cte", base["cte_n"] * 7.0)  # cte_n is CTE / ROAD_HALF_WIDTH
    return dict(zip(TERM_NAMES, raw_terms(c=PAPER, **base), strict=True))


def test_centre_term():
    assert terms(cte_n=0.5)["centre"] == pytest.approx(10 - 0.25)
    assert terms(cte_n=-1.0)["centre"] == pytest.approx(9.0)


def test_oscillation_term_is_population_variance_times_200():
    window = np.array([0.1, -0.1] * 10)  # population variance 0.01
    assert terms(cte_variance=np.var(window))["oscillation"] == pytest.approx(-2.0)
    assert terms(cte_variance=None)["oscillation"] == 0.0  # fewer than 20 steps so far
    no_osc = TaskConfig(penalize_oscillations=False)
    out = raw_terms(
        c=no_osc,
        cte_n=0.0,
        cte=0.0,
        cte_variance=0.01,
        off_road=False,
        gas=0,
        brake=0,
        speed_n=0.5,
    )
    assert out[TERM_NAMES.index("oscillation")] == 0.0


def test_off_road_replaces_every_other_term():
    t = terms(cte_n=1.2, cte_variance=0.5, off_road=True, gas=1.0, speed_n=0.01)
    assert t["off_road"] == -1000.0
    assert sum(t.values()) == -1000.0


def test_acceleration_terms():
    t = terms(gas=0.7, brake=0.2, speed_n=0.3)
    assert t["gas"] == pytest.approx(0.7)
    assert t["brake"] == pytest.approx(-4.0)
    assert t["speed"] == pytest.approx(10 * (1 - 0.2))
    assert t["low_speed"] == 0.0
    assert terms(speed_n=0.08)["low_speed"] == -25.0
    assert terms(speed_n=0.04)["low_speed"] == -1025.0


def test_centre_abs_is_outside_the_paper_reward_unless_asked_for():
    assert terms(cte_n=-0.3)["centre_abs"] == pytest.approx(-0.3)
    assert terms(cte_n=0.3, off_road=True)["centre_abs"] == 0.0
    for mode in ("fixed", "sampled", "acceleration"):
        assert TaskConfig(speed_mode=mode).resolved_weights()["centre_abs"] == 0.0
    assert TaskConfig(reward_weights={"centre_abs": 2}).resolved_weights()["centre_abs"] == 2


def test_cte_excess_prices_only_the_width_past_the_margin():
    # The term measures cte (world units); terms() derives it from cte_n unless given.
    assert terms(cte_n=0.05)["cte_excess"] == 0.0  # 0.35 units: inside the default 0.5
    assert terms(cte_n=-2.5 / 7)["cte_excess"] == pytest.approx(-2.0)
    assert terms(cte_n=0.0, cte=-1.25)["cte_excess"] == pytest.approx(-0.75)
    wide = TaskConfig(cte_margin=2.0)
    out = raw_terms(
        c=wide,
        cte_n=2.5 / 7,
        cte=2.5,
        cte_variance=None,
        off_road=False,
        gas=0,
        brake=0,
        speed_n=0.5,
    )
    assert out[TERM_NAMES.index("cte_excess")] == pytest.approx(-0.5)
    assert terms(cte_n=3.0 / 7, off_road=True)["cte_excess"] == 0.0
    for mode in ("fixed", "sampled", "acceleration"):
        assert TaskConfig(speed_mode=mode).resolved_weights()["cte_excess"] == 0.0
    with pytest.raises(ValueError, match="cte_margin"):
        TaskConfig(cte_margin=-1.0)


def test_hand_computed_total_with_paper_weights():
    window = np.linspace(-0.2, 0.2, 20)
    raw = raw_terms(
        c=PAPER,
        cte_n=0.2,
        cte=1.4,
        cte_variance=float(np.var(window)),
        off_road=False,
        gas=0.5,
        brake=0.1,
        speed_n=0.07,
    )
    expected_steer = 10 - 0.04 - 200 * np.var(window)
    expected_accel = 0.5 - 2.0 + 10 * (1 - 0.43) - 25
    raw = np.array(raw)
    steer_only = weight_vector(TaskConfig(speed_mode="fixed").resolved_weights())
    full = weight_vector(TaskConfig(speed_mode="acceleration").resolved_weights())
    assert raw @ steer_only == pytest.approx(expected_steer)
    assert raw @ full == pytest.approx(expected_steer + expected_accel)


def test_env_reward_is_recomputable_from_info():
    env = gym.make("PathFollowing-v0", speed_mode="acceleration")
    env.reset(seed=5)
    rng = np.random.default_rng(0)
    history = []
    for step in range(1, 61):
        action = np.array([rng.uniform(-0.1, 0.1), rng.uniform(0, 1), rng.uniform(0, 0.3)])
        _, reward, terminated, _, info = env.step(action)
        cte_n = info["cte"] / 7.0
        history.append(cte_n)
        t = info["reward_terms"]
        assert sum(t.values()) == pytest.approx(reward)
        assert t["centre"] == pytest.approx(10 - cte_n**2)
        expected_osc = -200 * np.var(history[-20:]) if step > 20 else 0.0  # from step 21
        assert t["oscillation"] == pytest.approx(expected_osc)
        gas, brake = info["applied_action"][1:]
        assert t["gas"] == pytest.approx(gas) and t["brake"] == pytest.approx(-20 * brake)
        speed_n = info["wheel_speed"] / 150 * 0.99 + 0.01
        assert t["speed"] == pytest.approx(10 * (1 - abs(speed_n - 0.5)))
        assert not terminated


def test_out_of_box_actions_are_clipped_before_reward():
    env = gym.make("PathFollowing-v0", speed_mode="acceleration")
    env.reset(seed=1)
    _, _, _, _, info = env.step(np.array([0.0, 3.0, -2.0]))
    assert info["applied_action"].tolist() == [0.0, 1.0, 0.0]
    assert info["reward_terms"]["gas"] == 1.0 and info["reward_terms"]["brake"] == 0.0


def test_reward_weights_validation():
    with pytest.raises(ValueError, match="unknown terms"):
        TaskConfig(reward_weights={"centre": 1.0, "speeed": 1.0})
