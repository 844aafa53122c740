"""StageConfig.price: a Lagrange multiplier on one reward term, set by the stage's evaluations."""

from __future__ import annotations

import json

import pytest
from run_helpers import crash_in, crashed_run

from curriculum.config import ConfigError, PriceConfig, parse_config
from curriculum.price import NOT_THE_ACTOR, price_weight, priced_shaping
from curriculum.runner import Run
from tasks.rewards import TERM_INDEX

PRICE = {"metric": "avg_cte", "target": 0.4, "step": 5.0, "max_weight": 12.0}


def record(value, action="continue"):
    return {"action": action, "metrics": {"avg_cte": value}}


def test_the_price_rises_over_the_target_falls_under_it_and_stays_in_its_bounds():
    price = PriceConfig(**PRICE)
    assert price_weight(price, []) == 0.0
    # 0.8 is twice the target: +5 each; 0.2 is half of it: -2.5.
    assert price_weight(price, [record(0.8), record(0.8)]) == pytest.approx(10.0)
    assert price_weight(price, [record(0.8), record(0.8), record(0.2)]) == pytest.approx(7.5)
    assert price_weight(price, [record(0.8)] * 5) == pytest.approx(12.0)  # max_weight
    assert price_weight(price, [record(0.2), record(0.8)]) == pytest.approx(5.0)  # not below 0
    # The moving average's and the confirmations' records are not the actor's evaluations,
    # and an evaluation without the metric moves nothing.
    others = [record(4.0, "candidate"), record(4.0, "confirmation"), record(None)]
    assert price_weight(price, [record(0.8), *others]) == pytest.approx(5.0)


def test_the_price_adds_to_the_learners_own_shaping_of_its_term():
    price = PriceConfig(**PRICE)
    shaping, weight = priced_shaping(price, {"centre_abs": 1.0, "progress": 2.0}, [record(0.8)])
    assert (shaping, weight) == ({"centre_abs": 6.0, "progress": 2.0}, 5.0)
    assert priced_shaping(None, {"centre_abs": 1.0}, [record(0.8)]) == ({"centre_abs": 1.0}, 0.0)


def test_a_price_on_an_unknown_term_is_refused_naming_the_key(smoke):
    data = smoke.data(2)
    data["stages"][1]["price"] = {**PRICE, "term": "centre_squared"}
    message = r"stages\[1\]\(sampled_speed\)\.price\.term: Input should be .*centre_abs"
    with pytest.raises(ConfigError, match=message):
        parse_config(data, str(smoke.path))


def _priced(smoke):
    data = smoke.data(2)
    # A target far under any CTE the smoke run drives, so every evaluation raises the price.
    data["stages"][1].update(
        price={**PRICE, "target": 1e-3, "max_weight": 1e6}, criteria=[], max_steps=900
    )
    return parse_config(data, str(smoke.path))


def _centre_abs(run) -> float:
    return float(run.trainer._shaping[TERM_INDEX["centre_abs"]])


def test_the_critics_learn_the_priced_term_and_a_resume_recomputes_the_price(tmp_path, smoke):
    config = _priced(smoke)
    base = config.learner_settings(1).reward_shaping.get("centre_abs", 0.0)
    whole = Run(config, tmp_path / "whole")
    whole.create()
    assert whole.train() == "finished"
    history = whole.scheduler.history
    assert sum(r["action"] not in NOT_THE_ACTOR for r in history) >= 2
    weight = price_weight(config.stages[1].price, history)
    assert weight > 0
    assert _centre_abs(whole) == pytest.approx(base + weight)

    # Killed after the priced stage's first evaluation and resumed: its first iteration
    # learns at the price that evaluation set, recomputed from the checkpoint's history.
    run_dir = tmp_path / "crashed"
    crashed_run(config, run_dir, crash_in("sampled_speed"))
    state = json.loads((run_dir / "state.json").read_text())
    assert state["stage"] == "sampled_speed" and state["history"]
    expected = base + price_weight(config.stages[1].price, state["history"])
    assert expected > base
    resumed = Run.from_checkpoint(run_dir / "checkpoints" / "latest.pt")
    seen: list[float] = []
    resumed.progress = lambda info: seen.append(_centre_abs(resumed))
    assert resumed.train() == "finished"
    assert seen[0] == pytest.approx(expected)
