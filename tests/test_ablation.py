"""`curriculum sweep --ablate`: each kind of variant runs on the smoke config, its run directory
and sweep.json say which stages it ran, the report names it; impossible variants are refused.

The tasks run through curriculum.experiments.sweep_task.run_task, as a Ray worker runs them,
without Ray; the smoke config's stages cut to 300 steps each, evaluated once per stage.
"""

import json
from pathlib import Path

import pytest
import yaml

from curriculum.cli import main
from curriculum.config import ConfigError, load_config
from curriculum.experiments import ablation, sweep_plan, sweep_task
from curriculum.experiments.report import write_report

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
SETS = ["stages.0.max_steps=300", "eval.plot=false"]
SUFFIX = "-stages.0.max_steps=300-eval.plot=false"
VARIANTS = {  # --ablate: (label, the stages it runs with their budgets)
    "drop:sampled_speed": (
        "smoke-drop.sampled_speed",
        [("fixed_speed", 300), ("masked_acceleration", 300), ("full_acceleration", 300)],
    ),
    "last-alone": ("smoke-last-alone", [("full_acceleration", 1200)]),
    "scale:fixed_speed=0.5": (
        "smoke-scale.fixed_speed.x0.5",
        [
            ("fixed_speed", 150),
            ("sampled_speed", 300),
            ("masked_acceleration", 300),
            ("full_acceleration", 300),
        ],
    ),
}


def _label(name: str) -> str:
    """A variant's sweep label: the config's name, the --set values, then the ablation."""
    return "smoke" + SUFFIX + name.removeprefix("smoke")


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """Every variant of VARIANTS trained (the config itself planned, not trained) and a
    report over the sweep directory."""
    root = tmp_path_factory.mktemp("ablate")
    tasks = sweep_plan.plan_sweep(SMOKE, [0], SETS, sweep_dir=root, ablations=list(VARIANTS))
    sweep_plan.write_manifest(tasks)
    results = {t.ablation: sweep_task.run_task(t) for t in tasks if t.ablation}
    report = write_report([root], out=root / "report", metrics=["avg_cte"], reps=200)
    return root, tasks, results, report.read_text()


def test_the_plan_keeps_the_config_itself_beside_each_variant(swept):
    _, tasks, _, _ = swept
    assert [t.label for t in tasks] == ["smoke" + SUFFIX] + [
        _label(label) for label, _ in VARIANTS.values()
    ]
    assert [t.ablation for t in tasks] == [None, *VARIANTS]


@pytest.mark.parametrize("given", list(VARIANTS))
def test_each_variant_runs_and_its_run_directory_says_which_stages(swept, given):
    root, tasks, results, _ = swept
    label, stages = VARIANTS[given]
    result = results[given]
    assert result.status == "finished", result.error
    run_dir = Path(result.run_dir)
    saved = load_config(run_dir / "config.yaml")
    assert saved.name == label
    assert [(s.name, s.max_steps) for s in saved.stages] == stages
    state = json.loads((run_dir / "state.json").read_text())
    assert [c["stage"] for c in state["completed_stages"]] == [name for name, _ in stages]
    entry = next(
        e for e in json.loads((root / "sweep.json").read_text())["tasks"] if e["ablation"] == given
    )
    assert entry["label"] == _label(label) and entry["stages"] == [n for n, _ in stages]


@pytest.mark.parametrize("given", list(VARIANTS))
def test_the_report_names_each_variant_and_its_stages(swept, given):
    text = swept[3]
    label, stages = VARIANTS[given]
    row = next(line for line in text.splitlines() if line.startswith(f"| {_label(label)} |"))
    assert ", ".join(f"{name} ({steps:,} steps)" for name, steps in stages) in row
    # and in the metric tables
    assert sum(line.startswith(f"| {_label(label)} |") for line in text.splitlines()) > 1
    # and how each of its stages ended
    for name, _ in stages:
        assert any(line.startswith(f"| {_label(label)} | {name} | ") for line in text.splitlines())


