"""StageConfig and RunConfig: each block's checks, the learner settings in force, older configs."""

from __future__ import annotations

import copy

import pytest
from run_helpers import SMOKE, SMOKE_BC, make_stage, speed_command_smoke

from curriculum.config import ConfigError, StageConfig, load_config, parse_config, read_yaml
from curriculum.config_compat import MOVED_STAGE_KEYS
from curriculum.runner import Run


def test_stage_masks():
    assert make_stage(kind="masked_acceleration").masked == (False, True, True)
    assert make_stage(kind="masked_acceleration").learn_mask(3) == [True, False, False]
    assert make_stage(kind="full_acceleration").learn_mask(3) == [True, True, True]
    assert make_stage().learn_mask(1) == [True]


def test_td3_bc_needs_its_alpha_and_the_speed_controller_a_full_acceleration_stage(tmp_path):
    bad = tmp_path / "bad.yaml"
    text = SMOKE.read_text()
    assert text.count(SMOKE_BC) == 1
    bad.write_text(text.replace("bc: {alpha: 2.5, ", "bc: {"))
    with pytest.raises(ConfigError, match=r"\(full_acceleration\)\.bc\.alpha: required key"):
        load_config(bad)
    with pytest.raises(ValueError, match="bc.reference: speed_controller .* full_acceleration"):
        make_stage(kind="masked_acceleration", bc={"alpha": 1.0, "reference": "speed_controller"})


def test_relabel_across_other_reward_constants_is_refused(tmp_path):
    # Stored raw terms carry the collecting stage's constants; a relabel changes weights only.
    bad = tmp_path / "bad.yaml"
    text = SMOKE.read_text()
    assert text.count("    task: {stall_penalty: 0}\n") == 1  # the last stage's
    bad.write_text(text.replace("    task: {stall_penalty: 0}\n",
                                "    task: {stall_penalty: 0, optimal_speed: 0.6}\n"))  # fmt: skip
    with pytest.raises(
        ConfigError,
        match=r"relabels transitions stored in stage 'masked_acceleration'.*"
        r"optimal_speed \(0.5 there, 0.6 here\)",
    ):
        load_config(bad)


def test_warm_start_on_the_speed_controller_needs_the_speed_observed(tmp_path):
    text = SMOKE.read_text().replace("  observe_speed: true\n", "  observe_speed: false\n")
    assert text != SMOKE.read_text()
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match="entry.warm_start.target and bc.reference speed_con"):
        load_config(bad)
    text = text.replace("target: speed_controller", "target: stored")
    bad.write_text(text.replace("reference: speed_controller}", "reference: stored}"))
    assert load_config(bad).stages[3].entry.warm_start.target == "stored"
    bad.write_text(SMOKE.read_text().replace("target: speed_controller", "target: pid"))
    with pytest.raises(ConfigError, match="warm_start.target"):
        load_config(bad)


def test_warm_start_only_on_a_stage_that_unmasks(tmp_path):
    bad = tmp_path / "bad.yaml"
    anchor = "    max_steps: 300\n    # Promotes"  # in the sampled_speed stage
    text = SMOKE.read_text().replace(anchor, "    entry: {warm_start: {}}\n" + anchor)
    assert text != SMOKE.read_text()
    bad.write_text(text)
    with pytest.raises(ConfigError, match="warm_start"):
        load_config(bad)
    cleared = SMOKE.read_text().replace("      replay: relabel\n", "      replay: clear\n")
    assert cleared != SMOKE.read_text()
    bad.write_text(cleared)
    with pytest.raises(ConfigError, match="replay: clear empties"):
        load_config(bad)


def test_a_fallback_average_needs_its_horizon_and_the_best_hand_over(tmp_path):
    base = {"name": "s", "kind": "fixed_speed", "max_steps": 1000}
    fallback = {"average_role": "fallback"}
    with pytest.raises(ValueError, match="set actor_average"):
        StageConfig(**base, hand_over={**fallback, "weights": "best"})
    with pytest.raises(ValueError, match="and weights: best"):
        StageConfig(**base, hand_over={**fallback, "actor_average": 100})
    ok = StageConfig(**base, hand_over={**fallback, "actor_average": 100, "weights": "best"})
    assert ok.hand_over.average_role == "fallback"


