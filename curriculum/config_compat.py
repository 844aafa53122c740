"""Configs written before issue 45 (a run directory's config.yaml, a checkpoint's embedded
config), read as today's: the options it removed dropped at the value that left them off, and
the flat stage keys of before the stage's blocks moved into them (curriculum.config calls
:func:`upgraded` before it validates)."""

from __future__ import annotations

from typing import Any

MOVED_STAGE_KEYS = {
    "replay": "entry.replay",
    "warm_start": "entry.warm_start",
    "hold_actor_steps": "entry.freeze_actor_steps",
    "evaluate_on_entry": "entry.evaluate",
    "confirm_episodes": "hand_over.confirm_episodes",
    "actor_average": "hand_over.actor_average",
    "average_role": "hand_over.average_role",
    **{
        key: f"learner.{key}"
        for key in (
            "exploration_noise",
            "exploration_noise_scale",
            "exploration_noise_correlation",
            "tau",
            "lr_final_fraction",
            "actor_preactivation",
            "reward_offset",
            "n_step",
            "reward_shaping",
        )
    },
    "bc_alpha": "bc.alpha",
    "bc_reference": "bc.reference",
    "bc_actions": "bc.actions",
}
"""A stage's keys before its blocks (issue 45) and where they are now (``hand_over: best`` is
``hand_over: {weights: best}``): a resolved config written before is moved into the blocks,
and the error a hand-written one gets names the new place."""


def _in_blocks(stage: Any) -> Any:
    """A stage of a resolved config written before the blocks (it names every flat key: a run
    directory's config.yaml, a checkpoint's embedded config), its keys moved into the blocks;
    any other stage as it is."""
    flat = {*MOVED_STAGE_KEYS, "hand_over"}
    if not (isinstance(stage, dict) and flat <= stage.keys()):
        return stage
    if not isinstance(stage["hand_over"], str):
        return stage
    stage = dict(stage)
    blocks: dict[str, Any] = {
        "entry": {},
        "hand_over": {"weights": stage.pop("hand_over")},
        "learner": {},
        "bc": {},
    }
    for old, new in MOVED_STAGE_KEYS.items():
        block, key = new.split(".")
        blocks[block][key] = stage.pop(old)
    if blocks["bc"]["alpha"] is None:  # plain TD3: the other two were at their defaults
        blocks["bc"] = None
    return {**stage, **blocks}


# Options removed in issue 45, with the value that left them off. A resolved config written
# before (a run directory's config.yaml, a checkpoint's embedded config) names every one of
# them; at that value it is dropped and the run loads as it ran, at any other it is refused.
_REMOVED_AGENT = {
    "actor_smoothness": 0.0,
    "actor_smoothness_std": 0.05,
    "actor_preactivation_margin": 0.0,
}
_REMOVED_STAGE = {
    "actor_preactivation_margin": None,
    "rank_by": "avg_reward_per_step",
    "bc_alpha_final": None,
    "constraint": None,
    "demonstration": None,
}
_REMOVED_SPEED_COMMAND = {"tie_pedals": False}


def _without_removed(data: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """``data`` less the removed options at their off value, and where one is set otherwise."""
    refused: list[str] = []

    def drop(node: dict[str, Any], removed: dict[str, Any], where: str) -> dict[str, Any]:
        for key in removed.keys() & node.keys():
            if node[key] != removed[key]:
                refused.append(f"{where}.{key} ({node[key]!r})")
        return {k: v for k, v in node.items() if k not in removed}

    data = dict(data)
    if isinstance(data.get("agent"), dict):
        data["agent"] = drop(data["agent"], _REMOVED_AGENT, "agent")
    if isinstance(data.get("stages"), list):
        stages = []
        for i, stage in enumerate(data["stages"]):
            if isinstance(stage, dict):
                stage = drop(stage, _REMOVED_STAGE, f"stages[{i}]")
                if isinstance(stage.get("speed_command"), dict):
                    where = f"stages[{i}].speed_command"
                    stage["speed_command"] = drop(
                        stage["speed_command"], _REMOVED_SPEED_COMMAND, where
                    )
            stages.append(stage)
        data["stages"] = stages
    return data, refused


def upgraded(data: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """``data`` as today's config (:func:`_without_removed`, then :func:`_in_blocks` for each
    stage), and where a removed option is set otherwise than off."""
    data, refused = _without_removed(data)
    if isinstance(data.get("stages"), list):
        data = {**data, "stages": [_in_blocks(stage) for stage in data["stages"]]}
    return data, refused
