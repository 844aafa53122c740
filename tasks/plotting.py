"""Lap plots with pygame: the road, its centre line and the driven line coloured by |CTE| or speed.

pygame comes with ``gymnasium[box2d]``; only off-screen ``pygame.Surface`` objects and the font
module are used, so no window opens and no display is needed (tests set
``SDL_VIDEODRIVER=dummy`` anyway). Nothing global is changed except initialising
``pygame.font`` when it is not yet.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import pygame

from tasks.metrics import EpisodeRecord

ROAD_DRAW_HALF_WIDTH = 40.0 / 6.0
"""CarRacing's TRACK_WIDTH: the half-width of the drawn road tiles (world units). The off-road
limit (tasks.track.ROAD_HALF_WIDTH = 7) is slightly wider."""

ColorBy = Literal["cte", "speed"]

BACKGROUND = (232, 238, 226)
ROAD = (178, 178, 178)
CENTRE_LINE = (250, 250, 250)
TEXT = (20, 20, 20)
# Colour ramp anchors, low to high: blue, green, yellow, red.
RAMP = np.array([(40, 60, 220), (30, 170, 60), (240, 200, 0), (215, 30, 30)], dtype=np.float64)
UNITS = {"cte": "|CTE| (world units)", "speed": "speed (world units/s)"}


def ramp_colors(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Map values to RGB with the blue-green-yellow-red ramp over [lo, hi]; shape (n, 3) uint8."""
    t = np.clip((np.asarray(values, dtype=np.float64) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    anchors = np.linspace(0.0, 1.0, len(RAMP))
    rgb = [np.interp(t, anchors, RAMP[:, ch]) for ch in range(3)]
    return np.rint(np.stack(rgb, axis=-1)).astype(np.uint8)


def episode_values(record: EpisodeRecord, color_by: ColorBy) -> np.ndarray:
    """Per-step values that colour the driven line: |CTE| or ground speed, shape (steps,)."""
    if color_by == "cte":
        return np.abs(np.asarray(record.cte, dtype=np.float64))
    if color_by == "speed":
        return np.asarray(record.speed, dtype=np.float64)
    raise ValueError(f"color_by must be 'cte' or 'speed', got {color_by!r}")


def plot_episode(
    record: EpisodeRecord,
    track: np.ndarray,
    path: str | Path | None = None,
    color_by: ColorBy = "cte",
    size: tuple[int, int] = (800, 800),
    value_range: tuple[float, float] | None = None,
) -> np.ndarray:
    """Draw one episode on its track.

    Args:
        record: the episode; ``record.positions`` (steps, 2) is the hull's path in world units
            (``evaluate(..., record_positions=True)``); without it only the track is drawn.
        track: shape (N, 4), rows ``(alpha, beta, x, y)`` as CarRacing's ``env.track``.
        path: where to save the image as PNG (None: don't save).
        color_by: colour the driven line by ``"cte"`` (|CTE|) or ``"speed"``.
        size: (width, height) in pixels.
        value_range: (min, max) of the colour ramp; default the episode's own min and max.
    Returns:
        The image, shape (height, width, 3), uint8.
    """
    surface = _draw_episode(record, track, color_by, size, value_range)
    if path is not None:
        _save(surface, path)
    return _to_array(surface)


def plot_episodes(
    records: Sequence[EpisodeRecord],
    tracks: Sequence[np.ndarray],
    path: str | Path | None = None,
    color_by: ColorBy = "cte",
    tile_size: tuple[int, int] = (400, 400),
    columns: int | None = None,
    shared_range: bool = True,
) -> np.ndarray:
    """Tile several episodes (each as :func:`plot_episode`) into one image grid.

    Args:
        records, tracks: one track (N, 4) per episode, in the same order.
        path: where to save the PNG (None: don't save).
        color_by: ``"cte"`` or ``"speed"``.
        tile_size: (width, height) of each tile in pixels.
        columns: tiles per row; default ``ceil(sqrt(len(records)))``.
        shared_range: one colour scale for every tile (comparable colours), else one each.
    Returns:
        The grid, shape (rows * tile_height, columns * tile_width, 3), uint8; empty cells white.
    """
    if len(records) != len(tracks):
        raise ValueError(f"{len(records)} records but {len(tracks)} tracks")
    if not records:
        raise ValueError("plot_episodes needs at least one episode")
    columns = columns or math.ceil(math.sqrt(len(records)))
    rows = math.ceil(len(records) / columns)
    value_range = None
    if shared_range:
        values = [episode_values(r, color_by) for r in records if len(r.positions)]
        values = [v[np.isfinite(v)] for v in values if len(v)]
        if values:
            value_range = (min(float(v.min()) for v in values), max(float(v.max()) for v in values))
    width, height = tile_size
    grid = pygame.Surface((columns * width, rows * height))
    grid.fill((255, 255, 255))
    for k, (record, track) in enumerate(zip(records, tracks, strict=True)):
        tile = _draw_episode(record, track, color_by, tile_size, value_range)
        corner = ((k % columns) * width, (k // columns) * height)
        grid.blit(tile, corner)
        pygame.draw.rect(grid, (120, 120, 120), (*corner, width, height), 1)  # tile frame
    if path is not None:
        _save(grid, path)
    return _to_array(grid)


# ---------------------------------------------------------------------- internals
def _draw_episode(
    record: EpisodeRecord,
    track: np.ndarray,
    color_by: ColorBy,
    size: tuple[int, int],
    value_range: tuple[float, float] | None,
) -> pygame.Surface:
    track = np.asarray(track, dtype=np.float64)
    if track.ndim != 2 or track.shape[1] != 4 or len(track) < 3:
        raise ValueError(
            f"track must have shape (N>=3, 4) rows (alpha, beta, x, y), got {track.shape}"
        )
    positions = np.asarray(record.positions, dtype=np.float64).reshape(-1, 2)
    values = episode_values(record, color_by)[: len(positions)]
    width, height = (int(s) for s in size)
    if not pygame.font.get_init():
        pygame.font.init()
    font_px = max(11, min(width, height) // 36)
    font = pygame.font.Font(None, round(font_px * 1.3))  # pygame's default font runs small
    line_h = font.get_linesize()
    top, bottom, margin = 2 * line_h + 8, line_h + 14, 6  # title band, legend band (pixels)

    surface = pygame.Surface((width, height))
    surface.fill(BACKGROUND)

    # Road edges as CarRacing builds its tiles: centre -/+ half-width along (cos beta, sin beta).
    centre, beta = track[:, 2:4], track[:, 1]
    normal = np.stack([np.cos(beta), np.sin(beta)], axis=1) * ROAD_DRAW_HALF_WIDTH
    left, right = centre - normal, centre + normal
    finite = positions[np.isfinite(positions).all(axis=1)]
    world = np.concatenate([left, right, finite])
    lo, hi = world.min(axis=0), world.max(axis=0)
    map_w, map_h = width - 2 * margin, height - top - bottom - 2 * margin
    scale = min(map_w / max(hi[0] - lo[0], 1e-6), map_h / max(hi[1] - lo[1], 1e-6))
    # Centre the map in its area; screen y grows downwards, world y upwards.
    offset = np.array(
        [
            margin + (map_w - scale * (hi[0] - lo[0])) / 2 - scale * lo[0],
            top + margin + (map_h + scale * (hi[1] - lo[1])) / 2 + scale * lo[1],
        ]
    )

    def to_screen(p: np.ndarray) -> np.ndarray:
        return np.stack([offset[0] + scale * p[..., 0], offset[1] - scale * p[..., 1]], axis=-1)

    sl, sr, sc = to_screen(left), to_screen(right), to_screen(centre)
    previous = np.roll(np.arange(len(track)), 1)  # tile i joins point i-1 to point i
    for i, j in zip(previous.tolist(), range(len(track)), strict=True):
        pygame.draw.polygon(surface, ROAD, [sl[i], sl[j], sr[j], sr[i]])
    pygame.draw.lines(surface, CENTRE_LINE, True, sc.tolist(), 1)
    pygame.draw.circle(surface, TEXT, sc[0], max(3, font_px // 3), 1)  # start of the lap

    has_path = len(positions) > 0
    if has_path:
        lo_v, hi_v = value_range or _finite_range(values)
        colors = ramp_colors(np.nan_to_num(values, nan=lo_v), lo_v, hi_v).tolist()
        screen = to_screen(positions).tolist()
        line_w = max(2, min(width, height) // 300)
        for k in range(1, len(screen)):
            pygame.draw.line(surface, colors[k], screen[k - 1], screen[k], line_w)
        end_color = (200, 0, 0) if record.off_road else TEXT
        pygame.draw.circle(surface, end_color, screen[-1], max(3, font_px // 3))

    # Title: the episode's numbers.
    avg_cte = float(np.abs(record.cte).mean()) if record.steps else float("nan")
    _blit_text(surface, font, f"seed {record.seed}", (margin, 4), width // 2)
    _marker_key(surface, font, width - margin, 4 + line_h // 2, max(3, font_px // 3))
    flags = (
        f"{record.steps} steps   avg CTE {avg_cte:.3f}   "
        f"off road: {'YES' if record.off_road else 'no'}   "
        f"lap: {'yes' if record.lap_complete else 'no'}   "
        f"tiles {record.tiles_visited}/{record.num_tiles}"
    )
    _blit_text(surface, font, flags, (margin, 4 + line_h), width - 2 * margin)

    # Legend: the colour bar between its min and max values.
    y = height - bottom + 4
    if has_path:
        digits = 2 if color_by == "cte" else 1
        label = font.render(f"{UNITS[color_by]}  {lo_v:.{digits}f}", True, TEXT)
        high = font.render(f"{hi_v:.{digits}f}", True, TEXT)
        bar_w = max(20, min(width // 3, width - 3 * margin - label.get_width() - high.get_width()))
        x = margin
        surface.blit(label, (x, y))
        x += label.get_width() + margin
        ramp = ramp_colors(np.linspace(0.0, 1.0, bar_w), 0.0, 1.0)
        bar = pygame.surfarray.make_surface(np.repeat(ramp[:, None, :], line_h // 2 + 2, axis=1))
        surface.blit(bar, (x, y + line_h // 4))
        surface.blit(high, (x + bar_w + margin, y))
    else:
        _blit_text(surface, font, "no positions recorded", (margin, y), width - 2 * margin)
    return surface


def _marker_key(
    surface: pygame.Surface, font: pygame.font.Font, right: int, cy: int, radius: int
) -> None:
    """Right-aligned key of the markers: a ring at the lap start, a dot at the episode's end."""
    start, end = (
        font.render("lap start", True, TEXT),
        font.render("end (red: off road)", True, TEXT),
    )
    gap = 2 * radius + 4
    x = right - (gap + start.get_width() + 3 * radius + gap + end.get_width())
    pygame.draw.circle(surface, TEXT, (x + radius, cy), radius, 1)
    surface.blit(start, (x + gap, cy - start.get_height() // 2))
    x += gap + start.get_width() + 3 * radius
    pygame.draw.circle(surface, TEXT, (x + radius, cy), radius)
    surface.blit(end, (x + gap, cy - end.get_height() // 2))


def _finite_range(values: np.ndarray) -> tuple[float, float]:
    finite = values[np.isfinite(values)]
    return (float(finite.min()), float(finite.max())) if len(finite) else (0.0, 1.0)


def _blit_text(
    surface: pygame.Surface, font: pygame.font.Font, text: str, pos: tuple[int, int], max_w: int
) -> None:
    """Render one line of text, shrunk to ``max_w`` pixels when it is wider."""
    label = font.render(text, True, TEXT)
    if label.get_width() > max_w > 0:
        h = max(1, round(label.get_height() * max_w / label.get_width()))
        label = pygame.transform.smoothscale(label, (max_w, h))
    surface.blit(label, pos)


def _to_array(surface: pygame.Surface) -> np.ndarray:
    """(height, width, 3) uint8 copy; surfarray indexes (x, y)."""
    return np.ascontiguousarray(pygame.surfarray.array3d(surface).transpose(1, 0, 2))


def _save(surface: pygame.Surface, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pygame.image.save(surface, str(path))
