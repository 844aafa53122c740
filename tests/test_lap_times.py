"""A lap time is reported only where every lap was completed, else DNF with the count, and a
lap-time gain compares like tracks with like (issue 46, case 15)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from torch.utils.tensorboard import SummaryWriter

from curriculum.cli import main
from curriculum.cli.display import print_table
from curriculum.config import dump_config, parse_config
from curriculum.evaluate import TEST_SEED
from curriculum.experiments import report as rep
from tasks.metrics import EpisodeRecord, compute_metrics, lap_time_metrics

REPS = 200


def record(steps: int, lap: bool, seed: int = 0) -> EpisodeRecord:
    return EpisodeRecord(
        seed=seed,
        cte=np.zeros(steps),
        reward=np.ones(steps),
        speed=np.full(steps, 2.0),
        off_road=not lap,
        lap_complete=lap,
        num_tiles=10,
        tiles_visited=10 if lap else 3,
    )


def test_a_lap_time_needs_every_lap_completed():
    # The fast lap alone would read 2.0 s; the track it failed is not a faster one.
    m = compute_metrics([record(100, True), record(50, False)])
    assert (m["laps_completed"], m["episodes"]) == (1, 2)
    for key in ("mean_lap_time_s", "median_lap_time_s", "min_lap_time_s", "max_lap_time_s"):
        assert m[key] is None
    assert m["per_episode"][0]["lap_time_s"] == pytest.approx(2.0)  # each lap still recorded
    m = compute_metrics([record(100, True), record(150, True)])
    assert m["laps_completed"] == 2 and m["mean_lap_time_s"] == pytest.approx(2.5)
    # The same rule from the per-episode rows a JSON keeps (caches written before it).
    rows = compute_metrics([record(100, True), record(50, False)])["per_episode"]
    assert lap_time_metrics(rows)["mean_lap_time_s"] is None


def test_the_metrics_table_says_dnf_with_the_count(capsys):
    print_table(compute_metrics([record(100, True), record(50, False)]), "full_acceleration", "t")
    out = capsys.readouterr().out
    assert "Mean lap time (s)" in out and "DNF (1/2)" in out


def test_the_report_prints_dnf_per_seed_and_no_lap_time_over_the_finishers(
    tmp_path, smoke, monkeypatch
):
    monkeypatch.setattr(rep, "controller_rows", lambda groups, out, seeds: {g: {} for g in groups})
    data = smoke.data(slice(3, 4))
    runs = tmp_path / "runs"
    laps = {0: [(100, True), (110, True)], 1: [(100, True), (40, False)], 2: [(90, True)] * 2}
    for seed, episodes in laps.items():
        run_dir = runs / f"r{seed}"
        run_dir.mkdir(parents=True)
        config = parse_config({**data, "name": "laps", "seed": seed})
        (run_dir / "config.yaml").write_text(dump_config(config))
        (run_dir / "state.json").write_text(json.dumps({"status": "finished", "env_steps": 300}))
        writer = SummaryWriter(str(run_dir / "tb"))
        writer.add_scalar("eval/avg_cte", 0.3, 300)
        writer.close()
        m = compute_metrics([record(n, lap, TEST_SEED + k) for k, (n, lap) in enumerate(episodes)])
        if seed == 1:  # a final test cached before the rule: its lap time over one lap
            m["mean_lap_time_s"] = 2.0
            del m["laps_completed"]
        m["seeds"] = [TEST_SEED, TEST_SEED + 1]
        (run_dir / "final_test.json").write_text(json.dumps(m))
    out = tmp_path / "out"
    assert main(["report", str(runs), "--out", str(out), "--reps", str(REPS)]) == 0
    table = (out / "report.md").read_text().split("### mean lap time")[1].split("###")[0]
    assert "1: DNF (1/2)" in table and "0: 2.10" in table and "2: 1.80" in table
    assert "every lap" in table  # the table says what a lap time is
    row = next(line for line in table.splitlines() if line.startswith("| laps"))
    assert "DNF (1 of 3 seeds)" in row  # no IQM or median over the two that finished


def test_the_stage_gain_compares_the_entry_and_end_on_the_same_tracks():
    from curriculum.runner import lap_time_gain

    entry = compute_metrics([record(100, True, 1), record(100, True, 2)])
    entry.pop("per_episode")  # the scheduler's history keeps no episodes
    # The end was confirmed on two more tracks, slower ones: over all four it reads slower.
    end = compute_metrics([record(80, True, s) for s in (1, 2)] + [record(200, True, 3)] * 2)
    end["evaluation_tracks"] = compute_metrics([record(80, True, s) for s in (1, 2)])
    end["evaluation_tracks"].pop("per_episode")
    entry_row, end_row, gain = lap_time_gain(entry, end)
    assert gain == pytest.approx(0.2) and end_row["episodes"] == entry_row["episodes"] == 2