def test_variants_keep_the_learner_settings_of_the_whole_curriculum(smoke):
    base = smoke.config()
    (drop,) = [
        t.config
        for t in sweep_plan.plan_sweep(SMOKE, [0], ablations=["drop:fixed_speed"])
        if t.ablation
    ]
    assert drop.learner_settings(2) == base.learner_settings(3)  # masked_acceleration's n_step
    alone = ablation.ablate(smoke.data(), ablation.parse_ablation("last-alone"))
    (stage,) = alone["stages"]
    assert stage["learner"]["n_step"] == 3 and stage["max_steps"] == 1500
    assert "warm_start" not in stage["entry"] and stage["entry"]["replay"] == "keep"


def test_a_variant_whose_entry_needs_the_dropped_stage_is_refused(smoke, tmp_path):
    # full_acceleration relabels the buffer, which the masked stage cleared of sampled_speed's
    # rows (and fixed_speed's), stored under other reward constants.
    with pytest.raises(ConfigError) as e:
        sweep_plan.plan_sweep(SMOKE, [0], ablations=["drop:masked_acceleration"])
    message = str(e.value)
    assert "\n" not in message and "--ablate drop:masked_acceleration" in message
    assert "relabels transitions stored in stage 'fixed_speed'" in message
    assert message.endswith("dropped here, emptied the buffer on its entry: entry.replay: clear)")
    # A warm start with nothing stored before it.
    path = smoke.write(tmp_path / "two.yaml", slice(2, 4))
    with pytest.raises(ConfigError, match="would start the run, but its entry.warm_start"):
        sweep_plan.plan_sweep(path, [0], ablations=["drop:masked_acceleration"])


def test_a_warm_start_on_forced_speed_rows_alone_is_refused(smoke, tmp_path):
    data = smoke.data()
    full = data["stages"][3]
    full["entry"]["warm_start"]["target"] = "stored"
    full["entry"]["replay"] = "keep"
    data["stages"][2]["entry"]["replay"] = "keep"  # the steering stages' rows stay
    path = tmp_path / "kept.yaml"
    path.write_text(yaml.safe_dump(data))
    sweep_plan.plan_sweep(path, [0])  # the config itself runs
    with pytest.raises(ConfigError, match="only forced-speed rows"):
        sweep_plan.plan_sweep(path, [0], ablations=["drop:masked_acceleration"])


@pytest.mark.parametrize(
    ("given", "says"),
    [
        ("cut:fixed_speed", "expected drop:STAGE, last-alone or scale:STAGE=FACTOR"),
        ("drop:fixed_speed=2", "drop takes no value"),
        ("scale:fixed_speed", "scale needs a positive factor"),
        ("scale:fixed_speed=-1", "scale needs a positive factor"),
        ("scale:fixed_speed=x", "scale needs a positive factor"),
        ("drop:nothing", "no stage 'nothing'; the stages are fixed_speed, sampled_speed"),
    ],
)
def test_ablate_errors_are_one_line(capsys, given, says):
    assert main(["sweep", str(SMOKE), "--seeds", "0", "--ablate", given]) == 2
    err = capsys.readouterr().err.strip()
    assert says in " ".join(err.split()) and len(err.splitlines()) == 1, err


def test_a_one_stage_run_has_nothing_to_ablate(smoke, tmp_path):
    path = smoke.write(tmp_path / "one.yaml", 1)
    for given, says in (("last-alone", "one stage"), ("drop:fixed_speed", "only stage")):
        with pytest.raises(ConfigError, match=says):
            sweep_plan.plan_sweep(path, [0], ablations=[given])


def test_an_ablation_given_twice_is_refused():
    with pytest.raises(sweep_plan.SweepError, match="given twice"):
        sweep_plan.plan_sweep(SMOKE, [0], ablations=["last-alone", "last-alone"])
