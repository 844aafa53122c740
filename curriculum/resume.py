"""A run's checkpoint payload: what :meth:`Run.save` writes, and the two ways back from it,
a resume (:meth:`Run.from_checkpoint`) and a new run started at a stage of another run
(:meth:`Run.init_from`). docs/architecture.md, "What a resume restores".

A mixin of :class:`curriculum.runner.Run`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from curriculum.checkpoint import load_checkpoint, save_checkpoint
from curriculum.config import parse_config
from curriculum.scheduler import StageScheduler

if TYPE_CHECKING:
    from curriculum.runner import Run


class RunError(Exception):
    """A run that cannot start or go on; the message says why and what was kept."""


class RunCheckpoints:
    """Run's checkpoint payload, resume and ``--init``."""

    def save(
        self, path: Path, last_eval: dict[str, Any] | None = None, average_as_actor: bool = False
    ) -> None:
        """Write a checkpoint of everything needed to continue; refuses non-finite weights, so
        the last good checkpoint is never replaced by a broken one. ``last_eval`` (default: the
        run's) is the evaluation it records; ``average_as_actor`` saves the actor's moving
        average as its actor (a hand-over candidate, HandOverConfig.average_role)."""
        bad = self.agent.non_finite_modules()
        if bad:
            raise FloatingPointError(f"non-finite weights in {', '.join(bad)}; not saved to {path}")
        save_checkpoint(
            path,
            {
                "config": self.config.model_dump(mode="json"),
                "stage_index": self.stage_index,
                "stage_name": self.stage.name,
                "stage_start": self.stage_start,
                "stage_entered": self.stage_entered,
                "next_eval": self.next_eval,
                "status": self.status,
                "elapsed": self.elapsed,
                "time_spent": self.time_spent,
                "last_eval": self.last_eval if last_eval is None else last_eval,
                "agent": self.agent.state_dict(average_as_actor),
                "buffer": self.buffer.state_dict(),
                "trainer": self.trainer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "completed": self.completed,
                "best_score": self.best_score,
                "last_score": self.last_score,
                "env_rngs": [e.rng.bit_generator.state for e in self.trainer.envs.envs]
                if self.trainer.envs is not None
                else [],
            },
        )

    def init_from(self, checkpoint: str | Path, stage: str) -> None:
        """Start this new run at ``stage`` with the agent and replay buffer of a checkpoint
        (for example another run's ``checkpoints/<previous stage>.pt``). A stage with
        ``entry.replay: clear`` never reads the saved transitions, so they are not loaded, and this
        run's buffer may then differ from the saved one (another ``agent.buffer_size``)."""
        names = [s.name for s in self.config.stages]
        if stage not in names:
            raise RunError(f"--from-stage {stage!r} is not a stage of this config: {names}")
        index = names.index(stage)
        payload = load_checkpoint(checkpoint)
        try:
            self.agent.load_state_dict(payload["agent"])
            if self.config.stages[index].entry.replay != "clear":
                self.buffer.load_state_dict(payload["buffer"])
        except ValueError as e:
            raise RunError(f"cannot start from {checkpoint}: {e}") from None
        self.stage_index = index
        self.scheduler = StageScheduler(self.stage)
        # The step counters start at 0 in the new run, but the policy is trained: no
        # uniform-random warm-up steps.
        self.trainer.skip_warmup = True

    @classmethod
    def from_checkpoint(cls, path: str | Path, run_dir: str | Path | None = None) -> Run:
        """Rebuild a run (agent, buffer, counters, scheduler) from a checkpoint."""
        payload = load_checkpoint(path)
        config = parse_config(payload["config"], f"{path} (embedded config)")
        run = cls(config, run_dir or Path(path).parent.parent)
        run.agent.load_state_dict(payload["agent"])
        run.buffer.load_state_dict(payload["buffer"])
        run.trainer.load_state_dict(payload["trainer"])
        run.stage_index = payload["stage_index"]
        run.stage_start = payload["stage_start"]
        run.next_eval = payload["next_eval"]
        run.scheduler = StageScheduler(run.stage)
        run.scheduler.load_state_dict(payload["scheduler"])
        run.last_eval = payload["last_eval"]
        run.elapsed = payload["elapsed"]
        run.time_spent.update(payload.get("time_spent", {}))  # absent before 2026-12-22
        run.status = "running" if payload["status"] == "interrupted" else payload["status"]
        run.stage_entered = payload["stage_entered"]
        run.completed = payload["completed"]
        run.best_score = payload["best_score"]
        run.last_score = payload.get("last_score")  # absent from checkpoints before 2026-12-22
        run._env_rng_states = payload["env_rngs"]
        return run
