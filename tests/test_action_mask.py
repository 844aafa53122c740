import gymnasium as gym
import numpy as np
import pytest
import torch

from tasks import InvalidActionError
from tasks.action_mask import (
    ActionMaskWrapper,
    SpeedCommandWrapper,
    SpeedTrackingController,
    zero_controller,
)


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


def command_env(**kw):
    env = gym.make("PathFollowing-v0", speed_mode="acceleration")
    kw = {"rate": 3.0, "leak": 0.1, "speed_range": (40.0, 100.0), **kw}
    return SpeedCommandWrapper(env, SpeedTrackingController(), **kw)


def test_speed_command_moves_a_held_target_that_the_controller_follows():
    env = command_env()
    _, info = env.reset(seed=0)
    base = env.base_speed
    config = env.unwrapped.config
    assert info["target_speed"] == base == config.wheel_speed(config.optimal_speed)
    for _ in range(3):  # equal pedals: no command, the target stays
        _, _, _, _, info = env.step(np.array([0.0, 0.5, 0.5]))
        assert info["target_speed"] == base
    target = base
    for _ in range(4):  # full gas: +3 rad/s a step, less a tenth of the gap
        wheel = np.float64(info["wheel_speed"])
        _, _, _, _, info = env.step(np.array([0.0, 1.0, 0.0]))
        target = target + 3.0 - 0.1 * (target - base)
        assert info["target_speed"] == pytest.approx(target)
        np.testing.assert_array_equal(info["applied_action"], [0.0, 1.0, 0.0])  # the command
        gas, brake = SpeedTrackingController().gas_brake(wheel, target)
        assert env.unwrapped.applied_action[1:].tolist() == [gas, brake]  # the car's pedals
    for _ in range(100):  # held full brake: the target settles at base - rate / leak
        _, _, _, _, info = env.step(np.array([0.0, -5.0, 2.0]))  # clipped to gas 0, brake 1
    assert info["target_speed"] == pytest.approx(base - 30.0, abs=0.01)
    np.testing.assert_array_equal(info["applied_action"][1:], [0.0, 1.0])
    env = command_env(speed_range=(50.0, 100.0))
    env.reset(seed=0)
    for _ in range(100):  # ... unless the range stops it first
        _, _, _, _, info = env.step(np.array([0.0, 0.0, 1.0]))
    assert info["target_speed"] == 50.0


def test_speed_command_refuses_nan_and_pedal_physics_off():
    env = command_env()
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match="finite"):
        env.step(np.array([0.0, np.nan, 0.0]))
    assert env.unwrapped.target_speed == env.base_speed  # nothing moved
    with pytest.raises(ValueError, match="acceleration"):
        SpeedCommandWrapper(gym.make("PathFollowing-v0"), SpeedTrackingController(), 3, 0.1,
                            (40, 100))  # fmt: skip


@pytest.mark.parametrize("speed", [44.0, 52.0, 66.0, 90.0])
def test_holding_command_holds_the_target_in_the_wrapper(speed):
    """What the last stage's entry relabels a stored row with (the command that holds the
    row's wheel speed) is checked against the wrapper's own dynamics; the old relabel, equal
    pedals, lets the target drift back to the base speed."""
    env = command_env(base_speed=66.0)  # full.yaml's
    env.reset(seed=0)
    gas, brake, held = env.holding_command(np.array(speed))
    assert held and 0.0 <= brake <= 1.0 and 0.0 <= gas <= 1.0
    assert gas + brake == pytest.approx(1.0)
    env.unwrapped.target_speed = speed
    for _ in range(100):
        _, _, _, _, info = env.step(np.array([0.0, gas, brake]))
        assert info["target_speed"] == pytest.approx(speed, abs=1e-9)
    env.reset(seed=0)
    env.unwrapped.target_speed = speed
    for _ in range(20):
        _, _, _, _, info = env.step(np.array([0.0, 0.5, 0.5]))
    drift = env.base_speed + (speed - env.base_speed) * 0.9**20
    assert info["target_speed"] == pytest.approx(drift)


def test_holding_command_refuses_what_no_command_holds():
    env = command_env(leak=0.5, base_speed=66.0)  # 3 rad/s against half the gap: +-6 at most
    speeds = torch.tensor([30.0, 61.0, 72.0, 73.0, 101.0])
    gas, brake, held = env.holding_command(speeds)
    # below 40; held; the pedals' limit; beyond it; above 100
    assert held.tolist() == [False, True, True, False, False]
    assert isinstance(gas, torch.Tensor) and gas[2].item() == pytest.approx(1.0)


def test_speed_command_reset_observes_the_commands_target():
    inner = gym.make("PathFollowing-v0", speed_mode="acceleration", observe_target_speed=True)
    env = SpeedCommandWrapper(inner, SpeedTrackingController(), 3.0, 0.1, (40.0, 100.0))
    obs, info = env.reset(seed=3)
    config = env.unwrapped.config
    assert obs[-1] == pytest.approx(config.speed_feature(env.base_speed))
    assert info["target_speed"] == env.base_speed
