"""Vectorised track geometry against scalar loops that follow the definitions word for word
(the nearest-segment rule, cross-track and heading errors: docs/reference.md)."""

import math

import gymnasium as gym
import numpy as np
import pytest

from tasks.rewards import TERM_NAMES
from tasks.track import TrackGeometry, wrap_angle


def paper_segment(track, px, py):
    """The authors' nearest-segment rule, word for word: segments i = 1 .. N-1 from
    a = p_{i-1} to b = p_i; the distance to the infinite line when |t| <= 1, else the nearer end
    point; the first strictly smaller distance wins."""
    best, best_i = math.inf, None
    for i in range(1, len(track)):
        ax, ay = track[i - 1][2], track[i - 1][3]
        bx, by = track[i][2], track[i][3]
        dx, dy = bx - ax, by - ay
        length = math.sqrt(dx * dx + dy * dy)
        rx, ry = px - ax, py - ay
        qx, qy = px - bx, py - by
        ends = min(math.sqrt(rx * rx + ry * ry), math.sqrt(qx * qx + qy * qy))
        if length == 0:
            d = ends
        else:
            nx, ny = dx / length, dy / length
            t = (rx * nx + ry * ny) / length
            d = abs(nx * ry - ny * rx) if abs(t) <= 1 else ends
        if d < best:
            best, best_i = d, i
    return best_i


def nearest_segment(track, px, py):
    """The true nearest segment, closing segment (last point -> point 0) included."""
    best, best_i = math.inf, None
    for i in range(len(track)):
        ax, ay = track[i - 1][2], track[i - 1][3]
        dx, dy = track[i][2] - ax, track[i][3] - ay
        length2 = dx * dx + dy * dy
        rx, ry = px - ax, py - ay
        t = 0.0 if length2 == 0 else max(0.0, min(1.0, (rx * dx + ry * dy) / length2))
        ex, ey = rx - t * dx, ry - t * dy
        d = math.sqrt(ex * ex + ey * ey)
        if d < best:
            best, best_i = d, i
    return best_i


SCALAR_RULES = {"paper": paper_segment, "nearest": nearest_segment}


def brute_force(track, position, angle, rule="paper"):
    """Reference segment by a scalar loop; the CTE and heading error at its end point, as
    defined (the track frame of point i, the heading wrapped to [-pi, pi])."""
    px, py = position
    best_i = SCALAR_RULES[rule](track, px, py)
    beta = track[best_i][1]
    rx, ry = px - track[best_i][2], py - track[best_i][3]
    cte = -(math.cos(beta) * rx + math.sin(beta) * ry)
    heading = (beta - angle + math.pi) % (2 * math.pi) - math.pi
    return best_i, cte, heading


def straight_then_corner():
    """North along x = 0 from y = 0 to 8, then east along y = 8: exact ties on the straights."""
    xy = [(0, 0), (0, 4), (0, 8), (4, 8), (8, 8), (12, 8), (12, 0)]
    return np.array([(0.0, 0.0, float(x), float(y)) for x, y in xy])


def random_track(seed):
    env = gym.make("CarRacing-v3").unwrapped
    env.reset(seed=seed)
    track = np.array(env.track)
    env.close()
    return track


@pytest.mark.parametrize("rule", ["paper", "nearest"])
@pytest.mark.parametrize("seed", [0, 7, 123])
def test_matches_scalar_loop_on_random_poses(seed, rule):
    track = random_track(seed)
    geometry = TrackGeometry(track, rule)
    rng = np.random.default_rng(seed)
    anchors = track[rng.integers(len(track), size=300), 2:4]
    positions = anchors + rng.normal(0, 6, size=anchors.shape)
    angles = rng.uniform(-20, 20, size=300)  # Box2D angles are unwrapped
    for p, a in zip(positions, angles, strict=True):
        i, cte, heading = geometry.errors(p, a)
        bi, bcte, bheading = brute_force(track, p, a, rule)
        assert i == bi  # exact: the same float operations, so ties resolve alike
        assert cte == pytest.approx(bcte, abs=1e-9)
        assert heading == pytest.approx(bheading, abs=1e-9)
        assert geometry.errors_at(p[0], p[1], a) == pytest.approx((bi, bcte, bheading), abs=1e-9)
    # The batched call agrees with the single-pose calls.
    i_all, cte_all, _ = geometry.errors(positions, angles)
    expected = [brute_force(track, p, a, rule)[0] for p, a in zip(positions, angles, strict=True)]
    assert expected == list(i_all)
    assert cte_all.shape == (300,)


def test_the_two_rules_differ_on_real_tracks():
    # Outside bends the paper's rule takes the next segment's extended line: on a sample of
    # poses around a real track the two rules must disagree somewhere, and agree mostly.
    track = random_track(7)
    rng = np.random.default_rng(1)
    positions = track[rng.integers(len(track), size=2000), 2:4] + rng.normal(0, 4, (2000, 2))
    paper = TrackGeometry(track, "paper").nearest_segment(positions)
    nearest = TrackGeometry(track, "nearest").nearest_segment(positions)
    assert 0.0 < np.mean(paper != nearest) < 0.5


def test_exact_ties_go_to_the_first_segment():
    track = straight_then_corner()
    for rule in ("paper", "nearest"):
        # (2, 4): segment 1 ends and segment 2 starts at (0, 4), both exactly 2 away.
        assert int(TrackGeometry(track, rule).nearest_segment((2.0, 4.0))) == 1
        assert SCALAR_RULES[rule](track, 2.0, 4.0) == 1
    # (2, 2) projects inside segment 1 (t = 0.5) and half a length before segment 2's start
    # (t = -0.5): under the paper's rule both measure 2 to the same line, and the first wins.
    assert int(TrackGeometry(track, "paper").nearest_segment((2.0, 2.0))) == 1
    assert paper_segment(track, 2.0, 2.0) == 1


