"""A run's checkpoint payload: what :meth:`Run.save` writes, and the two ways back from it,
a resume (:meth:`Run.from_checkpoint`) and a new run started at a stage of another run
(:meth:`Run.init_from`). docs/architecture.md, "What a resume restores".

The payload's fields are listed once, in :data:`RUN_STATE` and :data:`COMPONENTS`, and saved
and restored by name; ``checkpoint.FORMAT`` names the layout, and a checkpoint of another
format is refused when it is read.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from curriculum.checkpoint import load_checkpoint
from curriculum.run_dir import RunDir
from curriculum.scheduler import StageScheduler

RUN_STATE = (
    "stage_index",
    "stage_start",
    "stage_entered",
    "next_eval",
    "status",
    "elapsed",
    "time_spent",
    "last_eval",
    "completed",
    "ending",
)
"""The run's own attributes a checkpoint holds, saved and restored under their names."""

LATER_STATE = {"started_from": None}
"""Attributes added to the payload since its format began, with the value a checkpoint
without one restores (it was written before they existed)."""

COMPONENTS = ("agent", "buffer", "trainer", "scheduler")
"""The run's collaborators a checkpoint holds as their ``state_dict()`` under their names,
restored by their ``load_state_dict()``. The run's ``selection`` (curriculum/selection.py)
keeps its state flat, as ``best_score``, ``best_eval_score``, ``last_score``, ... (its
``state_dict``)."""


class RunError(Exception):
    """A run that cannot start or go on; the message says why and what was kept."""


