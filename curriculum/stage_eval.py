"""A stage's periodic evaluation: the agent's deterministic policy (or its actor's moving
average) on the stage's evaluation tracks, judged by the scheduler and logged, with the lap
images and the classical anchors beside it. A collaborator of :class:`curriculum.runner.Run`,
whose evaluation hooks (``Run.evaluation_hooks``) see every evaluation it makes."""

from __future__ import annotations

import copy
from collections import OrderedDict
from typing import Any

from curriculum.evaluate import anchor_laps
from curriculum.scheduler import Decision
from curriculum.stage_env import evaluate_agent
from tasks.metrics import EpisodeRecord

DRIVES_KEPT = 4
"""Evaluation drives remembered (:meth:`StageEvaluator.drive`)."""


class StageEvaluator:
    """Evaluates the run's current stage; ``run`` is the :class:`Run` whose ``config``,
    ``stage``, ``agent``, ``trainer``, ``scheduler`` and ``logger`` it uses."""

    def __init__(self, run: Any) -> None:
        self.run = run
        self._anchors: dict[tuple[str, int], dict[str, EpisodeRecord]] = {}  # anchor_laps
        # drive(): the last few drives, by policy
        self._driven: OrderedDict[tuple, tuple[dict[str, Any], list[EpisodeRecord]]] = OrderedDict()

    def drive(
        self,
        stage_steps: int,
        average: bool = False,
        record_positions: bool = False,
        seeds: list[int] | None = None,
    ) -> tuple[dict[str, Any], list[EpisodeRecord]]:
        """The agent's evaluation policy (``average``: its actor's moving average) on ``seeds``
        (None: the stage's evaluation tracks): (metrics stamped with the stage and step
        counters, episodes).

        Evaluation is deterministic, so weights already driven on these tracks in this stage
        (a held actor's, evaluation after evaluation) are not driven again: the result is the
        same, and the drive is the costliest part of an evaluation. Kept for the last few
        drives only; a resumed run drives afresh."""
        run = self.run
        ev = run.config.eval
        if seeds is None:
            seeds = list(range(ev.seed, ev.seed + ev.episodes))
        evaluated = run.stage.evaluated()
        key = (
            evaluated.model_dump_json(),
            run.agent.policy_digest(average),
            tuple(seeds),
            record_positions,
        )
        if key in self._driven:
            self._driven.move_to_end(key)
            metrics, episodes = self._driven[key]
            metrics = copy.deepcopy(metrics)
        else:
            policy = run.agent.average_act if average else None
            metrics, episodes = evaluate_agent(
                run.agent, evaluated, run.config.layout, seeds, policy, record_positions
            )
            self._driven[key] = (copy.deepcopy(metrics), episodes)
            while len(self._driven) > DRIVES_KEPT:
                self._driven.popitem(last=False)
        metrics.update(
            stage=run.stage.name, env_steps=run.trainer.env_steps, stage_steps=stage_steps
        )
        return metrics, episodes

    def evaluate(self, stage_steps: int) -> tuple[dict[str, Any], Decision, list[EpisodeRecord]]:
        """The stage's evaluation at ``stage_steps``: (metrics, the scheduler's decision,
        episodes), logged, then shown to each of the run's evaluation hooks."""
        run = self.run
        ev = run.config.eval
        metrics, episodes = self.drive(stage_steps, record_positions=ev.plot)
        decision = run.scheduler.observe(metrics, stage_steps)
        step = run.trainer.env_steps
        run.logger.eval_scalars(metrics, run.stage.name, step)
        run.logger.criteria(decision.checks, step)
        run.logger.decision(decision.action, decision.reason, step)
        if ev.plot:
            self._log_lap_images(episodes[0], step)
        for hook in run.evaluation_hooks:
            hook(metrics, decision)
        return metrics, decision, episodes

    def evaluate_average(self, stage_steps: int) -> tuple[dict[str, Any], list[EpisodeRecord]]:
        """HandOverConfig.average_role fallback: the actor's moving average on the evaluation
        tracks the actor just drove, logged as ``eval_<stage>_average/<key>``; decides nothing.
        (metrics, episodes)."""
        run = self.run
        metrics, episodes = self.drive(stage_steps, average=True)
        metrics["policy"] = "actor_average"
        run.scheduler.note(metrics, stage_steps)
        step = run.trainer.env_steps
        run.logger.eval_scalars(metrics, f"{run.stage.name}_average", step, overall=False)
        return metrics, episodes

    def _log_lap_images(self, episode: EpisodeRecord, step: int) -> None:
        """The first evaluation track's lap by |CTE|; under gas and brake also by speed, and
        the speed profile beside the classical anchors' on the same track."""
        run = self.run
        run.logger.lap(episode, step)
        if run.stage.speed_mode != "acceleration":
            return
        run.logger.lap(episode, step, by_speed=True)
        profiles = {f"TD3, step {step:,}": episode, **self._anchor_laps(episode.seed)}
        title = f"{run.stage.name}: track {episode.seed}"
        run.logger.speed_profile(profiles, episode, title, step)

    def _anchor_laps(self, seed: int) -> dict[str, EpisodeRecord]:
        """The lap-time anchors on track ``seed``, driven once per stage (they do not learn)."""
        run = self.run
        key = (run.stage.name, seed)
        if key not in self._anchors:
            self._anchors = {key: anchor_laps(run.stage, run.config.layout, seed)}
        return self._anchors[key]
