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
        rule: how the reference segment is chosen (docs/reference.md#the-nearest-segment-rule).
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
        self._ax, self._ay = np.roll(self._x, 1), np.roll(self._y, 1)  # segment k's start
        dx = self._x - self._ax
        dy = self._y - self._ay
        length2 = dx * dx + dy * dy
        length = np.sqrt(length2)
        self.spacing = float(length.mean())
        # Arc length (world units) along the centre line from point 0: segment k starts at
        # arc_start[k] (segment 0, the closing one, at the last point) and runs along the unit
        # vector (ux, uy); a zero-length segment projects to its start.
        self.lap_length = float(length.sum())
        run = np.cumsum(length[1:])  # point 0 -> point k, k = 1..N-1
        self.arc_start = np.concatenate(([run[-1]], [0.0], run[:-1]))
        with np.errstate(divide="ignore", invalid="ignore"):
            ux = np.where(length > 0, dx / length, 0.0)
            uy = np.where(length > 0, dy / length, 0.0)
        self._ux, self._uy = ux, uy
        self._arc_rows = list(
            zip(
                *(a.tolist() for a in (self._ax, self._ay, ux, uy)),
                self.arc_start.tolist(),
                strict=True,
            )
        )
        if rule == "paper":
            # Segments 1..N-1 only. A zero-length segment gets t = NaN, which fails |t| <= 1
            # and falls to its end points, as the scalar loop does.
            with np.errstate(divide="ignore", invalid="ignore"):
                self._nx, self._ny = dx[1:] / length[1:], dy[1:] / length[1:]
            self._length = length[1:]
            # The one-pose search (the env step's) in two passes, see _paper_one.
            # |p - a_k|^2 = |a_k|^2 - 2 p.a_k + |p|^2 as one matrix-vector product; rows are
            # the segments' start points (point k starts segment k + 1).
            starts = np.stack([self._x[:-1], self._y[:-1]], axis=1)
            self._starts = np.column_stack([starts, np.einsum("ij,ij->i", starts, starts)])
            self._pvec = np.array([0.0, 0.0, 1.0])  # (-2 px, -2 py, 1)
            self._start_d2 = np.empty(len(starts))
            self._max_start2 = float(self._starts[:, 2].max())  # the rounding's scale
            self._max_length = float(np.nanmax(self._length))
            self._segments = list(
                zip(
                    *(a.tolist() for a in (self._nx, self._ny, self._length)),
                    strict=True,
                )
            )
        else:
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
        """The paper's rule for one position, in two passes (the env step's fast path).

        Every segment's distance d_k is at most |p - a_k| (its start point) and at least
        |p - a_k| - L_k, so only segments with |p - a_k| <= min_j |p - a_j| + max L can win.
        One vectorised pass finds those few (about 5 of 300); the second runs the scalar
        rule on them alone, in index order, with the float operations of the tests' loop.

        The first pass takes |p - a_k|^2 - |p|^2 from one product (fewer numpy calls than
        forming p - a_k). Its rounding, a few ulp of (|p| + |a|)^2 (about 1e-11 on the
        playfield), stays inside ``tol``; the slacks only ever admit more candidates, so the
        winner is always among them."""
        self._pvec[0], self._pvec[1] = -2.0 * px, -2.0 * py
        shifted = np.dot(self._starts, self._pvec, out=self._start_d2)  # |p - a_k|^2 - |p|^2
        pp = px * px + py * py
        tol = 1e-8 + 1e-12 * (pp + self._max_start2)
        reach = math.sqrt(max(shifted.min() + pp, 0.0) + tol) + self._max_length
        candidates = (shifted <= reach * reach * (1.0 + 1e-9) + tol - pp).nonzero()[0]
        best, best_i = math.inf, 1
        rows = self._rows
        for k in candidates.tolist():
            nx, ny, length = self._segments[k]
            ax, ay = rows[k][0], rows[k][1]
            bx, by = rows[k + 1][0], rows[k + 1][1]
            rx, ry = px - ax, py - ay
            t = (rx * nx + ry * ny) / length if length > 0 else math.nan
            if abs(t) <= 1.0:
                d = abs(nx * ry - ny * rx)
            else:
                qx, qy = px - bx, py - by
                d = min(math.sqrt(rx * rx + ry * ry), math.sqrt(qx * qx + qy * qy))
            if d < best:
                best, best_i = d, k + 1
        return best_i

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

    def arc_length(
        self, position: np.ndarray | tuple[float, float], index: np.ndarray | int | None = None
    ) -> np.ndarray:
        """Distance along the centre line from point 0 (world units, in [0, lap_length) up to
        the projection's overhang): the start of the reference segment plus the position's
        projection onto it.

        Args:
            position: shape (2,) or (M, 2), world units.
            index: the reference segments, shape () or (M,); by default :meth:`nearest_segment`.
        Returns:
            float array of shape () or (M,).
        """
        p = np.asarray(position, dtype=np.float64)
        i = self.nearest_segment(p) if index is None else np.asarray(index)
        along = (p[..., 0] - self._ax[i]) * self._ux[i] + (p[..., 1] - self._ay[i]) * self._uy[i]
        return self.arc_start[i] + along

    def arc_length_at(self, index: int, x: float, y: float) -> float:
        """:meth:`arc_length` of one position on segment ``index``, in plain floats."""
        ax, ay, ux, uy, start = self._arc_rows[index]
        return start + (x - ax) * ux + (y - ay) * uy

    def advance(self, arc_from: float | np.ndarray, arc_to: float | np.ndarray) -> float:
        """Signed distance (world units) from one arc length to the next, the shorter way
        round the loop: continuous across the lap line, where the arc length wraps to 0."""
        half = 0.5 * self.lap_length
        return (arc_to - arc_from + half) % self.lap_length - half

    def heading_steps(self) -> np.ndarray:
        """Change of track heading from each point to the next, shape (N,), radians wrapped to
        [-pi, pi); positive turns left. Entry k is point k -> k+1 (the last closes the loop)."""
        return wrap_angle(np.roll(self.beta, -1) - self.beta)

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
