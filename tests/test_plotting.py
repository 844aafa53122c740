"""Lap plots: image shape, drawn content, PNG files, tiled grids."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pygame
import pytest

from agents.classical import PIDSteering
from tasks.evaluation import evaluate, make_env
from tasks.metrics import EpisodeRecord
from tasks.plotting import ROAD, plot_episode, plot_episodes, ramp_colors

SEEDS = [0, 1, 2]


@pytest.fixture(scope="module")
def episodes() -> tuple[list[EpisodeRecord], list[np.ndarray]]:
    env_fn = functools.partial(make_env, {"speed_mode": "fixed"}, max_episode_steps=200)
    records = evaluate(PIDSteering(2.0, 2.0), SEEDS, env_fn, record_positions=True)
    tracks = []
    for seed in SEEDS:
        env = env_fn()
        env.reset(seed=seed)
        tracks.append(np.array(env.unwrapped.track))
        env.close()
    return records, tracks


def test_plot_episode_shape_and_content(episodes) -> None:
    (record, *_), (track, *_) = episodes
    assert record.positions.shape == (200, 2)
    image = plot_episode(record, track, size=(320, 240))
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8
    assert (image == ROAD).all(axis=-1).sum() > 2000  # the road band
    # The driven line adds pixels that the track alone does not have.
    bare = plot_episode(
        dataclasses.replace(record, positions=np.zeros((0, 2))), track, size=(320, 240)
    )
    assert (image != bare).any(axis=-1).sum() > 100
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 20


def test_plot_episode_saves_a_loadable_png(episodes, tmp_path) -> None:
    (record, *_), (track, *_) = episodes
    path = tmp_path / "plots" / "lap.png"
    image = plot_episode(record, track, path=path, color_by="speed", size=(300, 200))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    loaded = pygame.image.load(str(path))
    assert loaded.get_size() == (300, 200)
    np.testing.assert_array_equal(pygame.surfarray.array3d(loaded).transpose(1, 0, 2), image)


def test_plot_episode_rejects_bad_arguments(episodes) -> None:
    (record, *_), (track, *_) = episodes
    with pytest.raises(ValueError, match="color_by"):
        plot_episode(record, track, color_by="reward")
    with pytest.raises(ValueError, match="track"):
        plot_episode(record, track[:, 2:])


def test_plot_episodes_tiles_a_grid(episodes, tmp_path) -> None:
    records, tracks = episodes
    path = tmp_path / "grid.png"
    grid = plot_episodes(records, tracks, path, tile_size=(200, 150))
    assert grid.shape == (2 * 150, 2 * 200, 3)  # 3 episodes -> 2 x 2, one cell empty
    assert (grid[150:, 200:] == 255).all()
    assert pygame.image.load(str(path)).get_size() == (400, 300)
    with pytest.raises(ValueError, match="tracks"):
        plot_episodes(records, tracks[:2])


def test_ramp_runs_blue_to_red() -> None:
    colors = ramp_colors(np.array([0.0, 1.0, 2.0]), 0.0, 2.0)
    assert colors.shape == (3, 3) and colors.dtype == np.uint8
    assert colors[0, 2] > colors[0, 0] and colors[-1, 0] > colors[-1, 2]


def test_speed_profile_plots_distance_along_the_lap(tmp_path) -> None:
    from tasks.speed_profile import curvature, distance_driven, plot_speed_profile
    from tasks.track import TrackGeometry

    env_fn = functools.partial(make_env, {"speed_mode": "fixed"}, max_episode_steps=3000)
    (lap,) = evaluate(PIDSteering.tuned("fixed"), [3], env_fn, record_positions=True)
    assert lap.lap_complete and lap.arc_length.shape == (lap.steps,)
    geometry = TrackGeometry(lap.track)
    s = distance_driven(lap, geometry)
    # Through the lap line and on: it grows (never by more than a step's travel) to a lap.
    assert s[0] == 0 and np.diff(s).min() > 0 and np.diff(s).max() < 1.0
    assert 0.97 * geometry.lap_length < s[-1] <= geometry.lap_length
    at, k = curvature(geometry)
    assert np.all(np.diff(at) > 0) and k.sum() * geometry.spacing == pytest.approx(2 * np.pi)
    slow = dataclasses.replace(lap, speed=lap.speed * 0.5)
    path = tmp_path / "profile.png"
    image = plot_speed_profile({"a": lap, "b": slow}, lap.track, path=path, title="t")
    assert image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8
    assert path.stat().st_size > 10_000
    assert pygame.image.load(str(path)).get_size() == image.shape[1::-1]
