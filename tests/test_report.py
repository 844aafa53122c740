"""`curriculum report`: grouping, rliable's intervals, steps to threshold, markdown and PNGs."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from rliable import library, metrics
from torch.utils.tensorboard import SummaryWriter

from curriculum.cli import main
from curriculum.config import dump_config, parse_config
from curriculum.evaluate import TEST_SEED
from curriculum.experiments import report as rep
from curriculum.experiments.report import (
    learning_curves,
    median_band,
    steps_to_threshold,
    write_report,
)
from curriculum.experiments.run_groups import ReportError, collect_runs, eval_log
from curriculum.runner import Run

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
REPS = 500  # fast; the same number goes to rliable in the comparisons


@pytest.fixture(scope="session")
def tiny_config(smoke):
    """``tiny_config(name, seed, stage=0)``: configs/smoke.yaml cut to one of its stages (the
    fixed-speed one by default, 2: the masked gas/brake one), 300 steps of 100-step episodes."""

    def cut(name: str, seed: int, stage: int = 0):
        data = smoke.data(slice(stage, stage + 1), max_steps=300, max_episode_steps=100)
        data["eval"] = {"every_steps": 150, "episodes": 2}
        data["agent"].update(warmup_steps=150, min_gradient_steps=20)
        return parse_config({**data, "name": name, "seed": seed})

    return cut


@pytest.fixture(scope="module")
def trained(tmp_path_factory, tiny_config) -> Path:
    """Two real runs (seeds 0 and 1), a second or two each, without final_test.json."""
    runs = tmp_path_factory.mktemp("trained")
    for seed in (0, 1):
        run = Run(tiny_config("tiny", seed), runs / f"tiny_seed{seed}")
        run.create()
        assert run.train() == "finished"
    return runs


@pytest.fixture(scope="session")
def fabricate(tiny_config):
    """``fabricate(run_dir, name, seed, final, scalars, ...)``: a run directory as the
    run-directory contract has it, with real TensorBoard events and a final_test.json on two
    test tracks (no checkpoints: nothing to re-evaluate)."""

    def make(
        run_dir: Path,
        name: str,
        seed: int,
        final: dict,
        scalars: dict[str, dict[int, float]],
        status: str = "finished",
        env_steps: int = 900,
        algo: str | None = None,
        stage: int = 0,
    ) -> Path:
        run_dir.mkdir(parents=True)
        (run_dir / "config.yaml").write_text(dump_config(tiny_config(name, seed, stage)))
        state = {"status": status, "run": name, "env_steps": env_steps, "last_eval": None}
        (run_dir / "state.json").write_text(json.dumps(state))
        writer = SummaryWriter(str(run_dir / "tb"))
        for metric, series in scalars.items():
            for step, value in series.items():
                writer.add_scalar(f"eval/{metric}", value, step)
        writer.close()
        base = {"avg_cte": 1.0, "cte_variance": 0.1, "avg_reward_per_step": 9.9}
        base |= {"off_road_episodes": 0, "lap_completion_rate": 0.5, "mean_lap_time_s": None}
        seeds = [TEST_SEED, TEST_SEED + 1]
        (run_dir / "final_test.json").write_text(json.dumps({**base, **final, "seeds": seeds}))
        if algo:
            (run_dir / "peer.json").write_text(json.dumps({"algo": algo, "settings": {}}))
        return run_dir

    return make


CTES = [0.10, 0.30, 0.20, 0.90, 0.15]  # final avg CTE of seeds 0..4


def curve(seed: int) -> dict[str, dict[int, float]]:
    """Evaluations every 300 steps; seed 0 reaches the threshold at 600 (not at 300, where a
    car left the road), seed 1 never does."""
    steps = [300, 600, 900]
    reward = {0: [9.85, 9.9, 9.95], 1: [9.5, 9.7, 9.79]}.get(seed, [9.0, 9.81, 9.9])
    off = {0: [1, 0, 0]}.get(seed, [0, 0, 0])
    return {
        "avg_reward_per_step": dict(zip(steps, reward, strict=True)),
        "off_road_episodes": dict(zip(steps, off, strict=True)),
        "avg_cte": {s: 2.0 - s / 1000 + seed / 10 for s in steps},
    }


@pytest.fixture(scope="module")
def fabricated(tmp_path_factory, fabricate) -> Path:
    """runs/fab_seed0..4 (config 'fab'), a peer run and an unfinished run beside them."""
    runs = tmp_path_factory.mktemp("fabricated") / "runs"
    for seed, cte in enumerate(CTES):
        fabricate(runs / f"fab_seed{seed}", "fab", seed, {"avg_cte": cte}, curve(seed))
    fabricate(runs / "peer", "fab", 0, {"avg_cte": 0.5}, curve(0), algo="sac")
    fabricate(runs / "broken", "fab", 7, {}, curve(0), status="running")
    return runs


def test_report_writes_markdown_and_pngs(trained, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    argv = ["report", str(trained), "--out", str(out), "--reps", str(REPS)]
    assert main(argv) == 0
    text = (out / "report.md").read_text()
    for png in ("avg_cte.png", "avg_reward_per_step.png"):
        data = (out / png).read_bytes()
        assert data.startswith(PNG) and len(data) > 5000
        assert f"]({png})" in text  # embedded by a relative link
    # The final tests were evaluated and written, on the test tracks.
    for seed in (0, 1):
        final = json.loads((trained / f"tiny_seed{seed}" / "final_test.json").read_text())
        assert final["seeds"] == [TEST_SEED, TEST_SEED + 1]
        assert f"{seed}: {final['avg_cte']:.3f}" in text
    row = "| tiny | TD3 (`curriculum run`) | fixed_speed (300 steps) | 0, 1 | "
    assert row + "1000001000..1000001001 (2) |" in text
    assert "pid controller (fixed_speed)" in text
    assert f"--reps {REPS}" in text and "CPUs" in text
    printed = capsys.readouterr().out
    assert "### average CTE (world units)" in printed and "| tiny | 2 |" in printed

    # A second report reuses the cached controller rows: driving one now would fail.
    def refuse(*args, **kwargs):
        raise AssertionError("the controller was driven again")

    monkeypatch.setattr("curriculum.evaluate.EvalTarget.open", refuse)
    write_report([trained], out, reps=REPS)
    assert "pid controller (fixed_speed)" in (out / "report.md").read_text()
    # ... also where another config on the same task drove it (its name on the file).
    for cached in (out / "controllers").glob("tiny.*.json"):
        cached.rename(cached.with_name("other" + cached.name.removeprefix("tiny")))
    write_report([trained], out, reps=REPS)
    assert not list((out / "controllers").glob("tiny.*.json"))
    # ... unless the controller was tuned again since.
    from agents import classical

    retuned = {**classical.TUNED_GAINS["fixed"], "k_cte": 9.0}
    monkeypatch.setitem(classical.TUNED_GAINS, "fixed", retuned)
    with pytest.raises(AssertionError, match="driven again"):
        write_report([trained], out, reps=REPS)


def test_iqm_and_interval_equal_rliables(fabricated, tmp_path):
    path = write_report([fabricated], tmp_path, metrics=["avg_cte"], reps=REPS)
    text = path.read_text()
    scores = np.array(CTES).reshape(-1, 1)
    # rliable 1.2 resamples with NumPy's global RNG whatever random_state says: seed both.
    np.random.seed(rep.BOOTSTRAP_SEED)  # noqa: NPY002
    point, interval = library.get_interval_estimates(
        {"fab": scores},
        lambda s: np.array([metrics.aggregate_iqm(s)]),
        reps=REPS,
        random_state=np.random.RandomState(rep.BOOTSTRAP_SEED),
    )
    iqm, (low, high) = point["fab"][0], interval["fab"][:, 0]
    assert low < iqm < high  # a real interval, not a degenerate one
    assert iqm == pytest.approx(np.mean(sorted(CTES)[1:4]))  # trims one seed off each end
    # The same interval computed here without rliable: REPS resamples of the 5 seeds with
    # replacement, drawn from RandomState(BOOTSTRAP_SEED), each one's IQM (the middle 3 of
    # 5), and their 2.5th and 97.5th percentiles.
    draws = np.random.RandomState(rep.BOOTSTRAP_SEED).randint(0, len(CTES), (REPS, len(CTES)))
    resampled_iqms = np.sort(np.array(CTES)[draws], axis=1)[:, 1:4].mean(axis=1)
    own_low, own_high = np.percentile(resampled_iqms, [2.5, 97.5])
    assert (low, high) == pytest.approx((own_low, own_high), rel=1e-12)
    row = f"| fab | 5 | {iqm:.3f} [{low:.3f}, {high:.3f}] | 0.200 | 0: 0.100, 1: 0.300,"
    assert row in text
    # Reproducible, whatever drew from the global RNG before, which it leaves as it was.
    np.random.seed(1)  # noqa: NPY002
    before = np.random.get_state()[1].copy()  # noqa: NPY002
    assert rep.iqm_interval(CTES, REPS) == (iqm, low, high)
    assert np.array_equal(np.random.get_state()[1], before)  # noqa: NPY002
    assert rep.iqm_interval(CTES, REPS, seed=1) != (iqm, low, high)


def test_steps_to_threshold_logic():
    scalars = curve(0)
    assert steps_to_threshold(scalars, budget=900) == (600, True)
    assert steps_to_threshold(curve(1), budget=900) == (900, False)
    assert steps_to_threshold(curve(2), budget=900) == (600, True)
    assert steps_to_threshold({}, budget=1234) == (1234, False)
    # A missing off-road count does not pass as "none off road".
    only_reward = {"avg_reward_per_step": {100: 9.9}}
    assert steps_to_threshold(only_reward, budget=500) == (500, False)


def test_steps_to_threshold_in_the_table(fabricated, tmp_path):
    assert eval_log(fabricated / "fab_seed1" / "tb")["avg_reward_per_step"] == pytest.approx(
        {300: 9.5, 600: 9.7, 900: 9.79}
    )
    text = write_report([fabricated], tmp_path, metrics=["avg_cte"], reps=REPS).read_text()
    row = next(line for line in text.splitlines() if line.startswith("| fab | 5 | 4 of 5 |"))
    # Seed 1 never reached it: its budget (900 env steps trained), a lower bound.
    assert "0: 600, 1: >=900, 2: 600, 3: 600, 4: 600" in row
    steps = [600, 900, 600, 600, 600]
    iqm, low, high = rep.iqm_interval(steps, REPS)
    assert f">={iqm:,.0f} [{low:,.0f}, {high:,.0f}] | 600 |" in row


def test_grouping_by_config_name_and_peer(fabricated):
    skipped: list[str] = []
    groups = collect_runs([fabricated], skipped)
    assert list(groups) == ["fab", "fab-sac"]
    assert [r.seed for r in groups["fab"]] == [0, 1, 2, 3, 4]
    assert groups["fab-sac"][0].algo == "sac"
    assert len(skipped) == 1 and "broken" in skipped[0] and "running" in skipped[0]
    # A run directory given directly, twice, counts once.
    one = collect_runs([fabricated / "fab_seed3", fabricated / "fab_seed3"])
    assert {k: [r.seed for r in v] for k, v in one.items()} == {"fab": [3]}


def test_label_equals_path_names_a_group(fabricated, tmp_path):
    # Runs of one config (one name) under two directories, each given a label.
    groups = collect_runs([f"x={fabricated / 'fab_seed0'}", f"y={fabricated / 'fab_seed1'}"])
    assert {k: [r.seed for r in v] for k, v in groups.items()} == {"x": [0], "y": [1]}
    # Over a directory of runs the label takes every run in it; a peer's keeps its algo.
    assert list(collect_runs([f"all={fabricated}"])) == ["all", "all-sac"]
    # A directory whose own name holds "=" is a path, not a label.
    odd = tmp_path / "a=b"
    odd.symlink_to(fabricated / "fab_seed2")
    assert list(collect_runs([odd])) == ["fab"]
    with pytest.raises(ReportError, match="nowhere: no such directory"):
        collect_runs([f"x={tmp_path / 'nowhere'}"])


def test_grouping_by_sweep_labels(tmp_path, fabricate):
    sweep = tmp_path / "sweep"
    tasks = []
    for i, (label, seed) in enumerate([("a", 0), ("a", 1), ("b", 0)]):
        fabricate(sweep / "runs" / f"t{i}", "fab", seed, {"avg_cte": 0.1 * (i + 1)}, curve(0))
        tasks.append({"label": label, "algo": "td3", "seed": seed, "overrides": {}})
        tasks[-1]["run_dir"] = f"runs/t{i}"
    tasks.append({"label": "b", "algo": "td3", "seed": 1, "overrides": {}, "run_dir": "runs/t9"})
    (sweep / "sweep.json").write_text(json.dumps({"config": "x.yaml", "tasks": tasks}))
    skipped: list[str] = []
    groups = collect_runs([sweep], skipped)
    assert {k: [r.seed for r in v] for k, v in groups.items()} == {"a": [0, 1], "b": [0]}
    assert skipped == [f"{sweep / 'runs' / 't9'}: not started (no config.yaml)"]
    text = write_report([sweep], tmp_path / "out", metrics=["avg_cte"], reps=REPS).read_text()
    assert "| a | 2 |" in text and "| b | 1 |" in text and "runs/t9: not started" in text


def test_learning_curve_band(fabricated, tmp_path):
    curves = np.array([[1.0, 2.0, 3.0], [2.0, 3.0, 5.0], [4.0, 3.5, 4.0]])
    median, low, high = median_band(curves, REPS)
    assert median == pytest.approx([2.0, 3.0, 4.0])
    assert np.all(low <= median) and np.all(median <= high) and np.any(low < high)
    groups = collect_runs([fabricated])
    png = learning_curves(groups, "avg_cte", tmp_path / "cte.png", reps=REPS)
    assert png.read_bytes().startswith(PNG)
    assert learning_curves(groups, "mean_lap_time_s", tmp_path / "lap.png", reps=REPS) is None


def test_clear_errors(tmp_path, fabricated, capsys, fabricate):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ReportError, match="not a run directory"):
        collect_runs([empty])
    assert main(["report", str(empty), "--out", str(tmp_path / "o")]) == 2
    assert "not a run directory" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert "no such directory" in capsys.readouterr().err
    assert main(["report", str(fabricated), "--metric", "speed", "--out", str(tmp_path)]) == 2
    assert "unknown metric ['speed']" in capsys.readouterr().err
    only_running = tmp_path / "running"
    fabricate(only_running / "r", "fab", 0, {}, curve(0), status="running")
    with pytest.raises(ReportError, match="no finished run"):
        collect_runs([only_running])


def test_final_test_reused_only_while_fresh(trained):
    run = collect_runs([trained / "tiny_seed0"])["tiny"][0]
    path = trained / "tiny_seed0" / "final_test.json"
    real = run.final_test()  # evaluates (or reads what the first test wrote)
    path.write_text(json.dumps({**real, "avg_cte": 99.0}))
    assert collect_runs([trained / "tiny_seed0"])["tiny"][0].final_test()["avg_cte"] == 99.0
    checkpoint = trained / "tiny_seed0" / "checkpoints" / "latest.pt"
    old = checkpoint.stat().st_mtime - 60
    os.utime(path, (old, old))  # older than a checkpoint: stale, evaluated again
    again = collect_runs([trained / "tiny_seed0"])["tiny"][0].final_test()
    assert again["avg_cte"] == pytest.approx(real["avg_cte"])
    assert json.loads(path.read_text())["avg_cte"] == pytest.approx(real["avg_cte"])


def test_acceleration_groups_get_lap_times_and_anchors(tmp_path, fabricate):
    runs = tmp_path / "runs"
    laps = [28.5, 29.1, None]  # seed 2 completed one lap of two
    for seed, lap in enumerate(laps):
        final = {"mean_lap_time_s": lap, "avg_cte": 0.3 + seed / 10, "episodes": 2}
        final["lap_completion_rate"] = 0.5 if lap is None else 1.0
        fabricate(runs / f"acc{seed}", "acc", seed, final, curve(seed), stage=2)
    fabricate(runs / "steer", "steer", 0, {"mean_lap_time_s": 40.0}, curve(0))
    text = write_report([runs], tmp_path / "out", metrics=["avg_cte"], reps=REPS).read_text()
    lap_table = text.split("### mean lap time (s)")[1].split("\n#")[0]
    # A seed did not finish: no IQM or median over the two that did (issue 46, case 15).
    assert "| acc | 3 | DNF (1 of 3 seeds) | DNF (1 of 3 seeds) |" in lap_table
    assert "2: DNF (1/2)" in lap_table and "steer" not in lap_table  # steering: no lap table
    for anchor in ("constant_speed", "curvature_planner", "near_limit"):
        assert f"| {anchor} controller (masked_acceleration) |" in lap_table
    cte_table = text.split("### average CTE")[1].split("###")[0]
    assert "| pid controller (fixed_speed) |" in cte_table
    assert "| constant_speed controller (masked_acceleration) |" in cte_table


def test_lap_time_gain_over_the_last_stages_entry(tmp_path, fabricate):
    runs = tmp_path / "runs"
    finals, entries = [27.0, 28.5, 30.0], [30.0, 30.0, None]  # seed 2's entry lapped nothing
    for seed, (final, entry) in enumerate(zip(finals, entries, strict=True)):
        lapped = {"mean_lap_time_s": final, "lap_completion_rate": 1.0}
        run = fabricate(runs / f"acc{seed}", "acc", seed, lapped, curve(0), stage=2)
        run = run.resolve()
        stage = yaml.safe_load((run / "config.yaml").read_text())["stages"][-1]["name"]
        (run / "checkpoints").mkdir()
        kept = run / "checkpoints" / f"{stage}.entry.pt"
        kept.write_bytes(b"entry weights")
        old = (run / "final_test.json").stat().st_mtime - 60
        os.utime(kept, (old, old))  # older than both JSONs: neither is evaluated again
        seeds = json.loads((run / "final_test.json").read_text())["seeds"]
        (run / "entry_test.json").write_text(json.dumps({"mean_lap_time_s": entry, "seeds": seeds}))
    text = write_report([runs], tmp_path / "out", metrics=["avg_cte"], reps=REPS).read_text()
    table = text.split("### lap-time gain over the last stage's entry")[1].split("###")[0]
    # Seed 2's entry did not finish: no gain for it, so none for the group either.
    assert "| acc | 3 | DNF (1 of 3 seeds) | DNF (1 of 3 seeds) |" in table
    assert "0: +10.0%, 1: +5.0%, 2: entry DNF" in table
    assert "both on the same test tracks" in table


def test_a_report_on_another_test_set(tmp_path, capsys, fabricate):
    # --test-seed: the final (and entry) tests are read from final_test_<seed>.json, and the
    # default set's final_test.json is left as it was.
    runs = tmp_path / "runs"
    other = 1_000_005_000
    for seed, cte in enumerate((0.2, 0.4)):
        run = fabricate(runs / f"fab{seed}", "fab", seed, {"avg_cte": 9.0}, curve(seed))
        saved = json.loads((run / "final_test.json").read_text())
        moved = {**saved, "avg_cte": cte, "seeds": [other, other + 1]}
        (run / f"final_test_{other}.json").write_text(json.dumps(moved))
    out = tmp_path / "out"
    argv = ["report", str(runs), "--out", str(out), "--reps", str(REPS)]
    assert main([*argv, "--test-seed", str(other)]) == 0
    text = (out / "report.md").read_text()
    assert f"{other}..{other + 1} (2)" in text and f"--test-seed {other}" in text
    cte_table = text.split("### average CTE")[1].split("###")[0]
    assert "0: 0.200, 1: 0.400" in cte_table
    assert json.loads((runs / "fab0" / "final_test.json").read_text())["avg_cte"] == 9.0
    assert main([*argv, "--test-seed", "1000000005"]) == 2  # an evaluation track
    assert "below 1000001000" in capsys.readouterr().err


def test_the_report_says_what_each_run_cost_and_how_each_stage_ended(trained, tmp_path):
    text = write_report([trained], tmp_path / "out", reps=REPS).read_text()
    assert "### largest CTE (world units (off road beyond 7))" in text
    states = [json.loads((trained / f"tiny_seed{s}" / "state.json").read_text()) for s in (0, 1)]
    steps = ", ".join(f"{s}: {state['env_steps']:,}" for s, state in enumerate(states))
    minutes = ", ".join(f"{s}: {state['elapsed_s'] / 60:.1f}" for s, state in enumerate(states))
    assert "### env steps (the whole run)" in text and f"| {steps} |" in text
    assert "### wall time (minutes, the whole run on its machine)" in text
    assert f"| {minutes} |" in text
    ends = []
    for s, state in enumerate(states):
        (done,) = state["completed_stages"]
        how = "c" if done["reason"].startswith("all criteria held") else "b"
        ends.append((how, f"{s}: {how} {done['stage_steps']:,}"))
    met = sum(how == "c" for how, _ in ends)
    row = f"| tiny | fixed_speed | {met} of 2 | {', '.join(cell for _, cell in ends)} |"
    assert row in text


def test_the_report_holds_each_seed_to_its_last_stages_criteria_and_the_fastest_row(
    tmp_path, fabricate, monkeypatch
):
    runs = tmp_path / "runs"
    for seed, (lap, cte) in enumerate([(28.0, 0.3), (30.0, 0.5), (33.0, 0.2)]):
        final = {"mean_lap_time_s": lap, "avg_cte": cte, "lap_completion_rate": 1.0}
        run = fabricate(
            runs / f"acc{seed}", "acc", seed, {**final, "episodes": 2}, curve(0), stage=2
        )
        config = yaml.safe_load((run / "config.yaml").read_text())
        config["stages"][-1]["criteria"] = [
            {"metric": "avg_cte", "op": "<=", "value": 0.45},
            {"metric": "max_cte", "op": "<=", "value": 5},  # not in the test's JSON: left out
        ]
        (run / "config.yaml").write_text(yaml.safe_dump(config))
    # Classical rows that lap (the tiny stage's 100-step episodes complete none); one did not.
    laps = {"near_limit": 25.0, "curvature_planner": 24.0, "constant_speed": None}
    rows = {f"{n} controller (x)": {"mean_lap_time_s": v} for n, v in laps.items()}
    monkeypatch.setattr(rep, "controller_rows", lambda groups, out, seeds: {"acc": rows})
    text = write_report([runs], tmp_path / "out", metrics=["avg_cte"], reps=REPS).read_text()
    section = text.split("## Against the last stage's criteria")[1].split("## What")[0]
    assert "| acc | avg_cte <= 0.45; max_cte <= 5 | 2 of 3 | 1: avg_cte=0.5 not <= 0.45 |" in (
        section
    )
    # Against the fastest row that lapped: 30 / 24 - 1; the slowest seed 33 / 30 - 1.
    row = "| acc | 30.00 | 24.00 (curvature_planner controller (x)) | +25.0% | +10.0% (seed 2) |"
    assert row in section
