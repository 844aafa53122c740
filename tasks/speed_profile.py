"""Speed profiles with matplotlib: speed against distance along the lap, curvature beneath.

One figure per track: each driver's ground speed (world units/s) over the distance it has
covered along the centre line (world units), and under it the centre line's curvature
(radians of heading per world unit, positive turning left), so a reader sees where each
driver slows for which bend.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from tasks.metrics import EpisodeRecord
from tasks.track import TrackGeometry


def distance_driven(record: EpisodeRecord, geometry: TrackGeometry) -> np.ndarray:
    """Distance along the centre line since the episode's first step (world units), shape
    (steps,): the arc length unwrapped across the lap line, so it grows through the lap."""
    arc = np.asarray(record.arc_length, dtype=np.float64)
    if len(arc) == 0:
        return arc
    return np.concatenate(([0.0], np.cumsum(geometry.advance(arc[:-1], arc[1:]))))


def curvature(geometry: TrackGeometry) -> tuple[np.ndarray, np.ndarray]:
    """(arc length at each point, curvature there): shape (N,) each, world units and
    radians per world unit; the heading change from each point to the next over its length.
    Point k starts segment k+1, so the arc lengths come out in increasing order."""
    return np.roll(geometry.arc_start, -1), geometry.heading_steps() / geometry.spacing


def plot_speed_profile(
    profiles: Mapping[str, EpisodeRecord],
    track: np.ndarray,
    path: str | Path | None = None,
    title: str = "",
) -> np.ndarray:
    """Draw the drivers' speed profiles on one track.

    Args:
        profiles: label -> an episode on ``track`` (its ``arc_length`` and ``speed``).
        track: shape (N, 4), rows ``(alpha, beta, x, y)`` as CarRacing's ``env.track``.
        path: where to save the PNG (None: don't save).
        title: the figure's title.
    Returns:
        The image, shape (height, width, 3), uint8.
    """
    import matplotlib

    matplotlib.use("Agg")  # off-screen: no display needed, as for the lap images
    import matplotlib.pyplot as plt

    geometry = TrackGeometry(track)
    fig, (top, bottom) = plt.subplots(
        2, 1, figsize=(10, 5.5), sharex=True, gridspec_kw={"height_ratios": [3, 1]}
    )
    try:
        for label, record in profiles.items():
            lap = "" if not record.lap_complete else f", lap {record.steps / 50:.1f} s"
            top.plot(distance_driven(record, geometry), record.speed, lw=1.2, label=label + lap)
        top.set_ylabel("speed (world units/s)")
        top.legend(loc="lower right", fontsize=8)
        top.grid(alpha=0.3)
        if title:
            top.set_title(title, fontsize=10)
        s, k = curvature(geometry)
        bottom.fill_between(s, k, step="post", color="0.5")
        bottom.set_ylabel("curvature (rad/unit)")
        bottom.set_xlabel("distance along the lap (world units)")
        bottom.set_xlim(0, geometry.lap_length)
        bottom.grid(alpha=0.3)
        fig.tight_layout()
        fig.canvas.draw()
        image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(path, dpi=100)
    finally:
        plt.close(fig)
    return image
