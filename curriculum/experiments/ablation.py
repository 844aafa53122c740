"""Ablations of a curriculum (``curriculum sweep --ablate``): a config's raw data in, the
variant's raw data out, validated by :func:`curriculum.config.parse_config` under the variant's
own name, so its run directory's ``config.yaml`` shows the stages it ran.

- ``drop:STAGE``: the stage is removed; the next stage starts from the one before it. It takes
  the dropped stage's ``learner`` settings it does not set itself, so every later stage trains
  with the settings it had in the whole curriculum. Refused where the next stage's entry needs
  what the dropped stage made (a warm start with nothing stored before it, or with only
  forced-speed rows to imitate; a relabel of rows stored under other reward constants, which
  parse_config names).
- ``last-alone``: the last stage alone from scratch, with the whole curriculum's budget (the sum
  of the stages' ``max_steps``) and the learner settings in force there. Its ``min_steps`` stays,
  unless it was the stage's whole budget (it then is the new one); criteria, hand-over and TD3+BC
  stay. What acts on a previous stage's leavings goes: ``entry.warm_start`` (nothing stored to
  fit, no action newly unmasked) and ``entry.replay`` becomes ``keep`` (the buffer is empty).
  Refused for a one-stage run, where it would be the config itself.
- ``scale:STAGE=F``: the stage's ``max_steps`` times F (rounded, at least 1); ``min_steps``
  stays, capped at the new budget (the new budget where it was the whole one).

Dropping stages from a run whose stages share one layout leaves stages that share it, so no
variant of a valid config fails the run's layout check.
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass
from typing import Any, Literal

from curriculum.config import ConfigError, RunConfig, parse_config

KINDS = ("drop", "last-alone", "scale")
USAGE = "expected drop:STAGE, last-alone or scale:STAGE=FACTOR (e.g. scale:fixed_speed=0.5)"
FORCED_SPEED = ("fixed_speed", "sampled_speed")
"""Stage kinds whose stored gas and brake are 0: the wheel speed is forced, not driven."""


class AblationError(ValueError):
    """An ``--ablate`` that does not parse; the message is one line."""


@dataclass(frozen=True)
class Ablation:
    """One variant of a curriculum: ``kind`` on ``stage`` (None for last-alone)."""

    kind: Literal["drop", "last-alone", "scale"]
    stage: str | None = None
    factor: float | None = None
    """scale only: the multiple of the stage's max_steps."""

    @property
    def text(self) -> str:
        """As given to ``--ablate``: ``drop:sampled_speed``, ``scale:fixed_speed=0.5``."""
        if self.kind == "last-alone":
            return self.kind
        return f"{self.kind}:{self.stage}" + (f"={self.factor:g}" if self.kind == "scale" else "")

    @property
    def suffix(self) -> str:
        """Added to the config's name (a valid name: letters, digits, ``_.-``):
        ``drop.sampled_speed``, ``last-alone``, ``scale.fixed_speed.x0.5``."""
        if self.kind == "last-alone":
            return self.kind
        tail = f".x{self.factor:g}" if self.kind == "scale" else ""
        return f"{self.kind}.{self.stage}{tail}"


def parse_ablation(text: str) -> Ablation:
    """``"drop:sampled_speed"`` -> Ablation("drop", "sampled_speed"); AblationError otherwise."""
    text = text.strip()
    if text == "last-alone":
        return Ablation("last-alone")
    m = re.fullmatch(r"(drop|scale):([A-Za-z0-9_.-]+)(?:=(.*))?", text)
    if m is None:
        raise AblationError(f"--ablate {text!r}: {USAGE}")
    kind, stage, factor = m[1], m[2], m[3]
    if kind == "drop":
        if factor is not None:
            raise AblationError(f"--ablate {text!r}: drop takes no value; {USAGE}")
        return Ablation("drop", stage)
    try:
        value = float(factor) if factor is not None else None
    except ValueError:
        value = None
    if value is None or not 0 < value < float("inf"):
        raise AblationError(
            f"--ablate {text!r}: scale needs a positive factor of the stage's max_steps, "
            "e.g. scale:fixed_speed=0.5"
        )
    return Ablation("scale", stage, value)


def _learner(config: RunConfig, index: int) -> dict[str, Any]:
    """Stage ``index``'s own learner block, None values left out."""
    return config.stages[index].learner.model_dump(mode="json", exclude_none=True)


