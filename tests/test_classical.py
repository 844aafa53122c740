"""The PID steering baseline: sign conventions, batching, state, and a drive on training tracks."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from agents.classical import TUNED_GAINS, ConstantSpeedPlan, CurvatureSpeedPlan, PIDSteering
from tasks.evaluation import evaluate, make_env
from tasks.metrics import compute_metrics
from tasks.track import TrackGeometry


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


def rounded_square(straight=40, corner=10, spacing=3.5):
    """A closed loop of four straights and four left-hand quarter turns; rows (alpha, beta,
    x, y) as CarRacing's, points ``spacing`` apart, travelling along (-sin beta, cos beta)."""
    side = np.concatenate([np.zeros(straight), np.linspace(0, np.pi / 2, corner + 1)[1:]])
    beta = np.concatenate([side + q * np.pi / 2 for q in range(4)])
    step = np.stack([-np.sin(beta), np.cos(beta)], axis=1) * spacing
    xy = np.cumsum(step, axis=0)
    return np.column_stack([beta, beta, xy])


def test_constant_plan_is_one_speed_everywhere():
    geometry = TrackGeometry(rounded_square())
    assert (ConstantSpeedPlan(72.0)(geometry) == 72.0).all()


def test_curvature_plan_slows_for_bends_and_brakes_before_them():
    geometry = TrackGeometry(rounded_square())  # corner k spans points 40..49 (+50 k)
    plan = CurvatureSpeedPlan(top_speed=100, slowdown=40, window=40, floor=60, braking=0.5)
    limit, target = plan.limits(geometry), plan(geometry)
    assert len(target) == len(geometry) == 200
    assert target.min() >= 60 and target.max() <= 100 and (target <= limit + 1e-9).all()
    # Just after a bend: top speed. At point 39 the whole quarter turn is within the
    # 40-unit window: 100 - 40 * pi/2 = 37 is below the floor, so the floor.
    assert target[5] == 100 and limit[39] == target[39] == 60
    # Braking: the target never has to fall by more than `braking` a unit from one point to
    # the next, and it starts falling before the bend's window reaches the car.
    drop = target - np.roll(target, -1)
    assert drop.max() <= 0.5 * geometry.spacing + 1e-9
    first_slow = int(np.flatnonzero(limit[:50] < 100)[0])
    assert limit[first_slow - 3] == 100 and target[first_slow - 3] < 100
    # A gentler planner slows less.
    gentle = CurvatureSpeedPlan(top_speed=100, slowdown=10, window=40, floor=60)(geometry)
    assert gentle[39] == pytest.approx(100 - 10 * np.pi / 2)


def test_speed_plan_wrapper_sets_the_target_the_controller_follows():
    from tasks.action_mask import ActionMaskWrapper, SpeedPlanWrapper

    plan = CurvatureSpeedPlan()
    env = ActionMaskWrapper(
        SpeedPlanWrapper(make_env({"speed_mode": "acceleration"}), plan), [False, True, True]
    )
    obs, info = env.reset(seed=4)
    speeds = plan(env.unwrapped.geometry)
    pid, seen = PIDSteering.tuned("sampled", act_dim=3), []
    for _ in range(300):
        obs, _, terminated, truncated, info = env.step(pid(obs))
        assert info["target_speed"] == speeds[info["segment"]]
        assert env.unwrapped.target_speed == speeds[info["segment"]]
        seen.append(info["wheel_speed"])
        assert not terminated
    assert np.mean(seen[-100:]) > 70  # the controller follows the plan (75 to 95 rad/s)
    env.close()
    with pytest.raises(ValueError, match="acceleration"):
        SpeedPlanWrapper(make_env({"speed_mode": "fixed"}), plan)


# ---------------------------------------------------------------------- near-limit anchor
def circle(radius=60.0, n=200):
    """A closed left-hand circle, rows (alpha, beta, x, y) as CarRacing's."""
    beta = np.arange(n) * 2 * np.pi / n
    xy = radius * np.stack([np.cos(beta), np.sin(beta)], axis=1)  # heading (-sin, cos)
    return np.column_stack([beta, beta, xy])


def test_near_limit_profile_on_a_circle_is_the_lateral_limit_capped():
    from agents.classical import near_limit_profile

    geometry = TrackGeometry(circle(radius=60.0))
    # The chord's curvature is the circle's to within (pi/n)^2 / 6.
    v = near_limit_profile(geometry, a_lat=200.0, a_brake=150.0, a_acc=50.0, v_max=500.0)
    assert v == pytest.approx(np.sqrt(200.0 * 60.0), rel=1e-4)
    capped = near_limit_profile(geometry, a_lat=200.0, a_brake=150.0, a_acc=50.0, v_max=80.0)
    assert (capped == 80.0).all()


def test_near_limit_profile_brakes_and_accelerates_within_its_limits():
    from agents.classical import near_limit_profile

    geometry = TrackGeometry(rounded_square())  # corners of radius ~22: ~67 units/s at 200
    a_brake, a_acc = 150.0, 50.0
    v = near_limit_profile(geometry, a_lat=200.0, a_brake=a_brake, a_acc=a_acc, v_max=110.0)
    ds = np.linalg.norm(np.roll(geometry.points, -1, axis=0) - geometry.points, axis=1)
    nxt = np.roll(v, -1)
    # v_i^2 - v_{i+1}^2 is at most 2 a_brake ds: the backward pass, and it binds on the
    # straights before each bend (no lateral load there, the whole a_brake).
    braking = (v**2 - nxt**2) / (2 * ds)
    assert braking.max() == pytest.approx(a_brake, rel=1e-9)
    assert ((nxt**2 - v**2) / (2 * ds)).max() == pytest.approx(a_acc, rel=1e-9)
    assert v.max() == 110.0 and 60 < v.min() < 70
    # A weaker brake starts slowing earlier: never faster anywhere.
    soft = near_limit_profile(geometry, a_lat=200.0, a_brake=50.0, a_acc=a_acc, v_max=110.0)
    assert (soft <= v + 1e-9).all() and (soft < v - 1).any()


def test_near_limit_driver_drives_a_training_track():
    from agents.classical import TUNED_NEAR_LIMIT
    from tasks.driver import idle_policy

    env_fn = functools.partial(
        make_env, {"speed_mode": "acceleration"}, max_episode_steps=300, driver=TUNED_NEAR_LIMIT
    )
    (record,) = evaluate(idle_policy, [3], env_fn)
    assert not record.off_road and record.steps == 300
    assert record.speed.mean() > 45 and np.abs(record.cte).max() < 5  # world units/s, units
    env = env_fn()
    env.reset(seed=3)
    brakes = [env.step(np.zeros(3))[4]["applied_action"][2] for _ in range(200)]
    assert max(brakes) <= TUNED_NEAR_LIMIT.max_brake  # below where the wheels lock
    env.close()
    with pytest.raises(ValueError, match="acceleration"):
        make_env({"speed_mode": "fixed"}, driver=TUNED_NEAR_LIMIT)
    with pytest.raises(ValueError, match="mask none"):
        make_env(
            {"speed_mode": "acceleration"}, masked=[False, True, True], driver=TUNED_NEAR_LIMIT
        )