@pytest.mark.parametrize("shift", [(0.0, 0.0), (300.0, -300.0), (30000.0, 20000.0)])
def test_one_pose_path_resolves_ties_and_bends_as_the_scalar_loop(shift):
    # errors_at (the env step's path) shortlists candidates from |p - a|^2 - |p|^2, whose
    # rounding grows with the coordinates: far from the origin it must still keep every tie.
    sx, sy = shift
    track = straight_then_corner() + np.array([0.0, 0.0, sx, sy])
    geometry = TrackGeometry(track, "paper")
    for x, y in [(2.0, 4.0), (2.0, 2.0), (-1.0, 9.5), (6.0, 0.5), (0.0, 4.0), (12.0, 4.0)]:
        i = geometry.errors_at(x + sx, y + sy, 0.0)[0]
        assert (
            i
            == paper_segment(track, x + sx, y + sy)
            == int(geometry.nearest_segment((x + sx, y + sy)))
        )


def test_paper_rule_measures_to_the_next_segments_line_outside_a_bend():
    # (-1, 9.5) lies outside the corner at (0, 8). Segment 3 runs (0, 8) -> (4, 8); the car
    # projects a quarter length before its start (t = -0.25), so the paper's rule measures
    # 1.5 to its extended line, nearer than the corner point (1.80) that the true rule finds.
    track = straight_then_corner()
    assert int(TrackGeometry(track, "paper").nearest_segment((-1.0, 9.5))) == 3
    assert int(TrackGeometry(track, "nearest").nearest_segment((-1.0, 9.5))) == 2  # tie 2/3
    assert paper_segment(track, -1.0, 9.5) == 3 and nearest_segment(track, -1.0, 9.5) == 2


def test_paper_rule_never_searches_the_closing_segment():
    # The closing segment runs (12, 0) -> (0, 0). A car half a unit from it is measured to it
    # (index 0) by the true rule; the paper's measures 6 to the lines of segments 1 and 6, and
    # the first of the tie wins.
    track = straight_then_corner()
    assert int(TrackGeometry(track, "nearest").nearest_segment((6.0, 0.5))) == 0
    assert int(TrackGeometry(track, "paper").nearest_segment((6.0, 0.5))) == 1
    assert paper_segment(track, 6.0, 0.5) == 1 and nearest_segment(track, 6.0, 0.5) == 0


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
    with pytest.raises(ValueError, match="segment rule"):
        TrackGeometry(straight_then_corner(), "closest")


def circle_track(n=60, radius=50.0):
    """Counter-clockwise circle: point k at angle 2 pi k / n, heading beta = angle (CarRacing's
    direction of travel (-sin beta, cos beta) is then the tangent)."""
    a = 2 * np.pi * np.arange(n) / n
    return np.stack([a, a, radius * np.cos(a), radius * np.sin(a)], axis=1)


@pytest.mark.parametrize("rule", ["paper", "nearest"])
def test_arc_length_follows_the_centre_line_and_wraps_at_the_lap_line(rule):
    track = circle_track()
    g = TrackGeometry(track, rule)
    chord = 2 * 50.0 * math.sin(math.pi / 60)
    assert g.lap_length == pytest.approx(60 * chord)
    # At each point: the arc length is the sum of the segment lengths from point 0.
    for k in (1, 7, 30):
        inside = track[k, 2:] * 0.999  # on the centre line, a hair inside the circle
        assert float(g.arc_length(inside)) == pytest.approx(k * chord, abs=0.2)
    # Halfway along segment 5 (point 4 -> point 5), 2 units inside the bend: the projection
    # (outside it, the paper's rule may measure to the next segment's line).
    mid = (track[4, 2:] + track[5, 2:]) / 2 * (1 - 2 / 50)
    assert float(g.arc_length(mid)) == pytest.approx(4.5 * chord, abs=0.1)
    # One-pose fast path agrees with the vectorised one.
    i = int(g.nearest_segment(mid))
    assert g.arc_length_at(i, *mid) == pytest.approx(float(g.arc_length(mid)))
    # The signed advance is continuous across the lap line and negative backwards.
    end, start = g.lap_length - 1.0, 0.5
    assert g.advance(end, start) == pytest.approx(1.5)
    assert g.advance(start, end) == pytest.approx(-1.5)
    assert g.advance(10.0, 12.5) == pytest.approx(2.5)


def test_progress_term_sums_to_the_distance_driven():
    from agents.classical import PIDSteering

    weights = {"centre": 0.0, "oscillation": 0.0, "off_road": 0.0, "progress": 1.0}
    env = gym.make("PathFollowing-v0", speed=50.0, reward_weights=weights, max_episode_steps=3000)
    obs, info = env.reset(seed=3)
    lap = env.unwrapped.geometry.lap_length
    pid, total, steps, reward = PIDSteering.tuned("fixed"), 0.0, 0, 0.0
    while True:
        obs, r, terminated, truncated, info = env.step(pid(obs))
        total += info["raw_reward_terms"][TERM_NAMES.index("progress")]
        reward += r
        steps += 1
        if terminated or truncated:
            break
    env.close()
    assert info["lap_complete"]
    # A whole lap, less the last tile or two the lap rule does not need the car to reach.
    assert 0.97 * lap < total <= lap
    assert reward == pytest.approx(total)  # the only term weighted
    # 50 rad/s is about 27 world units/s: about 0.54 a step.
    assert total / steps == pytest.approx(0.54, abs=0.03)
