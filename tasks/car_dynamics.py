"""CarRacing's wheel dynamics for one physics step, in plain floats.

Hand-written, as no library offers it: this is gymnasium's ``Car.step``
(``gymnasium/envs/box2d/car_dynamics.py``) line for line, with each numpy call on a Python float
(``np.sign``, ``np.square``, ``np.sqrt``: four a wheel) replaced by its plain-float equivalent, and
the wheel's forward vector derived from its side vector instead of a second Box2D call.
Squaring, a correctly rounded square root, the sign and that derivation are exact in IEEE 754, so
every wheel speed and force, and so every Box2D state, is bit for bit the same
(``tests/test_car_dynamics.py`` drives both side by side). After Box2D's own ``world.Step`` it is
the env step's largest cost; most of what is left of it is Box2D's attribute access.
"""

from __future__ import annotations

import math

from gymnasium.envs.box2d.car_dynamics import (
    ENGINE_POWER,
    FRICTION_LIMIT,
    SIZE,
    WHEEL_MOMENT_OF_INERTIA,
    Car,
)

_FORCE_SCALE = 205000 * SIZE * SIZE  # gymnasium's "random coefficient to cut oscillations"
_GRASS_FRICTION = FRICTION_LIMIT * 0.6
_BRAKE_FORCE = 15  # rad/s a step at full brake (below 0.9)


def _sign(x: float) -> float:
    """``np.sign`` of a finite float, as a float."""
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def step_car(car: Car, dt: float) -> None:
    """Apply one step's steering motor, engine, brake and tyre forces to ``car``'s wheels, as
    ``car.step(dt)`` does (dt in seconds); ``world.Step`` then integrates them."""
    for w in car.wheels:
        diff = w.steer - w.joint.angle
        w.joint.motorSpeed = _sign(diff) * min(50.0 * abs(diff), 3.0)

        grass = True
        friction_limit = _GRASS_FRICTION
        for tile in w.tiles:
            friction_limit = max(friction_limit, FRICTION_LIMIT * tile.road_friction)
            grass = False

        # One rotation instead of gymnasium's two: Box2D's GetWorldVector((0, 1)) is
        # (c * 0 - s * 1, s * 0 + c * 1) in float32, which these double operations on its
        # (c, s) reproduce exactly, signed zeros included. b2Vec2's .x/.y read each component
        # in half the time of [0]/[1], and each is read once.
        side = w.GetWorldVector((1, 0))
        side_x, side_y = side.x, side.y
        forw_x, forw_y = side_x * 0.0 - side_y, side_y * 0.0 + side_x
        v = w.linearVelocity
        v_x, v_y = v.x, v.y
        vf = forw_x * v_x + forw_y * v_y
        vs = side_x * v_x + side_y * v_y

        omega = w.omega
        omega += dt * ENGINE_POWER * w.gas / WHEEL_MOMENT_OF_INERTIA / (abs(omega) + 5.0)
        car.fuel_spent += dt * ENGINE_POWER * w.gas

        brake = w.brake
        if brake >= 0.9:
            omega = 0
        elif brake > 0:
            val = _BRAKE_FORCE * brake
            if abs(val) > abs(omega):
                val = abs(omega)
            omega += -_sign(omega) * val
        w.phase += omega * dt

        f_force = (-vf + omega * w.wheel_rad) * _FORCE_SCALE
        p_force = -vs * _FORCE_SCALE
        force = math.sqrt(f_force * f_force + p_force * p_force)

        # Skid marks, which only the renderer draws: gymnasium's bookkeeping unchanged.
        if force > 2.0 * friction_limit:
            if (
                w.skid_particle
                and w.skid_particle.grass == grass
                and len(w.skid_particle.poly) < 30
            ):
                w.skid_particle.poly.append((w.position[0], w.position[1]))
            elif w.skid_start is None:
                w.skid_start = w.position
            else:
                w.skid_particle = car._create_particle(w.skid_start, w.position, grass)
                w.skid_start = None
        else:
            w.skid_start = None
            w.skid_particle = None

        if force > friction_limit:
            f_force = f_force / force * friction_limit
            p_force = p_force / force * friction_limit

        w.omega = omega - dt * f_force * w.wheel_rad / WHEEL_MOMENT_OF_INERTIA
        w.ApplyForceToCenter(
            (p_force * side_x + f_force * forw_x, p_force * side_y + f_force * forw_y),
            True,
        )