class RunCheckpoints:
    """The checkpoint payload of ``run`` (a :class:`curriculum.runner.Run`): save, restore
    and ``--init``."""

    def __init__(self, run: Any) -> None:
        self.run = run

    def save(
        self, path: Path, last_eval: dict[str, Any] | None = None, average_as_actor: bool = False
    ) -> None:
        """Write a checkpoint of everything needed to continue; refuses non-finite weights, so
        the last good checkpoint is never replaced by a broken one. ``last_eval`` (default: the
        run's) is the evaluation it records; ``average_as_actor`` saves the actor's moving
        average as its actor (a hand-over candidate, HandOverConfig.average_role)."""
        run = self.run
        bad = run.agent.non_finite_modules()
        if bad:
            raise FloatingPointError(f"non-finite weights in {', '.join(bad)}; not saved to {path}")
        payload: dict[str, Any] = {
            "config": run.config.model_dump(mode="json"),
            "stage_name": run.stage.name,  # for readers (curriculum eval): the stage it is in
            **{name: getattr(run, name) for name in (*RUN_STATE, *LATER_STATE)},
        }
        if last_eval is not None:
            payload["last_eval"] = last_eval
        for name in COMPONENTS:
            kwargs = {"average_as_actor": average_as_actor} if name == "agent" else {}
            payload[name] = getattr(run, name).state_dict(**kwargs)
        payload.update(run.selection.state_dict())
        envs = run.trainer.envs
        payload["env_rngs"] = [e.rng.bit_generator.state for e in envs.envs] if envs else []
        run.paths.save(path, payload)

    def restore(self, payload: dict[str, Any]) -> None:
        """Put the run where ``payload`` (a checkpoint of its own config) left it."""
        run = self.run
        self._check_fits(payload)
        for name in RUN_STATE:
            setattr(run, name, payload[name])
        for name, absent in LATER_STATE.items():
            setattr(run, name, payload.get(name, absent))
        # Interrupted runs go on; finished and stopped ones keep their status.
        run.status = "running" if run.status == "interrupted" else run.status
        run.scheduler = StageScheduler(run.budgeted(run.stage_index))
        try:
            for name in COMPONENTS:
                getattr(run, name).load_state_dict(payload[name])
        except (ValueError, RuntimeError) as e:  # another buffer size, network, ...
            message = " ".join(str(e).split())
            raise RunError(f"the checkpoint does not fit the run's config: {message}") from None
        run.selection.load_state_dict(payload)
        # Applied when the stage is entered again: the envs are built there.
        run.resumed_env_rngs = payload["env_rngs"]

    def _check_fits(self, payload: dict[str, Any]) -> None:
        """RunError, in one line, where the run's config (another than the checkpoint's, with
        ``curriculum resume --force``) cannot take ``payload``."""
        run = self.run
        saved = (payload["buffer"]["obs_dim"], payload["buffer"]["act_dim"])
        mine = (run.agent.obs_dim, run.agent.act_dim)
        if saved != mine:
            raise RunError(
                f"the checkpoint's observation and action layout ({saved[0]} observations, "
                f"{saved[1]} actions) differs from the config's ({mine[0]}, {mine[1]}): a run "
                "resumes only with its own layout (layout.*, the stages' kinds)"
            )
        names = [s.name for s in run.config.stages]
        index, stage = payload["stage_index"], payload["stage_name"]
        if index >= len(names) or names[index] != stage:
            raise RunError(
                f"the checkpoint is in stage {index + 1} ({stage!r}); the config's stages are "
                f"{names}: a run resumes only in the stage it was in, at the same place"
            )

    def init_from(self, checkpoint: str | Path, stage: str) -> None:
        """Start this new run at ``stage`` with the agent and replay buffer of a checkpoint
        (for example another run's ``checkpoints/<previous stage>.pt``). A stage with
        ``entry.replay: clear`` never reads the saved transitions, so they are not loaded, and this
        run's buffer may then differ from the saved one (another ``agent.buffer_size``)."""
        run = self.run
        names = [s.name for s in run.config.stages]
        if stage not in names:
            raise RunError(f"--from-stage {stage!r} is not a stage of this config: {names}")
        index = names.index(stage)
        payload = load_checkpoint(checkpoint)
        try:
            run.agent.load_state_dict(payload["agent"])
            if run.config.stages[index].entry.replay != "clear":
                run.buffer.load_state_dict(payload["buffer"])
        except ValueError as e:
            raise RunError(f"cannot start from {checkpoint}: {e}") from None
        run.stage_index = index
        run.scheduler = StageScheduler(run.budgeted(run.stage_index))
        run.started_from = spent_before(Path(checkpoint), payload)
        # The step counters start at 0 in the new run, but the policy is trained: no
        # uniform-random warm-up steps. The paper's one-off reductions go on as in the run the
        # checkpoint came from: done where it had done them, and the tau reduction's min_steps
        # counted over that run's steps too (else a last stage started so reduced tau later
        # than the whole run's and parted from it; docs/experiments.md, 2026-12-25).
        run.trainer.skip_warmup = True
        before = payload["trainer"]
        run.trainer.steps_before = run.started_from["env_steps"]
        run.trainer.noise_reduced = bool(before["noise_reduced"])
        run.trainer.tau_reduced = bool(before["tau_reduced"])


def spent_before(checkpoint: Path, payload: dict[str, Any]) -> dict[str, Any]:
    """What a run started from ``checkpoint`` (its ``payload``) had cost to get there, for
    whole-run figures (``curriculum report``): env steps and wall-clock seconds at the end of
    the checkpoint's stage as its run directory's state.json recorded them (a stage's best
    weights are saved before it ends), else at the checkpoint (``elapsed_at`` says which for
    the seconds, which runs before 2026-12-24 did not record); plus what the runs before cost
    where that run was itself started from another's checkpoint."""
    stage = payload["stage_name"]
    steps, seconds, elapsed_at = (
        int(payload["trainer"]["env_steps"]),
        payload["elapsed"],
        "checkpoint",
    )
    try:
        records = json.loads(RunDir(checkpoint.parent.parent).state.read_text())
        ended = [c for c in records["completed_stages"] if c["stage"] == stage]
    except (OSError, ValueError, KeyError, TypeError):
        ended = []
    if ended:
        steps = int(ended[-1]["env_steps"])
        if "elapsed_s" in ended[-1]:
            seconds, elapsed_at = ended[-1]["elapsed_s"], "stage end"
    before = payload.get("started_from") or {}
    return {
        "checkpoint": str(checkpoint),
        "stage": stage,
        "env_steps": steps + before.get("env_steps", 0),
        "elapsed_s": float(seconds) + before.get("elapsed_s", 0.0),
        "elapsed_at": elapsed_at,
    }
