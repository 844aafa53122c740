"""The choice of a stage's weights: which evaluation is its best, whether a would-be best is
confirmed on more tracks, whether the actor's moving average is judged beside it, and whether
the stage hands over its best or its last weights. One :class:`WeightSelection`, used by the
curriculum's runs and the peers' alike, in the spirit of Stable-Baselines3's ``EvalCallback``
(one object that evaluates and keeps the best); docs/architecture.md, "Learning where to be
fast: the lap-time stage".
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from curriculum.checkpoint import atomic_rename
from curriculum.config import EvalConfig, StageConfig
from curriculum.logger import RunLogger
from curriculum.run_dir import RunDir
from curriculum.scheduler import Decision, StageScheduler, selection_score
from tasks.metrics import EpisodeRecord, compute_metrics

SaveBest = Callable[[Path, dict[str, Any], bool], None]
"""Writes the best checkpoint: (path, the evaluation's metrics, whether the weights judged
were the actor's moving average)."""
Drive = Callable[[int, bool, list[int]], list[EpisodeRecord]]
"""Drives the evaluated policy (the average's with True) on the track seeds: (stage steps,
average, seeds) -> episodes."""
Evaluation = tuple[dict[str, Any], list[EpisodeRecord]]


class WeightSelection:
    """Keeps the stage's best evaluation's weights in ``checkpoints/<stage>.best.pt`` and says
    at the stage's end which weights to hand over.

    A new best is written first as a candidate (``RunDir.best_candidate``), which the next
    latest.pt records with its score; :meth:`commit`, once latest.pt is written, renames it
    to ``<stage>.best.pt``. So a crash at any moment leaves the best checkpoint and the best
    score latest.pt holds in agreement: a candidate latest.pt never recorded is deleted, one
    it recorded is renamed by the resumed run's first :meth:`commit`.

    Args:
        paths: the run directory.
        save: writes the best checkpoint (SaveBest).
        logger: where confirmations are logged (``eval_<stage>_confirmed/<key>``).
        eval_config: the evaluation tracks; confirmations drive the ones after them.
        drive: drives more tracks for a confirmation (HandOverConfig.confirm_episodes); None
            confirms nothing (a peer).
        evaluate_average: evaluates the actor's moving average on the evaluation tracks
            (HandOverConfig.average_role fallback); None judges no average (a peer).
        average_moved: whether the average differs from the actor yet.
    """

    def __init__(
        self,
        paths: RunDir,
        save: SaveBest,
        logger: RunLogger,
        eval_config: EvalConfig,
        drive: Drive | None = None,
        evaluate_average: Callable[[int], Evaluation] | None = None,
        average_moved: Callable[[], bool] = lambda: False,
    ) -> None:
        self.paths, self._save, self.logger, self.eval = paths, save, logger, eval_config
        self._drive, self._evaluate_average = drive, evaluate_average
        self._average_moved = average_moved
        self.best_score: list[float] | None = None  # selection_score of the stage's best
        # The best's score over the evaluation tracks alone: what a new evaluation, over the
        # same tracks, must beat before it is confirmed (best_score is over more, if confirmed)
        self.best_eval_score: list[float] | None = None
        self.last_score: list[float] | None = None  # the last evaluation's, as judged
        self.last_confirmed = False  # whether last_score is over the confirmation's tracks
        # The best candidate not yet renamed to <stage>.best.pt: (stage, env steps)
        self.pending: tuple[str, int] | None = None

    def reset(self) -> None:
        """A new stage: no best yet."""
        self.best_score = self.best_eval_score = self.last_score = None
        self.last_confirmed = False

    def judge(
        self,
        stage: StageConfig,
        scheduler: StageScheduler | None,
        metrics: dict[str, Any],
        episodes: list[EpisodeRecord],
        decision: Decision | None = None,
    ) -> None:
        """After an evaluation of the actor (``metrics`` over ``episodes``, with the
        scheduler's ``decision``): keep it if it is the best so far; where it missed a
        criterion, judge the actor's moving average too (average_role fallback)."""
        self.commit()  # a peer's latest.pt was written since its last evaluation
        self.last_score, self.last_confirmed = self._keep_if_best(
            stage, scheduler, metrics, episodes
        )
        missed = decision is not None and not all(c["held"] for c in decision.checks)
        fallback = stage.hand_over.average_role == "fallback" and self._evaluate_average is not None
        if fallback and missed and self._average_moved():
            average = self._evaluate_average(metrics["stage_steps"])
            self._keep_if_best(stage, scheduler, *average, average=True)

    def _keep_if_best(
        self,
        stage: StageConfig,
        scheduler: StageScheduler | None,
        metrics: dict[str, Any],
        episodes: list[EpisodeRecord],
        average: bool = False,
    ) -> tuple[list[float], bool]:
        """Save the stage's best checkpoint if ``metrics`` (of the actor, or of its moving
        average, over ``episodes``) score above the best so far, confirmed on more tracks
        first with HandOverConfig.confirm_episodes. Each comparison is over the same tracks:
        the evaluation tracks against the best's score over them, then the confirmation's
        against the best's over those. Returns the score it was judged by and whether that
        is over the confirmation's tracks."""
        score = selection_score(metrics, stage)
        if self.best_eval_score is not None and not score > self.best_eval_score:
            return score, False
        eval_score = score
        confirmed = bool(stage.hand_over.confirm_episodes and self._drive is not None)
        if confirmed:
            metrics = self._confirm(stage, metrics, episodes, average)
            score = selection_score(metrics, stage)
            kept = self.best_score is None or score > self.best_score
            verdict = "kept as the stage's best" if kept else "not kept, the best scores higher"
            reason = f"over {metrics['episodes']} tracks: {verdict}"
            scheduler.note(metrics, metrics["stage_steps"], "confirmation", reason)
            if not kept:
                return score, True
        # The stage's best policy so far. It is chosen on the evaluation tracks, so report
        # it on other tracks (`curriculum eval --best --seed ...`). A candidate until the
        # latest.pt that records best_score is written (commit).
        self.best_score, self.best_eval_score = score, eval_score
        self.pending = (stage.name, int(metrics["env_steps"]))
        self._save(self.paths.best_candidate(*self.pending), metrics, average)
        return score, confirmed

    def commit(self) -> None:
        """After latest.pt is written (it records the candidate): the best candidate becomes
        ``<stage>.best.pt``; candidates no latest.pt recorded (a crash before it was
        written) are deleted. Called by the run after each latest.pt, and on each
        evaluation and stage end (a peer writes latest.pt between them)."""
        if self.pending is not None:
            candidate = self.paths.best_candidate(*self.pending)
            if candidate.is_file():  # else renamed before a crash that left latest.pt as it was
                atomic_rename(candidate, self.paths.checkpoint(self.pending[0], "best"))
            self.pending = None
        for stale in self.paths.checkpoints.glob(self.paths.best_candidate("*", "*").name):
            stale.unlink(missing_ok=True)

    def _confirm(
        self,
        stage: StageConfig,
        metrics: dict[str, Any],
        episodes: list[EpisodeRecord],
        average: bool,
    ) -> dict[str, Any]:
        """HandOverConfig.confirm_episodes: the same policy on the next evaluation tracks; the
        metrics over these and ``episodes`` together, logged as
        ``eval_<stage>_confirmed/<key>``, with ``metrics`` (over the evaluation tracks alone,
        its episodes left out) kept as ``evaluation_tracks``."""
        first = self.eval.seed + self.eval.episodes
        seeds = list(range(first, first + stage.hand_over.confirm_episodes))
        more = self._drive(metrics["stage_steps"], average, seeds)
        confirmed = compute_metrics(episodes + more)
        confirmed.update({k: metrics[k] for k in ("stage", "env_steps", "stage_steps")})
        if average:
            confirmed["policy"] = "actor_average"
        step = metrics["env_steps"]
        self.logger.eval_scalars(confirmed, f"{stage.name}_confirmed", step, overall=False)
        confirmed["evaluation_tracks"] = {k: v for k, v in metrics.items() if k != "per_episode"}
        return confirmed

    def best_to_hand_over(
        self, stage: StageConfig, last_eval: dict[str, Any]
    ) -> dict[str, Any] | None:
        """At the stage's end: the best checkpoint's payload where the stage hands over its
        best (``hand_over.weights: best``) and that scores above the last evaluation over the
        same tracks (the confirmation's where the last was confirmed, else the evaluation
        tracks); None keeps the last weights."""
        self.commit()
        best = self.paths.checkpoint(stage.name, "best")
        if stage.hand_over.weights != "best" or not best.is_file():
            return None
        payload = self.paths.load(best)
        last_score = self.last_score
        if last_score is None:
            last_score = selection_score(last_eval, stage)
        judged = payload["last_eval"]
        if not self.last_confirmed:  # the best's metrics over the evaluation tracks alone
            judged = judged.get("evaluation_tracks", judged)
        return payload if selection_score(judged, stage) > last_score else None

    @staticmethod
    def handed_over(metrics: dict[str, Any]) -> str:
        """How the stage's end names the best evaluation it hands over."""
        text = f"best evaluation, stage step {metrics['stage_steps']:,}"
        if metrics.get("policy") == "actor_average":
            text += " (the actor's moving average)"
        return text

    def state_dict(self) -> dict[str, Any]:
        pending = None if self.pending is None else list(self.pending)
        return {
            "best_score": self.best_score,
            "best_eval_score": self.best_eval_score,
            "last_score": self.last_score,
            "last_confirmed": self.last_confirmed,
            "best_pending": pending,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.best_score, self.last_score = state["best_score"], state["last_score"]
        self.best_eval_score = state["best_eval_score"]
        self.last_confirmed = state["last_confirmed"]
        pending = state["best_pending"]
        self.pending = None if pending is None else (pending[0], int(pending[1]))