def test_confirm_episodes_needs_the_best_hand_over():
    with pytest.raises(ValueError, match="confirm_episodes .* set weights: best"):
        make_stage(hand_over={"confirm_episodes": 10})
    confirmed = make_stage(hand_over={"confirm_episodes": 10, "weights": "best"})
    assert confirmed.hand_over.confirm_episodes == 10


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ((", actions: steer}", "}"), None),
        (("bc: {alpha: 2.5, reference: speed_controller, ", "bc: {"), r"bc\.alpha: required"),
        (
            ("{stall_penalty: 0}\n", "{stall_penalty: 0, speed_change_prob: 0.01}\n"),
            "speed_change_prob: 0",
        ),
        (("speed_range: [30, 90]", "speed_range: [90, 30]"), "low < high"),
    ],
)
def test_speed_command_config_is_checked(tmp_path, change, message):
    path = speed_command_smoke(tmp_path)
    text = path.read_text()
    assert change[0] in text
    path.write_text(text.replace(*change))
    if message is None:
        assert load_config(path).stages[3].bc.actions == "learned"
        return
    with pytest.raises(ConfigError, match=message):
        load_config(path)


def test_speed_command_only_on_a_full_acceleration_stage():
    with pytest.raises(ValueError, match="speed_command is how the agent drives"):
        make_stage(kind="masked_acceleration", speed_command={"rate": 3})
    with pytest.raises(ValueError, match=r"bc\.alpha\s+Field required"):
        make_stage(kind="full_acceleration", bc={"actions": "steer"})
    with pytest.raises(ValueError, match="one multiple per action"):
        make_stage(kind="full_acceleration", learner={"exploration_noise_scale": [1, 3]})
    with pytest.raises(ValueError, match="one correlation in \\[0, 1\\) per action"):
        make_stage(kind="full_acceleration", learner={"exploration_noise_correlation": [0, 1, 1]})


def test_a_config_written_before_issue_45_loads_unless_a_removed_option_was_on():
    """Resolved configs from before (run directories, checkpoints) name the removed options
    at their off values: they load as the same config; one set otherwise is refused."""
    data = load_config(SMOKE).model_dump(mode="json")
    old = copy.deepcopy(data)
    old["agent"].update(actor_smoothness=0.0, actor_smoothness_std=0.05)
    old["agent"]["actor_preactivation_margin"] = 0.0
    for stage in old["stages"]:
        stage.update(actor_preactivation_margin=None, rank_by="avg_reward_per_step")
        stage.update(bc_alpha_final=None, constraint=None, demonstration=None)
    old["stages"][-1]["speed_command"] = {"tie_pedals": False}
    data["stages"][-1]["speed_command"] = {}
    assert parse_config(old) == parse_config(data)
    old["stages"][1]["rank_by"] = "avg_cte"
    old["stages"][-1]["speed_command"]["tie_pedals"] = True
    with pytest.raises(ConfigError, match="removed in issue 45") as refused:
        parse_config(old)
    assert "stages[1].rank_by ('avg_cte')" in str(refused.value)
    assert "stages[3].speed_command.tie_pedals (True)" in str(refused.value)


@pytest.mark.parametrize("key", ["exploration_noise_scale", "exploration_noise_correlation"])
def test_per_action_exploration_must_fit_the_agents_actions(tmp_path, key):
    # A steering-only agent (no layout: one action) given values for [steer, gas, brake].
    text = (
        "name: t\nagent: {batch_size: 16, buffer_size: 200, warmup_steps: 20}\n"
        "eval: {every_steps: 100, episodes: 1}\nstages:\n"
        "  - {name: fixed_speed, kind: fixed_speed, max_steps: 100, "
        f"learner: {{{key}: [0, 0.5, 0.5]}}}}\n"
    )
    path = tmp_path / "t.yaml"
    path.write_text(text)
    run = Run(load_config(path), tmp_path / "run")
    run.create()
    with pytest.raises(ValueError, match=f"{key} has 3 values for the agent's 1 actions"):
        run.train()


