"""Stage promotion: compare each evaluation with the stage's criteria and say why."""

from __future__ import annotations

import operator
from dataclasses import dataclass, field
from typing import Any

from curriculum.config import Criterion, StageConfig
from curriculum.run_dir import without_episodes

CRITERIA_HELD = "all criteria held"
"""How the reason of a promotion on the criteria begins (state.json's ``completed_stages``)."""

_OPS = {">=": operator.ge, ">": operator.gt, "<=": operator.le, "<": operator.lt, "==": operator.eq}


@dataclass
class Decision:
    """What the scheduler concluded at one evaluation."""

    action: str  # "continue", "promote" or "stop"
    reason: str
    checks: list[dict[str, Any]] = field(default_factory=list)
    level_up: bool = False  # "continue" to the next speed level (StageConfig.speed_levels)


def check_criteria(stage: StageConfig, metrics: dict[str, Any]) -> list[dict[str, Any]]:
    """Each of the stage's criteria against one evaluation's metrics: metric, op, threshold,
    value and whether it held."""
    return check_criteria_list(stage.criteria, metrics)


def check_criteria_list(criteria: list[Criterion], metrics: dict[str, Any]) -> list[dict[str, Any]]:
    """:func:`check_criteria` of any list of criteria."""
    return [
        {
            "metric": c.metric,
            "op": c.op,
            "threshold": c.value,
            "value": metrics[c.metric],
            # None: a lap time with no lap completed, which no threshold accepts.
            "held": metrics[c.metric] is not None and bool(_OPS[c.op](metrics[c.metric], c.value)),
        }
        for c in criteria
    ]


def selection_score(metrics: dict[str, Any], stage: StageConfig) -> list[float]:
    """Orders a stage's evaluations for its best checkpoint, higher is better: most of the
    stage's criteria held, then fewest episodes off road or stalled, then reward per step.
    Criteria first, because they say what the stage is for: a lap-completing evaluation of
    the gas/brake stage beats a slower one that scores more reward per step."""
    held = sum(c["held"] for c in check_criteria(stage, metrics))
    failed = metrics["off_road_episodes"] + metrics.get("stalled_episodes", 0)
    return [float(held), -float(failed), float(metrics["avg_reward_per_step"])]


def _failing(checks: list[dict[str, Any]]) -> list[str]:
    """'metric=value not op threshold' for each check that did not hold."""
    return [
        f"{c['metric']}={'none' if c['value'] is None else format(c['value'], '.4g')} "
        f"not {c['op']} {c['threshold']:g}"
        for c in checks
        if not c["held"]
    ]


class StageScheduler:
    """Promotes once every criterion held for ``patience`` consecutive evaluations taken after
    ``min_steps``; at ``max_steps`` stops or promotes as ``on_budget_exhausted`` says. With
    speed levels (``stage.speed_levels``) it also holds the level the stage is at: below the
    last, an evaluation where every ``advance`` criterion held moves it up one
    (:meth:`advance_level`, once the evaluation has been judged) and none promotes."""

    def __init__(self, stage: StageConfig) -> None:
        self.stage = stage
        self.streak = 0
        self.history: list[dict[str, Any]] = []
        self.level = 0  # index into stage.speed_levels.ranges

    @property
    def levels(self) -> int:
        """The stage's speed levels; 1 without speed_levels."""
        levels = self.stage.speed_levels
        return 1 if levels is None else len(levels.ranges)

    def observe(self, metrics: dict[str, Any], stage_steps: int) -> Decision:
        """Record one evaluation (``metrics`` as from compute_metrics) at ``stage_steps``."""
        s = self.stage
        if self.level < self.levels - 1:
            return self._observe_below_last_level(metrics, stage_steps)
        checks = check_criteria(s, metrics)
        all_held = bool(checks) and all(c["held"] for c in checks)
        eligible = stage_steps >= s.min_steps
        self.streak = self.streak + 1 if all_held and eligible else 0
        failing = _failing(checks)
        if checks and self.streak >= s.patience:
            decision = Decision("promote", f"{CRITERIA_HELD} for {self.streak} evaluation(s)")
        elif stage_steps >= s.max_steps:
            decision = self._budget_used("", "still failing", failing)
        elif not checks:
            decision = Decision("continue", "no criteria: the stage runs its whole budget")
        elif all_held and not eligible:
            decision = Decision(
                "continue", f"criteria held, but min_steps={s.min_steps} not reached"
            )
        elif all_held:
            decision = Decision("continue", f"criteria held {self.streak}/{s.patience} times")
        else:
            decision = Decision("continue", "failing: " + ", ".join(failing))
        decision.checks = checks
        self._record(stage_steps, decision.action, decision.reason, checks, metrics)
        return decision

    def _observe_below_last_level(self, metrics: dict[str, Any], stage_steps: int) -> Decision:
        """An evaluation below the last speed level: its ``advance`` criteria decide whether
        the stage moves up; the stage's own criteria wait for the last level."""
        s, at = self.stage, self._level_name()
        checks = [
            {**c, "advance": True}
            for c in check_criteria_list(s.speed_levels.advance, metrics)  # type: ignore[union-attr]
        ]
        failing = _failing(checks)
        if stage_steps >= s.max_steps:
            decision = self._budget_used(f" at {at}", "failing to advance", failing)
        elif not failing:
            decision = Decision("continue", f"{at}: advance criteria held", level_up=True)
        else:
            decision = Decision("continue", f"{at}, failing to advance: " + ", ".join(failing))
        decision.checks = checks
        self._record(stage_steps, decision.action, decision.reason, checks, metrics)
        return decision

    def _budget_used(self, where: str, still: str, failing: list[str]) -> Decision:
        """The stage's end at its budget (``on_budget_exhausted``), with what still failed."""
        s = self.stage
        return Decision(
            s.on_budget_exhausted,
            f"budget of {s.max_steps} steps used{where}"
            + (f"; {still}: {', '.join(failing)}" if failing else ""),
        )

    def advance_level(self) -> None:
        """Up one speed level: the streak starts again (promotion counts from here)."""
        self.level += 1
        self.streak = 0

    def _level_name(self) -> str:
        """'speed level 2 of 5, speed_range [30, 100]' (1-based)."""
        lo, hi = self.stage.speed_levels.ranges[self.level]  # type: ignore[union-attr]
        return f"speed level {self.level + 1} of {self.levels}, speed_range [{lo:g}, {hi:g}]"

    def note(
        self,
        metrics: dict[str, Any],
        stage_steps: int,
        action: str = "candidate",
        reason: str = "a hand-over candidate; promotion follows the actor's evaluations",
    ) -> None:
        """Record an evaluation that decides nothing: in the history, with ``action``
        ("candidate": the actor's average beside the actor's, HandOverConfig.average_role;
        "confirmation": a would-be best over more tracks, HandOverConfig.confirm_episodes);
        no streak."""
        self._record(stage_steps, action, reason, check_criteria(self.stage, metrics), metrics)

    def _record(
        self,
        stage_steps: int,
        action: str,
        reason: str,
        checks: list[dict[str, Any]],
        metrics: dict[str, Any],
    ) -> None:
        record = {
            "stage_steps": stage_steps,
            "action": action,
            "reason": reason,
            "checks": checks,
            "metrics": without_episodes(metrics),
        }
        if self.levels > 1:
            record["speed_level"] = self.level
        self.history.append(record)

    def state_dict(self) -> dict[str, Any]:
        return {"streak": self.streak, "history": self.history, "level": self.level}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.streak, self.history = state["streak"], list(state["history"])
        self.level = state.get("level", 0)  # checkpoints from before speed levels
