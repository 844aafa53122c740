import gymnasium as gym
import numpy as np
import pytest
import torch

from tasks import InvalidActionError
from tasks.action_mask import ActionMaskWrapper, SpeedTrackingController, zero_controller


def masked_env(**kw):
    env = gym.make("PathFollowing-v0", speed_mode="acceleration", **kw)
    return ActionMaskWrapper(env, [False, True, True], SpeedTrackingController())


def test_masked_dims_come_from_the_controller():
    env = masked_env()
    _, info = env.reset(seed=0)
    expected = SpeedTrackingController()(info)
    _, _, _, _, info = env.step(np.array([0.3, np.nan, 7.0]))  # masked values are ignored
    assert info["applied_action"][0] == pytest.approx(0.3)
    np.testing.assert_allclose(info["applied_action"][1:], expected[1:])
    assert info["applied_action"][1] > 0  # at rest, below target: gas


def test_batched_law_matches_the_per_step_controller():
    controller = SpeedTrackingController(gas_gain=0.2, brake_gain=0.1, deadband=1.0)
    wheel = np.linspace(0.0, 100.0, 41)
    batched = np.stack(controller.gas_brake(wheel, 50.0), axis=-1)
    assert batched.shape == (41, 2)
    for speed, row in zip(wheel, batched, strict=True):
        step = controller({"wheel_speed": float(speed), "target_speed": 50.0})
        np.testing.assert_array_equal(row, step[1:])
    assert batched[0].tolist() == [1.0, 0.0] and batched[-1].tolist() == [0.0, 0.8]  # capped
    on_tensors = controller.gas_brake(torch.as_tensor(wheel), 50.0)
    np.testing.assert_array_equal(torch.stack(on_tensors, dim=-1).numpy(), batched)


def test_speed_tracking_follows_a_changing_target():
    env = masked_env(speed_range=(30.0, 60.0), speed_change_prob=0.005)
    obs, info = env.reset(seed=1)
    errors = []
    for step in range(800):
        # Steer with a simple proportional law so the car stays on the road.
        steer = np.clip(-2.0 * obs[0] + 2.0 * obs[1], -1, 1)
        obs, _, terminated, truncated, info = env.step(np.array([steer, 0.0, 0.0]))
        if step > 150:
            errors.append(info["target_speed"] - info["wheel_speed"])
        assert not terminated
    assert np.median(np.abs(errors)) < 3.0  # rad/s
    assert info["applied_action"][2] >= 0


def test_unmasked_steer_nan_is_refused():
    env = masked_env()
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match="NaN"):
        env.step(np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(InvalidActionError, match="shape"):
        env.step(np.zeros(1))
    env.step(np.zeros(3))


def test_zero_controller_and_full_action_layout():
    env = gym.make("PathFollowing-v0", full_action=True)
    wrapped = ActionMaskWrapper(env, [False, True, True], zero_controller)
    wrapped.reset(seed=0)
    _, _, _, _, info = wrapped.step(np.array([0.1, 0.9, 0.9]))
    assert info["applied_action"].tolist() == pytest.approx([0.1, 0.0, 0.0])


def test_wrapper_needs_three_actions():
    with pytest.raises(ValueError, match="full_action"):
        ActionMaskWrapper(gym.make("PathFollowing-v0"), [False, True, True])
    with pytest.raises(ValueError, match="3 booleans"):
        ActionMaskWrapper(gym.make("PathFollowing-v0", full_action=True), [True, False])
