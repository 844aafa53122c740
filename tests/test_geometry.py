"""Vectorised track geometry against a brute-force, pure-Python reading of REFERENCE.md."""

import math

import gymnasium as gym
import numpy as np
import pytest

from tasks.track import TrackGeometry, wrap_angle


def brute_force(track, position, angle):
    """Nearest segment by looping over every (i-1, i) pair; CTE and heading as REFERENCE.md."""
    px, py = position
    best, best_i = math.inf, None
    for i in range(len(track)):
        ax, ay = track[i - 1][2], track[i - 1][3]
        bx, by = track[i][2], track[i][3]
        dx, dy = bx - ax, by - ay
        length2 = dx * dx + dy * dy
        t = 0.0 if length2 == 0 else max(0.0, min(1.0, ((px - ax) * dx + (py - ay) * dy) / length2))
        d = math.hypot(px - (ax + t * dx), py - (ay + t * dy))
        if d < best:
            best, best_i = d, i
    beta = track[best_i][1]
    rx, ry = px - track[best_i][2], py - track[best_i][3]
    cte = -(math.cos(beta) * rx + math.sin(beta) * ry)
    heading = (beta - angle + math.pi) % (2 * math.pi) - math.pi
    return best_i, cte, heading


def random_track(seed):
    env = gym.make("CarRacing-v3").unwrapped
    env.reset(seed=seed)
    track = np.array(env.track)
    env.close()
    return track


@pytest.mark.parametrize("seed", [0, 7, 123])
def test_matches_brute_force_on_random_poses(seed):
    track = random_track(seed)
    geometry = TrackGeometry(track)
    rng = np.random.default_rng(seed)
    anchors = track[rng.integers(len(track), size=200), 2:4]
    positions = anchors + rng.normal(0, 6, size=anchors.shape)
    angles = rng.uniform(-20, 20, size=200)  # Box2D angles are unwrapped
    for p, a in zip(positions, angles, strict=True):
        i, cte, heading = geometry.errors(p, a)
        bi, bcte, bheading = brute_force(track, p, a)
        assert i == bi
        assert cte == pytest.approx(bcte, abs=1e-9)
        assert heading == pytest.approx(bheading, abs=1e-9)
        assert geometry.errors_at(p[0], p[1], a) == pytest.approx((bi, bcte, bheading), abs=1e-9)
    # The batched call agrees with the single-pose calls.
    i_all, cte_all, _ = geometry.errors(positions, angles)
    assert [brute_force(track, p, a)[0] for p, a in zip(positions, angles, strict=True)] == list(
        i_all
    )
    assert cte_all.shape == (200,)


def test_sign_convention_left_is_positive():
    # A straight track heading north (+y): beta = 0, travel direction (-sin 0, cos 0) = (0, 1).
    ys = np.arange(0.0, 100.0, 3.5)
    track = np.stack([np.zeros_like(ys), np.zeros_like(ys), np.zeros_like(ys), ys], axis=1)
    geometry = TrackGeometry(track)
    _, cte_left, _ = geometry.errors((-2.0, 50.0), 0.0)  # west of the line: the driver's left
    _, cte_right, _ = geometry.errors((3.0, 50.0), 0.0)
    assert cte_left == pytest.approx(2.0) and cte_right == pytest.approx(-3.0)
    _, _, heading = geometry.errors((0.0, 50.0), 0.3)  # car turned 0.3 rad left of the track
    assert heading == pytest.approx(-0.3)


def test_wrap_angle_and_lookahead():
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    track = random_track(3)
    geometry = TrackGeometry(track)
    ahead = geometry.heading_change_ahead(10, np.array([0.0, geometry.spacing * 5]))
    assert ahead[0] == 0.0
    assert ahead[1] == pytest.approx(wrap_angle(track[15, 1] - track[10, 1]))


def test_rejects_malformed_track():
    with pytest.raises(ValueError, match="shape"):
        TrackGeometry(np.zeros((5, 3)))
