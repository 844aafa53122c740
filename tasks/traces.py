"""Replay the authors' step-by-step traces through ``PathFollowing-v0``
(docs/reference.md#the-authors-recorded-traces): the test of fidelity to the environment the
paper's tables came from.

A trace is an action sequence recorded in the authors' own environment with what it returned:
``<key>_initial_obs``, ``<key>_actions`` (steps, action size), ``<key>_obs``, ``<key>_rewards``
and ``<key>_terminated`` in ``paper_env_traces.npz``, one entry per key in
``paper_env_traces.json``. The traces ship as test data in ``tests/data/``, whose README
describes the format and what a faithful environment must match.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

OBS_TOLERANCE = 1e-5  # absolute, per observation component
REWARD_TOLERANCE = 1e-6  # relative
REWARD_WINDOW = 20  # a reward depends on the last 20 observations (the oscillation term)
TABLE2_SPEEDS = np.random.RandomState(0).uniform(10, 80, size=10)
"""Table 2's episode speeds (rad/s): the first 10 draws of numpy's global RNG, seeded 0, in
the authors' test.py (docs/reference.md#table-2s-ten-speeds)."""


@dataclass
class Trace:
    """One recorded episode of the authors' environment."""

    key: str
    mode: str  # fixed | sampled | acceleration
    track_seed: int
    speed: float | None  # the episode's constant speed (sampled mode), rad/s
    initial_obs: np.ndarray  # (obs_dim,)
    actions: np.ndarray  # (steps, act_dim)
    obs: np.ndarray  # (steps, obs_dim), after each step
    rewards: np.ndarray  # (steps,)
    terminated: np.ndarray  # (steps,) bool

    @property
    def end_step(self) -> int | None:
        """Index of the step that ended the episode, or None if the recording stopped first."""
        ends = np.flatnonzero(self.terminated)
        return int(ends[0]) if len(ends) else None


def load_traces(directory: str | Path) -> list[Trace]:
    """Every trace in ``directory`` (``paper_env_traces.json`` and ``.npz``)."""
    directory = Path(directory)
    index = directory / "paper_env_traces.json"
    if not index.is_file():
        raise FileNotFoundError(f"no trace index at {index}")
    meta = json.loads(index.read_text())
    with np.load(directory / "paper_env_traces.npz") as arrays:
        return [
            Trace(
                key=m["key"],
                mode=m["mode"],
                track_seed=int(m["track_seed"]),
                speed=m["speed"],
                **{
                    name: arrays[f"{m['key']}_{name}"]
                    for name in ("initial_obs", "actions", "obs", "rewards", "terminated")
                },
            )
            for m in meta
        ]


@dataclass
class Replay:
    """How a replay compares with its trace. Per-step arrays cover the steps both ran."""

    key: str
    initial_obs_match: bool
    obs_match: np.ndarray  # (steps,) bool, within OBS_TOLERANCE on every component
    reward_match: np.ndarray  # (steps,) bool, within REWARD_TOLERANCE
    end_step: int | None  # the step on which the replayed episode ended, None if it ran on
    recorded_end_step: int | None

    @property
    def reward_eligible(self) -> np.ndarray:
        """Steps whose observation and the 19 before it matched: their reward must match."""
        ok = self.obs_match.astype(np.int64)
        window = np.convolve(ok, np.ones(REWARD_WINDOW, dtype=np.int64))[: len(ok)]
        return window == np.minimum(np.arange(1, len(ok) + 1), REWARD_WINDOW)

    @property
    def obs_fraction(self) -> float:
        return float(self.obs_match.mean())

    @property
    def eligible_rewards_matched(self) -> tuple[int, int]:
        """(matched, eligible) rewards."""
        eligible = self.reward_eligible
        return int(self.reward_match[eligible].sum()), int(eligible.sum())


def replay(trace: Trace, **task: Any) -> Replay:
    """Drive ``PathFollowing-v0`` in the trace's mode with its actions, from its track.

    Args:
        trace: the recording.
        **task: further ``TaskConfig`` arguments (e.g. ``segment_rule="nearest"``).
    """
    env = gym.make("PathFollowing-v0", speed_mode=trace.mode, **task)
    try:
        options = {"speed": trace.speed} if trace.mode == "sampled" else None
        obs0, _ = env.reset(seed=trace.track_seed, options=options)
        obs, rewards, end = [], [], None
        for k, action in enumerate(trace.actions):
            o, r, terminated, truncated, _ = env.step(action)
            obs.append(o)
            rewards.append(r)
            if terminated or truncated:
                end = k
                break
    finally:
        env.close()
    n = len(obs)
    obs_match = np.all(np.abs(np.array(obs) - trace.obs[:n]) <= OBS_TOLERANCE, axis=1)
    reward_match = np.isclose(rewards, trace.rewards[:n], rtol=REWARD_TOLERANCE, atol=0.0)
    return Replay(
        key=trace.key,
        initial_obs_match=bool(np.all(np.abs(obs0 - trace.initial_obs) <= OBS_TOLERANCE)),
        obs_match=obs_match,
        reward_match=reward_match,
        end_step=end,
        recorded_end_step=trace.end_step,
    )
