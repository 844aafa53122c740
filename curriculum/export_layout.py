"""What an exported policy's sidecar says about its inputs and outputs: each observation
feature (quantity, unit, scaling, look-ahead distance), each action (bounds, who drives it),
and what a receiver must apply after the graph where the stage's env applies something that
is not a function of the observation (a speed controller, the speed-command filter)."""

from __future__ import annotations

import math
from typing import Any

from curriculum.config import StageConfig
from tasks.config import SPEED_FLOOR, SPEED_SPAN, TaskConfig
from tasks.path_following import SLIP_SCALE, YAW_RATE_SCALE
from tasks.track import ROAD_HALF_WIDTH

ACTIONS = ("steer", "gas", "brake")
ACTION_BOUNDS = {"steer": (-1.0, 1.0), "gas": (0.0, 1.0), "brake": (0.0, 1.0)}
REFERENCE = "docs/reference.md#observation"
MOTION = {  # TaskConfig.observe_motion: name -> (quantity, unit, what shows as 1)
    "yaw_rate": (
        "the hull's angular velocity (Box2D's, counter-clockwise positive)",
        "rad/s",
        YAW_RATE_SCALE,
    ),
    "lateral_velocity": (
        "the car's velocity along the hull's local x axis (sideways; forward is local y)",
        "world units/s",
        SLIP_SCALE,
    ),
    "wheel_slip": (
        "the faster driven rear wheel's ground speed (omega * wheel radius) less the "
        "car's forward speed",
        "world units/s",
        SLIP_SCALE,
    ),
}


def _speed_scaling(task: TaskConfig) -> dict[str, Any]:
    lo, hi = task.resolved_speed_obs_range()
    scale = SPEED_SPAN / (hi - lo)
    return {
        "unit": "rad/s",
        "scaling": f"(v - {lo:g}) * {SPEED_SPAN:g} / ({hi:g} - {lo:g}) + {SPEED_FLOOR:g}",
        "scale": scale,
        "offset": SPEED_FLOOR - lo * scale,
    }


def observation_layout(task: TaskConfig, names: list[str]) -> list[dict[str, Any]]:
    """One entry per observation feature, in the order of the input vector: ``quantity``,
    ``unit``, ``scaling`` (how the observed value comes from the quantity; ``scale`` and
    ``offset``: value = quantity * scale + offset) and, for a look-ahead, ``distance_ahead``
    in world units."""
    forced = not task.acceleration
    lookahead = iter(task.lookahead)
    out = []
    for index, name in enumerate(names):
        if name == "heading_error":
            entry = {
                "quantity": "track heading at the reference point minus the car's heading, "
                "wrapped to [-pi, pi); positive: the track turns counter-clockwise of the car "
                "(steer left)",
                "unit": "rad",
                "scaling": "heading_error * 2 / pi",
                "scale": 2.0 / math.pi,
                "offset": 0.0,
            }
        elif name == "cte":
            entry = {
                "quantity": "signed distance of the car's centre from the centre line; "
                "positive: the car is left of the line (steer right)",
                "unit": "world units",
                "scaling": f"cte / {ROAD_HALF_WIDTH:g} (the road's half-width)",
                "scale": 1.0 / ROAD_HALF_WIDTH,
                "offset": 0.0,
                "off_road_beyond": task.off_road_cte,
            }
        elif name == "speed":
            quantity = (
                "the wheels' forced constant angular speed"
                if forced
                else "the rear wheel's angular speed (Car.wheels[3].omega)"
            )
            entry = {"quantity": quantity, **_speed_scaling(task)}
        elif name.startswith("heading_change_"):
            entry = {
                "quantity": "change of the centre line's heading from the reference point to "
                "the point distance_ahead further along it (round(distance / the track's mean "
                "point spacing) points on), wrapped to [-pi, pi); positive: the track turns left",
                "unit": "rad",
                "scaling": "heading_change / pi",
                "scale": 1.0 / math.pi,
                "offset": 0.0,
                "distance_ahead": next(lookahead),
            }
        elif name == "target_speed":
            entry = {"quantity": "the target wheel speed", **_speed_scaling(task)}
        elif name in MOTION:
            quantity, unit, scale = MOTION[name]
            entry = {
                "quantity": quantity,
                "unit": unit,
                "scaling": f"{name} / {scale:g}",
                "scale": 1.0 / scale,
                "offset": 0.0,
            }
        else:  # a feature this description does not know: say so rather than guess
            entry = {"quantity": "undocumented"}
        out.append({"index": index, "name": name, **entry})
    return out


