"""The confirmation gate compares like with like: a candidate's score over the evaluation
tracks against the best's over the same tracks, its confirmed score against the best's
confirmed one; the hand-over likewise (issue 46, case 16)."""

from __future__ import annotations

import numpy as np

import curriculum.selection as selection
from curriculum.run_dir import RunDir
from curriculum.scheduler import StageScheduler
from curriculum.selection import WeightSelection
from tasks.metrics import EpisodeRecord, compute_metrics


class Quiet:
    def eval_scalars(self, *args, **kwargs) -> None:
        pass


def tracks(rewards: list[float], first: int) -> list[EpisodeRecord]:
    """One-step episodes: each track's reward per step is its reward."""
    return [
        EpisodeRecord(first + k, np.zeros(1), np.array([r]), np.ones(1), False, False, 10, 3)
        for k, r in enumerate(rewards)
    ]


def test_a_candidate_is_confirmed_only_if_it_beats_the_best_on_the_same_tracks(
    tmp_path, monkeypatch, smoke
):
    config = smoke.config(1, hand_over={"weights": "best", "confirm_episodes": 2})
    stage, ev = config.stages[0], config.eval
    monkeypatch.setattr(selection, "selection_score", lambda m, s: [m["avg_reward_per_step"]])
    confirm_rewards = {1: [3.0, 3.0], 2: [4.4, 4.4]}  # the confirmation tracks, per evaluation
    driven = []

    def drive(stage_steps, average, seeds):
        driven.append(stage_steps)
        return tracks(confirm_rewards[stage_steps], seeds[0])

    paths = RunDir(tmp_path / "run")
    paths.checkpoints.mkdir(parents=True)
    saved = []

    def save(path, metrics, average):
        saved.append(metrics["stage_steps"])
        paths.save(path, {"last_eval": metrics})

    chooser = WeightSelection(paths, save, Quiet(), ev, drive=drive)
    scheduler = StageScheduler(stage)

    def evaluate(stage_steps: int, rewards: list[float]) -> dict:
        episodes = tracks(rewards, ev.seed)
        metrics = compute_metrics(episodes)
        metrics.update(stage=stage.name, env_steps=stage_steps * 100, stage_steps=stage_steps)
        chooser.judge(stage, scheduler, metrics, episodes)
        chooser.commit()
        return metrics

    evaluate(1, [5.0, 5.0])  # the best: 5 on the evaluation tracks, 4 over all four
    last = evaluate(2, [4.5, 4.5])  # below the best's 5 there, above its 4 over four tracks
    assert driven == [1] and saved == [1]  # not confirmed: it lost on the same tracks
    # Nor handed over: the last's 4.5 is judged against the best's 5 on those tracks.
    best = chooser.best_to_hand_over(stage, last)
    assert best is not None and best["last_eval"]["stage_steps"] == 1
    assert best["last_eval"]["episodes"] == 4  # the best's metrics over all its tracks
    assert best["last_eval"]["evaluation_tracks"]["episodes"] == 2  # and over the first two
    # A resume judges the same way: the best's score over the evaluation tracks is kept.
    resumed = WeightSelection(paths, save, Quiet(), ev, drive=drive)
    resumed.load_state_dict(chooser.state_dict())
    assert resumed.best_eval_score == [5.0] and resumed.best_score == [4.0]
