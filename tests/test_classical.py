"""The PID steering baseline: sign conventions, batching, state, and a drive on training tracks."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from agents.classical import TUNED_GAINS, PIDSteering
from tasks.evaluation import evaluate, make_env
from tasks.metrics import compute_metrics


def test_tuned_gains_keep_the_car_on_training_tracks() -> None:
    # Seeds 0..2 are training tracks (the gains were tuned on 0..9); held-out ones start at 1e9.
    env_fn = functools.partial(make_env, {"speed_mode": "fixed"}, max_episode_steps=2000)
    metrics = compute_metrics(evaluate(PIDSteering.tuned("fixed"), [0, 1, 2], env_fn))
    assert metrics["off_road_episodes"] == 0
    assert metrics["avg_cte"] < 0.2


def test_signs_follow_the_observation_conventions() -> None:
    pid = PIDSteering(2.0, 3.0)
    # Car left of the centre line -> turn right (+); track heading CCW of the car -> turn left (-).
    left_of_centre, track_turns_left = np.array([0.0, 0.1]), np.array([0.1, 0.0])
    assert pid(left_of_centre)[0] == pytest.approx(0.3)
    assert pid(track_turns_left)[0] == pytest.approx(-0.2)
    assert pid(np.array([[-5.0, 5.0]]))[0, 0] == 1.0  # clipped to the action box


def test_batched_output_shape_and_dtype() -> None:
    obs = np.random.default_rng(0).uniform(-0.3, 0.3, size=(5, 3)).astype(np.float32)
    action = PIDSteering(2.0, 2.0)(obs)
    assert action.shape == (5, 1) and action.dtype == np.float32
    np.testing.assert_allclose(action[:, 0], np.clip(-2 * obs[:, 0] + 2 * obs[:, 1], -1, 1))
    assert PIDSteering(2.0, 2.0)(obs[0]).shape == (1,)


def test_act_dim_3_has_zero_gas_and_brake() -> None:
    obs = np.random.default_rng(1).uniform(-0.5, 0.5, size=(4, 3))
    action = PIDSteering(2.0, 2.0, act_dim=3)(obs)
    assert action.shape == (4, 3)
    assert np.all(action[:, 1:] == 0.0)
    assert np.any(action[:, 0] != 0.0)
    with pytest.raises(ValueError, match="act_dim"):
        PIDSteering(2.0, 2.0, act_dim=2)


def test_integral_and_derivative_state_per_row_and_reset() -> None:
    pid = PIDSteering(0.0, 0.0, k_cte_i=1.0, k_cte_d=0.1, dt=0.5)
    obs = np.array([[0.0, 0.2], [0.0, -0.4]])
    first = pid(obs)  # derivative is 0 on the first call, integral = cte * dt
    np.testing.assert_allclose(first[:, 0], [0.1, -0.2])
    second = pid(obs * 2)  # integral 0.3 / -0.6, derivative 0.4 / -0.8 per s
    np.testing.assert_allclose(second[:, 0], [0.3 + 0.04, -0.6 - 0.08])
    np.testing.assert_allclose(pid.integral, [0.3, -0.6])

    pid.reset(2)
    np.testing.assert_array_equal(pid.integral, [0.0, 0.0])
    assert np.isnan(pid.previous_cte).all()
    np.testing.assert_allclose(pid(obs), first)  # as if new

    pid.reset()  # unsized: the next batch sizes the state
    assert pid(np.zeros((3, 2))).shape == (3, 1) and pid.integral.shape == (3,)


def test_integral_is_bounded() -> None:
    pid = PIDSteering(0.0, 0.0, k_cte_i=1.0, integral_limit=0.05)
    for _ in range(100):
        pid(np.array([[0.0, 1.0]]))
    assert pid.integral[0] == pytest.approx(0.05)


def test_tuned_gains_cover_both_steering_modes() -> None:
    assert set(TUNED_GAINS) == {"fixed", "sampled"}
    pid = PIDSteering.tuned("sampled", act_dim=3)
    assert pid.act_dim == 3 and pid.k_cte == TUNED_GAINS["sampled"]["k_cte"]
    with pytest.raises(ValueError, match="no tuned gains"):
        PIDSteering.tuned("acceleration")
