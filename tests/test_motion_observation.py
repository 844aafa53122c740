"""``observe_motion``: the yaw rate, sideways velocity and rear-wheel slip a driver needs to
catch a slide (a final policy spun out of a bend on an unseen track without them:
docs/experiments.md, 2026-12-25, "Test set 26")."""

import numpy as np

from curriculum.export_layout import observation_layout
from tasks import PathFollowingEnv
from tasks.path_following import SLIP_SCALE

MOTION = ["yaw_rate", "lateral_velocity", "wheel_slip"]


def _drive(env, actions, seed=3):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, *_ = env.step(a)
        out.append(obs)
    return np.array(out)


def _actions(steer):
    """Full gas from rest for 30 steps, then 30 steps steering ``steer``, then hard braking."""
    return (
        [np.array([0.0, 1.0, 0.0])] * 30
        + [np.array([steer, 1.0, 0.0])] * 30
        + [np.array([0.0, 0.0, 1.0])] * 20
    )


def test_motion_is_appended_and_leaves_the_rest_bit_for_bit():
    kwargs = dict(speed_mode="acceleration", lookahead=(10, 20), observe_target_speed=True)
    plain = PathFollowingEnv(**kwargs)
    motion = PathFollowingEnv(**kwargs, observe_motion=True)
    assert motion.obs_names == plain.obs_names + MOTION
    assert motion.observation_space.shape == (plain.observation_space.shape[0] + 3,)
    assert motion.mirror_signs[0][-3:].tolist() == [-1.0, -1.0, 1.0]
    a, b = _drive(plain, _actions(0.6)), _drive(motion, _actions(0.6))
    np.testing.assert_array_equal(b[:, :-3], a)


def test_steering_either_way_flips_yaw_and_sideways_velocity_but_not_slip():
    env = PathFollowingEnv(speed_mode="acceleration", observe_motion=True)
    left, right = _drive(env, _actions(-0.6)), _drive(env, _actions(0.6))
    yaw, side, slip = (slice(-3, -2), slice(-2, -1), slice(-1, None))
    turning = slice(35, 60)
    assert np.abs(left[turning, yaw]).min() > 0.05  # the car does turn
    # Box2D's car is symmetric up to its wheels' order of integration: a few percent.
    close = dict(rtol=0.05, atol=0.02)
    np.testing.assert_allclose(left[turning, yaw], -right[turning, yaw], **close)
    np.testing.assert_allclose(left[turning, side], -right[turning, side], **close)
    np.testing.assert_allclose(left[turning, slip], right[turning, slip], **close)
    # Signs as the mirror's: turning left (steer -1) turns the hull counter-clockwise.
    assert (left[turning, yaw] > 0).all()


def test_wheel_slip_shows_spinning_and_locked_rear_wheels():
    env = PathFollowingEnv(speed_mode="acceleration", observe_motion=True)
    obs = _drive(env, _actions(0.0))
    slip = obs[:, -1] * SLIP_SCALE  # world units/s
    assert slip[1:30].max() > 5.0  # full gas from rest outruns the car (traction control's 5)
    assert slip[61] < -30.0  # full brake at speed locks them at once: ground speed 0
    assert abs(slip[0]) < 1e-6  # at rest


def test_the_export_sidecar_describes_the_motion_features():
    env = PathFollowingEnv(speed_mode="acceleration", observe_motion=True)
    layout = observation_layout(env.config, env.obs_names)
    entries = {e["name"]: e for e in layout}
    for name in MOTION:
        assert entries[name]["quantity"] != "undocumented"
    assert entries["wheel_slip"]["scale"] == 1.0 / SLIP_SCALE
