"""Every TensorBoard write of a run, the curriculum's and a peer's: one :class:`RunLogger`
around torch's ``SummaryWriter``.

Tags (all against env steps)::

    train/*, episode/*                  the trainer's scalars (agents.trainer.Trainer.scalars)
    eval/<key>, eval_<stage>/<key>      an evaluation's numeric metrics (what `curriculum
                                        report` reads); eval_<stage>_average/<key> and
                                        eval_<stage>_confirmed/<key> for the moving average's
                                        and the confirmations' (curriculum/selection.py)
    criteria/<metric>/{value,threshold,held} (advance/<metric>/... for a speed level's
    advance checks), curriculum/decision, curriculum/events (text)
    curriculum/stage, curriculum/<tag>_mse, curriculum/<tag>_critic_loss (the warm start),
    curriculum/<stage>/{entry,end}_lap_time_s
    eval/lap, eval/lap_speed, eval/speed_profile   images of the first evaluation track's lap
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tasks.metrics import EpisodeRecord


class RunLogger:
    """TensorBoard event files in ``tb_dir``, opened by :meth:`open` (writes before it, or
    after :meth:`close`, are errors: a run logs only while it trains)."""

    def __init__(self, tb_dir: str | Path) -> None:
        self.dir = Path(tb_dir)
        self._writer: Any = None

    def open(self) -> None:
        from torch.utils.tensorboard import SummaryWriter  # import cost only when training

        self._writer = SummaryWriter(str(self.dir))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def flush(self) -> None:
        self._writer.flush()

    # ------------------------------------------------------------------ scalars
    def scalars(self, logged: list[tuple[str, float, int]]) -> None:
        """(tag, value, env step) triples, in order: the trainer's ``train/*`` and
        ``episode/*`` (Trainer.take_scalars)."""
        for tag, value, step in logged:
            self._writer.add_scalar(tag, value, step)

    def eval_scalars(
        self, metrics: dict[str, Any], stage: str, step: int, overall: bool = True
    ) -> None:
        """An evaluation's numeric metrics as ``eval/<key>`` (unless not ``overall``) and
        ``eval_<stage>/<key>``: the tags `curriculum report` reads from every run directory,
        peers' too."""
        for key, value in metrics.items():
            if isinstance(value, int | float) and not isinstance(value, bool):
                if overall:
                    self._writer.add_scalar(f"eval/{key}", value, step)
                self._writer.add_scalar(f"eval_{stage}/{key}", value, step)

    def criteria(self, checks: list[dict[str, Any]], step: int) -> None:
        """Each criterion's value (where there is one), threshold and whether it held, under
        ``criteria/`` or, for a speed level's ``advance`` checks, ``advance/``."""
        for c in checks:
            tag = f"{'advance' if c.get('advance') else 'criteria'}/{c['metric']}"
            if c["value"] is not None:
                self._writer.add_scalar(f"{tag}/value", c["value"], step)
            self._writer.add_scalar(f"{tag}/threshold", c["threshold"], step)
            self._writer.add_scalar(f"{tag}/held", float(c["held"]), step)

    def decision(self, action: str, reason: str, step: int) -> None:
        self._writer.add_text("curriculum/decision", f"{action}: {reason}", step)

    def event(self, text: str, step: int) -> None:
        """A line of the run's story (stage entries, warm starts, hand-overs, stage ends)."""
        self._writer.add_text("curriculum/events", text, step)

    def stage_index(self, index: int, step: int) -> None:
        self._writer.add_scalar("curriculum/stage", index, step)

    def actor_fit(self, tag: str, mse: float, critic_loss: float | None, step: int) -> None:
        """A warm start's fit (``curriculum/<tag>_mse``) and its critic steps' mean loss."""
        if critic_loss is not None:
            self._writer.add_scalar(f"curriculum/{tag}_critic_loss", critic_loss, step)
        self._writer.add_scalar(f"curriculum/{tag}_mse", mse, step)

    def lap_time(self, stage: str, when: str, seconds: float, step: int) -> None:
        """The mean lap time of the stage's entry or end (``when``) weights, in seconds."""
        self._writer.add_scalar(f"curriculum/{stage}/{when}_lap_time_s", seconds, step)

    # ------------------------------------------------------------------ images
    def lap(self, episode: EpisodeRecord, step: int, by_speed: bool = False) -> None:
        """``episode``'s lap coloured by |CTE| (``eval/lap``) or by speed (``eval/lap_speed``)."""
        from tasks.plotting import plot_episode

        if by_speed:
            image = plot_episode(episode, episode.track, color_by="speed")
            self._writer.add_image("eval/lap_speed", image, step, dataformats="HWC")
        else:
            image = plot_episode(episode, episode.track)
            self._writer.add_image("eval/lap", image, step, dataformats="HWC")

    def speed_profile(
        self, profiles: dict[str, EpisodeRecord], episode: EpisodeRecord, title: str, step: int
    ) -> None:
        """Speed against distance along ``episode``'s track for each of ``profiles``."""
        from tasks.speed_profile import plot_speed_profile

        image = plot_speed_profile(profiles, episode.track, title=title)
        self._writer.add_image("eval/speed_profile", image, step, dataformats="HWC")
