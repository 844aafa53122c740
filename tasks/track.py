"""Track geometry for path following: nearest centre-line segment, signed CTE, heading error.

The track is CarRacing's own: ``CarRacing._create_track`` fills ``env.track`` with rows
``(alpha, beta, x, y)``, one per centre-line point, about 3.5 world units apart. Segment ``i``
joins point ``i-1`` to point ``i`` (segment 0 closes the loop from the last point), exactly as
CarRacing builds tile ``i``. Everything here is vectorised over all segments with numpy.
"""

from __future__ import annotations

import math

import numpy as np

ROAD_HALF_WIDTH = 7.0
"""The paper's ``w``: CTE is normalised by it and the car is off road beyond it (world units)."""


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles (radians) to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


class TrackGeometry:
    """Closed centre line of one track, with per-segment arrays precomputed once per reset.

    Args:
        track: array-like of shape (N, 4) with rows ``(alpha, beta, x, y)`` as CarRacing makes
            them; ``beta`` (radians) is the track's heading parameter at the point and the
            direction of travel is ``(-sin beta, cos beta)``.
    """

    def __init__(self, track: np.ndarray | list) -> None:
        track = np.asarray(track, dtype=np.float64)
        if track.ndim != 2 or track.shape[1] != 4 or len(track) < 3:
            raise ValueError(f"track must have shape (N>=3, 4), got {track.shape}")
        self.beta = track[:, 1].copy()
        self.points = track[:, 2:4].copy()
        # Points as complex numbers x + iy: the per-step search below is then about ten numpy
        # calls on arrays of N, which is what keeps the whole env step near 10k steps/s.
        self._z = self.points[:, 0] + 1j * self.points[:, 1]
        self._starts = np.roll(self._z, 1)  # segment i runs point i-1 -> point i
        self._deltas = self._z - self._starts
        length2 = np.abs(self._deltas) ** 2
        # A zero-length segment degenerates to its end point (t = 0 below).
        self._inv_length2 = np.divide(1.0, length2, out=np.zeros_like(length2), where=length2 > 0)
        # conj(d) / |d|^2, so one complex product gives the projection parameter t.
        self._projector = self._deltas.conjugate() * self._inv_length2
        self.cos_beta = np.cos(self.beta)
        self.sin_beta = np.sin(self.beta)
        self.spacing = float(np.sqrt(length2).mean())
        # Plain-float copies for the one-pose path: indexing lists beats numpy scalars.
        self._rows = list(
            zip(
                *(
                    a.tolist()
                    for a in (
                        self.points[:, 0],
                        self.points[:, 1],
                        self.cos_beta,
                        self.sin_beta,
                        self.beta,
                    )
                ),
                strict=True,
            )
        )

    def __len__(self) -> int:
        return len(self.points)

    def nearest_segment(self, position: np.ndarray | tuple[float, float]) -> np.ndarray:
        """Index of the segment nearest to each position (its end point's index).

        Args:
            position: shape (2,) or (M, 2), world units.
        Returns:
            int array of shape () or (M,).
        """
        p = np.asarray(position, dtype=np.float64)
        return self._nearest((p[..., 0] + 1j * p[..., 1])[..., None])

    def _nearest(self, z: complex | np.ndarray) -> np.ndarray:
        """Nearest segment to positions as complex numbers (a scalar, or shape (M, 1))."""
        rel = z - self._starts  # (..., N): segment start -> position
        t = (rel * self._projector).real  # where the position projects onto each segment
        np.minimum(np.maximum(t, 0.0, out=t), 1.0, out=t)  # (cheaper than np.clip here)
        rel -= t * self._deltas  # position minus its closest point on each segment
        return np.abs(rel).argmin(axis=-1)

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
        i = int(self._nearest(complex(x, y)))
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