def action_roles(stage: StageConfig, act_dim: int) -> dict[str, str]:
    """Who drives each action: ``policy`` (the graph's output is what the car receives),
    ``speed_command`` (the graph's output commands a target speed), ``speed_controller`` (a
    masked dimension: the receiver's speed controller drives it) or ``unused`` (a forced wheel
    speed: the car ignores it)."""
    roles = {}
    for name, masked in zip(ACTIONS[:act_dim], stage.masked, strict=False):
        if name == "steer":
            roles[name] = "policy"
        elif stage.speed_mode != "acceleration":
            roles[name] = "unused"
        elif masked:
            roles[name] = "speed_controller"
        elif stage.speed_command is not None:
            roles[name] = "speed_command"
        else:
            roles[name] = "policy"
    return roles


def action_layout(stage: StageConfig, act_dim: int) -> list[dict[str, Any]]:
    """One entry per action output: name, bounds, meaning and who drives it (action_roles)."""
    meaning = {
        "steer": "+1 full right, -1 full left",
        "gas": "pedal: 0 none, 1 full",
        "brake": "pedal: 0 none, 1 full (the wheels lock from 0.9)",
    }
    roles = action_roles(stage, act_dim)
    out = []
    for index, name in enumerate(ACTIONS[:act_dim]):
        low, high = ACTION_BOUNDS[name]
        role = roles[name]
        entry = {"index": index, "name": name, "low": low, "high": high, "driven_by": role}
        entry["meaning"] = meaning[name]
        if role == "speed_command":
            entry["meaning"] = f"{name} command, 0 to 1: moves the target speed (after_the_graph)"
        elif role in ("unused", "speed_controller"):
            entry["meaning"] += "; the graph outputs 0 here (after_the_graph)"
        out.append(entry)
    return out


def _controller(stage: StageConfig) -> dict[str, Any]:
    c = stage.speed_controller
    return {
        **c.model_dump(),
        "law": "e = target - w (rad/s), w the rear wheel's angular speed when the observation "
        "was taken; gas = clip(gas_gain * e, 0, 1); brake = clip(-brake_gain * (e + deadband), "
        "0, max_brake)",
    }


def after_the_graph(stage: StageConfig) -> dict[str, Any]:
    """What the receiver applies between the graph's output and the car, where the stage's env
    applies what is not a function of the observation; ``kind`` names the case. ``stage`` as
    evaluated (StageConfig.evaluated), whose env the export's metrics are measured in."""
    task = stage.task_config()
    if stage.speed_mode != "acceleration":
        speed = (
            f"{task.speed:g} rad/s"
            if stage.speed_mode == "fixed"
            else f"one per episode, drawn {task.speed_distribution} from "
            f"{list(task.speed_range)} rad/s"
        )
        return {
            "kind": "forced_speed",
            "steps": [
                f"hold every wheel at a constant angular speed ({speed}) and send the steering; "
                "gas and brake are not used (the graph outputs 0)"
            ],
        }
    if any(stage.masked):
        return {
            "kind": "speed_controller",
            "steps": [
                "replace gas and brake (the graph outputs 0 there) with the speed "
                "controller's, towards a target wheel speed of the receiver's choosing "
                f"(the stage's evaluations drew it from {list(task.speed_range)} rad/s)",
                "then send [steer, gas, brake]",
            ],
            "speed_controller": _controller(stage),
        }
    if stage.speed_command is not None:
        command = stage.speed_command
        base = task.optimal_wheel_speed()
        low, high = command.speed_range
        return {
            "kind": "speed_command",
            "steps": [
                f"at the episode's start set target = base_speed ({base:g} rad/s)",
                "each step, with the graph's gas g and brake b: target = clip(target + rate * "
                f"(g - b) - leak * (target - base_speed), {low:g}, {high:g}), the target before "
                "this step on the right",
                "then gas and brake from the speed controller towards target, and send "
                "[steer, gas, brake]",
            ],
            "speed_command": {**command.model_dump(), "base_speed": base},
            "speed_controller": _controller(stage),
        }
    return {"kind": "none", "steps": ["send the graph's [steer, gas, brake] to the car"]}
