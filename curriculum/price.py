"""A learned price on one criterion (StageConfig.price): a Lagrange multiplier on a reward term.

Written here: TD3 libraries have no constrained variant for a criterion measured by whole-lap
evaluations. The multiplier is a function of the stage's evaluation history alone, which the
checkpoint holds, so a resumed stage recomputes it and needs no state of its own.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from curriculum.config import PriceConfig

# Scheduler records that are not the actor's evaluation: the moving average beside it and a
# would-be best driven on more tracks (StageScheduler.note).
NOT_THE_ACTOR = ("candidate", "confirmation")


def price_weight(price: PriceConfig, history: Iterable[dict[str, Any]]) -> float:
    """The term's added weight after the actor's evaluations in ``history`` (a stage's
    StageScheduler.history, oldest first): from 0, each moves it by ``step * (metric / target
    - 1)``, clipped to [0, max_weight]."""
    weight = 0.0
    for record in history:
        value = record["metrics"].get(price.metric)
        if record["action"] in NOT_THE_ACTOR or value is None:
            continue
        weight += price.step * (value / price.target - 1.0)
        weight = min(max(weight, 0.0), price.max_weight)
    return weight


def priced_shaping(
    price: PriceConfig | None, shaping: dict[str, float], history: Iterable[dict[str, Any]]
) -> tuple[dict[str, float], float]:
    """The learner's ``shaping`` (TD3Config.reward_shaping) with the price's weight added on
    its term, and that weight; ``shaping`` itself (and 0) without a price."""
    if price is None:
        return shaping, 0.0
    weight = price_weight(price, history)
    return {**shaping, price.term: shaping.get(price.term, 0.0) + weight}, weight