def _index(config: RunConfig, ablation: Ablation, source: str) -> int:
    names = [s.name for s in config.stages]
    if ablation.stage not in names:
        raise ConfigError(
            f"{source}: --ablate {ablation.text}: no stage {ablation.stage!r}; the stages are "
            + ", ".join(names)
        )
    return names.index(ablation.stage)


def _refuse_entry(config: RunConfig, index: int, source: str, why: str) -> None:
    """Refuse where stage ``index`` of the variant cannot enter as its config says."""
    stage = config.stages[index]
    ws = stage.entry.warm_start
    if ws is None:
        return
    if index == 0:
        raise ConfigError(
            f"{source}: {why}: stage {stage.name!r} would start the run, but its "
            "entry.warm_start fits its actor at a previous stage's stored states, and none "
            "comes before it"
        )
    kept = []  # the stages whose rows are in the buffer at this stage's entry
    for earlier in reversed(config.stages[:index]):
        kept.append(earlier)
        if earlier.entry.replay == "clear":
            break
    if ws.target == "stored" and all(s.kind in FORCED_SPEED for s in kept):
        raise ConfigError(
            f"{source}: {why}: stage {stage.name!r}'s entry.warm_start (target: stored) fits "
            "gas and brake to the stored ones, but its buffer would hold only forced-speed rows "
            f"({', '.join(s.name for s in reversed(kept))}), whose gas and brake are 0"
        )


def ablate(data: dict[str, Any], ablation: Ablation, source: str = "<config>") -> dict[str, Any]:
    """The raw config ``data`` (as read from YAML, any ``--set`` applied) with ``ablation``
    applied and renamed ``<name>-<suffix>``; raises ConfigError (one line, naming ``source``
    and the ablation) where the variant cannot run as configured."""
    base = parse_config(data, source)
    why = f"--ablate {ablation.text}"
    where = f"{source} with {why}"
    out = copy.deepcopy(data)
    stages: list[dict[str, Any]] = out["stages"]
    out["name"] = f"{base.name}-{ablation.suffix}"
    if ablation.kind == "drop":
        i = _index(base, ablation, source)
        if len(stages) == 1:
            raise ConfigError(f"{source}: {why}: it is the run's only stage")
        if i + 1 < len(stages):  # the next stage takes the settings the dropped one set on
            stages[i + 1]["learner"] = {**_learner(base, i), **_learner(base, i + 1)}
        del stages[i]
        try:
            variant = parse_config(out, where)
        except ConfigError as e:
            if "relabels transitions" not in str(e) or base.stages[i].entry.replay != "clear":
                raise
            raise ConfigError(
                f"{e} (in the whole curriculum {ablation.stage}, dropped here, emptied the "
                "buffer on its entry: entry.replay: clear)"
            ) from None
        if i < len(variant.stages):
            _refuse_entry(variant, i, source, why)
        return out
    if ablation.kind == "scale":
        i = _index(base, ablation, source)
        old = base.stages[i]
        scaled = old.with_budget(max(1, round(old.max_steps * ablation.factor)))
        stages[i].update(max_steps=scaled.max_steps, min_steps=scaled.min_steps)
        parse_config(out, where)
        return out
    if len(stages) == 1:
        raise ConfigError(f"{source}: {why}: the run has one stage, so it is the config itself")
    stage = copy.deepcopy(stages[-1])
    alone = base.stages[-1].with_budget(sum(s.max_steps for s in base.stages))
    stage.update(max_steps=alone.max_steps, min_steps=alone.min_steps)
    learner: dict[str, Any] = {}
    for i in range(len(base.stages)):  # as RunConfig.learner_settings folds them
        learner.update(_learner(base, i))
    stage["learner"] = learner
    stage.pop("takes_unused_budget", None)  # nothing runs before it
    entry = dict(stage.get("entry") or {})
    entry.pop("warm_start", None)
    entry["replay"] = "keep"
    stage["entry"] = entry
    out["stages"] = [stage]
    parse_config(out, where)
    return out


def stage_summary(config: RunConfig) -> list[str]:
    """The stages a config runs, each with its budget: ``["fixed_speed (600 steps)", ...]``,
    ``"... (600 steps + unused)"`` where it takes the budget left before it."""
    return [
        f"{s.name} ({s.max_steps:,} steps{' + unused' if s.takes_unused_budget else ''})"
        for s in config.stages
    ]