@pytest.mark.parametrize(
    "eval_task, message",
    [
        ({"sped": 30}, r"eval_task: sped: .*unknown key"),
        ({"speed": -1}, r"eval_task: speed: Input should be greater than 0"),
        ({"speed_mode": "fixed"}, r"eval_task: speed_mode is set by the stage's kind"),
    ],
)
def test_a_bad_eval_task_is_named(eval_task, message):
    data = read_yaml(SMOKE)
    data["stages"][0]["eval_task"] = eval_task
    with pytest.raises(ConfigError, match=message):
        parse_config(data)


def test_a_task_may_not_set_the_speed_mode_its_kind_sets():
    data = read_yaml(SMOKE)
    data["stages"][0]["task"] = {"speed_mode": "fixed"}
    with pytest.raises(ConfigError, match=r"task: speed_mode is set by the stage's kind"):
        parse_config(data)


def test_a_bad_eval_task_is_named_beside_a_bad_task():
    # Both errors at once: eval_task's keys are checked alone while the task is invalid.
    data = read_yaml(SMOKE)
    data["stages"][0]["task"] = {"sped": 30}
    data["stages"][0]["eval_task"] = {"speed_mode": "fixed"}
    with pytest.raises(ConfigError) as error:
        parse_config(data)
    assert "task: sped" in str(error.value)
    assert "eval_task: speed_mode is set by the stage's kind" in str(error.value)


def test_learner_settings_are_in_force_from_the_stage_that_sets_them():
    data = read_yaml(SMOKE)
    data["agent"].update(lr_final_fraction=0.5, actor_preactivation=0.01)
    data["stages"][1]["learner"] = {"tau": 0.004, "exploration_noise_scale": [1, 2, 2]}
    data["stages"][3]["learner"] = {"reward_offset": 20, "tau": 0.002, "lr_final_fraction": 1}
    config = parse_config(data)
    first, second, masked, last = (config.learner_settings(i) for i in range(4))
    # The agent's own, but for exploration noise and tau: those are its schedule's.
    assert (first.lr_final_fraction, first.actor_preactivation, first.n_step) == (0.5, 0.01, 1)
    assert (first.exploration_noise, first.tau, first.exploration_noise_scale) == (None,) * 3
    assert (second.tau, second.exploration_noise_scale, second.n_step) == (0.004, (1, 2, 2), 1)
    assert (masked.tau, masked.exploration_noise_scale, masked.n_step) == (0.004, (1, 2, 2), 3)
    assert (last.tau, last.n_step, last.reward_offset, last.lr_final_fraction) == (0.002, 3, 20, 1)
    assert last.exploration_noise is None and last.actor_preactivation == 0.01


def test_a_config_written_before_the_stage_blocks_loads_and_a_hand_written_one_is_told_where():
    """A resolved config from before the blocks (a run directory's config.yaml) names every
    flat key: it loads as the same config. A hand-written flat key is refused with its place
    now."""
    new = load_config(SMOKE)
    old = new.model_dump(mode="json")
    for stage in old["stages"]:
        bc = stage.pop("bc") or {"alpha": None, "reference": "stored", "actions": "learned"}
        blocks = {block: stage.pop(block) for block in ("entry", "hand_over", "learner")}
        stage["hand_over"] = blocks["hand_over"].pop("weights")
        blocks["bc"] = bc
        for old_key, place in MOVED_STAGE_KEYS.items():
            block, key = place.split(".")
            stage[old_key] = blocks[block][key]
    assert parse_config(old) == new
    data = read_yaml(SMOKE)
    data["stages"][3].update(bc_alpha=2.5, hand_over="best")
    with pytest.raises(ConfigError) as error:
        parse_config(data)
    assert "stages[3](full_acceleration).bc_alpha: unknown key; it is bc.alpha now" in str(
        error.value
    )
    assert "write hand_over: {weights: best}" in str(error.value)
