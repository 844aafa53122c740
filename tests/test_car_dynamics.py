"""tasks.car_dynamics.step_car against gymnasium's Car.step: the same Box2D state, bit for bit."""

import numpy as np
from gymnasium.envs.box2d.car_racing import FPS, CarRacing

from tasks.car_dynamics import step_car


def _state(env: CarRacing) -> list[float]:
    car = env.car
    values = [car.fuel_spent, len(car.particles)]
    for b in [car.hull, *car.wheels]:
        values += [*b.position, b.angle, *b.linearVelocity, b.angularVelocity]
    for w in car.wheels:
        values += [float(w.omega), w.phase, w.joint.motorSpeed]
    return values


def test_step_car_matches_gymnasiums_car_step():
    """Random steering, gas and brake (full, partial and none) on two stock CarRacings, one
    stepped by each; then a circle off the road, so grass friction and skid marks count too."""
    rng = np.random.default_rng(0)
    envs = [CarRacing(), CarRacing()]
    for env in envs:
        env.reset(seed=3)
    grass_steps = skid_steps = 0
    for step in range(600):
        steer = rng.uniform(-1, 1) if step < 300 else 0.7
        gas = rng.uniform(0, 1) if step % 50 < 35 else 0.0
        brake = rng.choice([0.0, rng.uniform(0, 0.9), 0.95], p=[0.7, 0.2, 0.1])
        for k, env in enumerate(envs):
            env.car.steer(-steer)
            env.car.gas(gas)
            env.car.brake(brake)
            if k == 0:
                env.car.step(1.0 / FPS)
            else:
                step_car(env.car, 1.0 / FPS)
            env.world.Step(1.0 / FPS, 6 * 30, 2 * 30)
        assert _state(envs[1]) == _state(envs[0]), f"diverged at step {step}"
        grass_steps += any(not w.tiles for w in envs[0].car.wheels)
        skid_steps += any(w.skid_start is not None for w in envs[0].car.wheels)
    assert grass_steps > 100 and skid_steps > 20  # the branches were driven
    for env in envs:
        env.close()
