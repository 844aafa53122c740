"""Track geometry for path following: nearest centre-line segment, signed CTE, heading error.

The track is CarRacing's own: ``CarRacing._create_track`` fills ``env.track`` with rows
``(alpha, beta, x, y)``, one per centre-line point, about 3.5 world units apart. Segment ``i``
joins point ``i-1`` to point ``i`` (segment 0 closes the loop from the last point), exactly as
CarRacing builds tile ``i``. Everything here is vectorised over all segments with numpy.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

ROAD_HALF_WIDTH = 7.0
"""The paper's ``w``: CTE is normalised by it and the car is off road beyond it (world units)."""


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles (radians) to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


SegmentRule = Literal["paper", "nearest"]
SEGMENT_RULES: tuple[str, ...] = ("paper", "nearest")


class TrackGeometry:
    """Closed centre line of one track, with per-segment arrays precomputed once per reset.

    Args:
        track: array-like of shape (N, 4) with rows ``(alpha, beta, x, y)`` as CarRacing makes
            them; ``beta`` (radians) is the track's heading parameter at the point and the
            direction of travel is ``(-sin beta, cos beta)``.
        rule: how the reference segment is chosen (REFERENCE.md, "Observation").
            ``"paper"``, the authors' code: segments 1..N-1 only (the closing segment is never
            searched); a segment's distance is the distance to its infinite line while the
            position projects within one segment length of its start (``|t| <= 1``), else the
            nearer of its two end points. ``"nearest"``: the true point-to-segment distance,
            closing segment included. Either way the smallest distance wins, the lowest index
            on an exact tie, and the result is the segment's end point ``i``.

    Both rules are computed with the same float operations, in the same order, as the scalar
    loop in ``tests/test_geometry.py``, so ties resolve identically.
    """

    def __init__(self, track: np.ndarray | list, rule: SegmentRule = "paper") -> None:
        track = np.asarray(track, dtype=np.float64)
        if track.ndim != 2 or track.shape[1] != 4 or len(track) < 3:
            raise ValueError(f"track must have shape (N>=3, 4), got {track.shape}")
        if rule not in SEGMENT_RULES:
            raise ValueError(f"segment rule must be one of {SEGMENT_RULES}, got {rule!r}")
        self.rule = rule
        self.beta = track[:, 1].copy()
        self.points = track[:, 2:4].copy()
        self._x, self._y = self.points[:, 0].copy(), self.points[:, 1].copy()
        # Segment k of these arrays runs point k-1 -> point k (k = 0 closes the loop).
        dx = self._x - np.roll(self._x, 1)
        dy = self._y - np.roll(self._y, 1)
        length2 = dx * dx + dy * dy
        length = np.sqrt(length2)
        self.segment_length = length  # (N,), world units; [k] is segment k's
        self.spacing = float(length.mean())
        if rule == "paper":
            # Segments 1..N-1 only. A zero-length segment gets t = NaN, which fails |t| <= 1
            # and falls to its end points, as the scalar loop does.
            with np.errstate(divide="ignore", invalid="ignore"):
                self._nx, self._ny = dx[1:] / length[1:], dy[1:] / length[1:]
            self._length = length[1:]
            # Work buffers for the one-pose search, and their views, made once: at ~15 numpy
            # calls a step on arrays of ~300, allocation would be a fair share of the cost.
            self._xy = np.stack([self._x, self._y])
            self._n = np.stack([self._nx, self._ny])
            self._p = np.empty((2, 1))
            self._r, self._sq = np.empty((2, len(track))), np.empty((2, len(track)))
            self._r_h, self._sq_h = self._r[:, :-1], self._sq[:, :-1]
            self._dist, self._to_point = np.empty(len(track) - 1), np.empty(len(track))
            self._inside = np.empty(len(track) - 1, dtype=bool)
        else:
            self._ax, self._ay = np.roll(self._x, 1), np.roll(self._y, 1)
            self._dx, self._dy = dx, dy
            self._length2 = length2
        self.cos_beta = np.cos(self.beta)
        self.sin_beta = np.sin(self.beta)
        # Plain-float copies for the one-pose path: indexing lists beats numpy scalars.
        self._rows = list(
            zip(
                *(a.tolist() for a in (self._x, self._y, self.cos_beta, self.sin_beta, self.beta)),
                strict=True,
            )
        )

    def __len__(self) -> int:
        return len(self.points)

    def nearest_segment(self, position: np.ndarray | tuple[float, float]) -> np.ndarray:
        """Index of the reference segment for each position (its end point's index), by
        this geometry's ``rule``.

        Args:
            position: shape (2,) or (M, 2), world units.
        Returns:
            int array of shape () or (M,).
        """
        p = np.asarray(position, dtype=np.float64)
        return self._nearest(p[..., 0, None], p[..., 1, None])

    def _nearest(self, px: float | np.ndarray, py: float | np.ndarray) -> np.ndarray:
        """Reference segment of positions given as floats or arrays of shape (M, 1).

        Hand-written, as no library does it: the paper's rule is not a nearest-point query. The
        float operations and their order are those of the scalar loop in the tests.
        """
        if self.rule == "paper":
            rx, ry = px - self._x, py - self._y  # (M, N): point k -> position
            to_point = np.sqrt(rx * rx + ry * ry)
            rx, ry = rx[..., :-1], ry[..., :-1]  # from segment k+1's start, point k
            t = (rx * self._nx + ry * self._ny) / self._length
            line = np.abs(self._nx * ry - self._ny * rx)
            ends = np.minimum(to_point[..., :-1], to_point[..., 1:])
            return np.where(np.abs(t) <= 1.0, line, ends).argmin(axis=-1) + 1
        rx = px - self._ax  # (..., N): segment k's start, point k-1 -> position
        ry = py - self._ay
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (rx * self._dx + ry * self._dy) / self._length2
        t = np.where(self._length2 > 0.0, np.minimum(np.maximum(t, 0.0), 1.0), 0.0)
        ex, ey = rx - t * self._dx, ry - t * self._dy
        return np.sqrt(ex * ex + ey * ey).argmin(axis=-1)

    def _paper_one(self, px: float, py: float) -> int:
        """The paper's rule for one position: the batched arithmetic on (x, y) row pairs, in
        preallocated buffers, so a step costs 15 numpy calls."""
        r, sq = self._r, self._sq  # (2, N): p - p_k and its square, per point k
        r_h, sq_h = self._r_h, self._sq_h  # (2, N-1) views: from the start of segments 1..N-1
        dist, inside = self._dist, self._inside  # (N-1,)
        self._p[0, 0], self._p[1, 0] = px, py
        np.subtract(self._p, self._xy, out=r)
        np.multiply(r, r, out=sq)
        to_point = np.sqrt(np.add(sq[0], sq[1], out=self._to_point), out=self._to_point)
        np.multiply(r_h, self._n, out=sq_h)  # t = ((p - a).n) / L
        t = np.divide(np.add(sq_h[0], sq_h[1], out=dist), self._length, out=dist)
        np.less_equal(np.abs(t, out=t), 1.0, out=inside)
        np.multiply(r_h[::-1], self._n, out=sq_h)  # (ry nx, rx ny): the line's distance
        line = np.abs(np.subtract(sq_h[0], sq_h[1], out=sq_h[0]), out=sq_h[0])
        np.minimum(to_point[:-1], to_point[1:], out=dist)  # the nearer end point
        np.copyto(dist, line, where=inside)
        return int(dist.argmin()) + 1

    def errors(
        self, position: np.ndarray | tuple[float, float], angle: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest index, signed cross-track error and heading error.

        Args:
            position: car hull position, shape (2,) or (M, 2), world units.
            angle: car hull angle(s), radians (Box2D's, unwrapped).
        Returns:
            ``(i, cte, heading_error)``: segment index; CTE in world units, positive when the car
            is left of the centre line (minus the first component of ``p - p_i`` in the track
            frame of point i); heading error ``beta_i - angle`` wrapped to [-pi, pi), radians.
        """
        i = self.nearest_segment(position)
        d = np.asarray(position, dtype=np.float64) - self.points[i]
        cte = -(self.cos_beta[i] * d[..., 0] + self.sin_beta[i] * d[..., 1])
        heading = wrap_angle(self.beta[i] - np.asarray(angle, dtype=np.float64))
        return i, cte, heading

    def errors_at(self, x: float, y: float, angle: float) -> tuple[int, float, float]:
        """:meth:`errors` for one pose, in plain floats (the env step's fast path)."""
        i = self._paper_one(x, y) if self.rule == "paper" else int(self._nearest(x, y))
        px, py, cos_b, sin_b, beta = self._rows[i]
        cte = -(cos_b * (x - px) + sin_b * (y - py))
        heading = (beta - angle + math.pi) % (2.0 * math.pi) - math.pi
        return i, cte, heading

    def heading_change_ahead(self, index: int, distances: np.ndarray) -> np.ndarray:
        """Change of track heading from point ``index`` to the points ``distances`` ahead.

        Args:
            index: current segment/point index.
            distances: shape (K,), world units along the centre line.
        Returns:
            shape (K,), radians wrapped to [-pi, pi); positive turns left.
        """
        steps = np.rint(np.asarray(distances) / self.spacing).astype(np.int64)
        return wrap_angle(self.beta[(index + steps) % len(self)] - self.beta[index])
