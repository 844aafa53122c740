"""The paper's evaluation metrics (docs/reference.md) and the extras, from recorded episodes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tasks.path_following import DT
from tasks.track import ROAD_HALF_WIDTH


@dataclass
class EpisodeRecord:
    """One evaluated episode. Per-step arrays have shape (steps,)."""

    seed: int | None
    cte: np.ndarray  # signed, world units
    reward: np.ndarray
    speed: np.ndarray  # hull ground speed, world units / s
    off_road: bool
    lap_complete: bool
    num_tiles: int
    tiles_visited: int
    stalled: bool = False  # ended by the task's stall_timeout (standing still)
    target_speed: float | None = None  # the episode's constant/target wheel speed at reset, rad/s
    positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (steps, 2)
    track: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # CarRacing's env.track
    arc_length: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (steps,), world units

    @property
    def steps(self) -> int:
        return len(self.reward)

    @property
    def total_reward(self) -> float:
        return float(self.reward.sum())

    def row(self) -> dict:
        """Per-episode summary, JSON-ready."""
        return {
            "seed": self.seed,
            "target_speed": self.target_speed,
            "steps": self.steps,
            "reward": self.total_reward,
            "avg_cte": float(np.abs(self.cte).mean()) if self.steps else 0.0,
            "mean_speed": float(self.speed.mean()) if self.steps else 0.0,
            "off_road": bool(self.off_road),
            "stalled": bool(self.stalled),
            "lap_complete": bool(self.lap_complete),
            "lap_time_s": self.steps * DT if self.lap_complete else None,
            "tiles_visited": int(self.tiles_visited),
            "num_tiles": int(self.num_tiles),
        }


LAP_TIME_KEYS = ("mean_lap_time_s", "median_lap_time_s", "min_lap_time_s", "max_lap_time_s")
"""The lap-time statistics: each None unless every episode completed its lap."""


def lap_time_metrics(rows: list[dict]) -> dict:
    """``laps_completed`` and the lap times (seconds: mean, median, fastest, slowest) from
    per-episode rows (:meth:`EpisodeRecord.row`). A lap time is given only where every
    episode completed its lap, else None (DNF): over the completed laps alone, a policy that
    fails the long tracks would read faster than one that drives them all."""
    laps = [r["lap_time_s"] for r in rows if r["lap_complete"]]
    every = bool(rows) and len(laps) == len(rows)
    return {
        "laps_completed": len(laps),
        "mean_lap_time_s": float(np.mean(laps)) if every else None,
        "median_lap_time_s": float(np.median(laps)) if every else None,
        "min_lap_time_s": float(np.min(laps)) if every else None,
        "max_lap_time_s": float(np.max(laps)) if every else None,
    }


def lap_gain(entry: dict, end: dict) -> float | None:
    """1 - end / entry mean lap time (0.1: laps 10% faster), for two metrics dicts over the same
    tracks; None where either did not complete every lap (no mean lap time)."""
    before, after = entry.get("mean_lap_time_s"), end.get("mean_lap_time_s")
    return None if before is None or after is None else 1.0 - after / before


def dnf(metrics: dict) -> str:
    """How a lap time missing from ``metrics`` reads: ``DNF (laps completed/episodes)``."""
    n = metrics.get("episodes")
    k = metrics.get("laps_completed")
    if k is None and n is not None and metrics.get("lap_completion_rate") is not None:
        k = round(metrics["lap_completion_rate"] * n)
    return "DNF" if k is None or n is None else f"DNF ({k}/{n})"


def compute_metrics(episodes: list[EpisodeRecord]) -> dict:
    """The paper's five metrics plus lap completion, off-road count, speed and lap time.

    ``cte_variance`` is ``var(cte_n) * 7`` and ``avg_cte`` is ``mean(|cte_n|) * 7`` over every
    step of every episode (cte_n = cte / 7), exactly as the paper's tables (variance times w,
    not w^2, sic). ``max_cte`` is the largest |cte| of any step, world units: how close the car
    came to leaving the road (off road beyond 7). ``mean_speed`` is in world units per second.
    The lap times (seconds: mean, median, fastest and slowest) are given only where every
    episode completed its lap, else None; ``laps_completed`` counts the laps
    (:func:`lap_time_metrics`).
    """
    if not episodes:
        raise ValueError("compute_metrics needs at least one episode")
    cte_n = np.concatenate([e.cte for e in episodes]) / ROAD_HALF_WIDTH
    abs_cte_n = np.abs(cte_n)
    rewards = np.concatenate([e.reward for e in episodes])
    totals = np.array([e.total_reward for e in episodes])
    rows = [e.row() for e in episodes]
    return {
        "cte_variance": float(cte_n.var() * ROAD_HALF_WIDTH),
        "avg_reward": float(totals.mean()),
        "avg_reward_per_step": float(rewards.mean()),
        "avg_tile_reward": float(np.mean([e.total_reward / e.num_tiles for e in episodes])),
        "avg_cte": float(abs_cte_n.mean() * ROAD_HALF_WIDTH),
        "max_cte": float(abs_cte_n.max() * ROAD_HALF_WIDTH),
        "lap_completion_rate": float(np.mean([e.lap_complete for e in episodes])),
        "off_road_episodes": int(sum(e.off_road for e in episodes)),
        "stalled_episodes": int(sum(e.stalled for e in episodes)),
        "mean_speed": float(np.concatenate([e.speed for e in episodes]).mean()),
        **lap_time_metrics(rows),
        "episodes": len(episodes),
        "per_episode": rows,
    }
