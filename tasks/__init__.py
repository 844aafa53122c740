"""The path-following task: environment, geometry, rewards, action masking and metrics.

Importing this package registers ``PathFollowing-v0`` with gymnasium.
"""

from gymnasium.envs.registration import register, registry

from tasks.config import TaskConfig
from tasks.path_following import InvalidActionError, PathFollowingEnv
from tasks.rewards import TERM_NAMES
from tasks.track import ROAD_HALF_WIDTH, TrackGeometry

ENV_ID = "PathFollowing-v0"

if ENV_ID not in registry:
    # The 2000-step limit is gymnasium's TimeLimit: a truncation, as a time limit should be.
    register(
        id=ENV_ID,
        entry_point="tasks.path_following:PathFollowingEnv",
        max_episode_steps=2000,
    )

__all__ = [
    "ENV_ID",
    "ROAD_HALF_WIDTH",
    "TERM_NAMES",
    "InvalidActionError",
    "PathFollowingEnv",
    "TaskConfig",
    "TrackGeometry",
]
