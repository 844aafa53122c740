"""`curriculum report` tolerates one bad run, refuses an unwritable --out before any work, and
reads no better than the runs: no interval over fewer than 3 seeds, stopped runs marked
(issue 46, cases 11, 14 and 17)."""

import json
from pathlib import Path

import pytest
from torch.utils.tensorboard import SummaryWriter

from curriculum.cli import main
from curriculum.config import dump_config, parse_config
from curriculum.evaluate import TEST_SEED
from curriculum.experiments import report as rep

REPS = 200


@pytest.fixture
def make_run(smoke):
    """``make_run(run_dir, name, seed, avg_cte, status="finished", stopped_in=None)``: a run
    directory with a config, state.json, one evaluation in TensorBoard and a final_test.json
    on two test tracks (nothing to evaluate)."""

    def make(run_dir: Path, name: str, seed: int, avg_cte: float, status="finished", **state):
        data = smoke.data(slice(0, 1), max_steps=300, max_episode_steps=100)
        config = parse_config({**data, "name": name, "seed": seed})
        run_dir.mkdir(parents=True)
        (run_dir / "config.yaml").write_text(dump_config(config))
        state = {"status": status, "env_steps": 300, "last_eval": None, **state}
        (run_dir / "state.json").write_text(json.dumps(state))
        writer = SummaryWriter(str(run_dir / "tb"))
        writer.add_scalar("eval/avg_cte", avg_cte, 300)
        writer.close()
        final = {"avg_cte": avg_cte, "cte_variance": 0.1, "avg_reward_per_step": 9.9}
        final |= {"off_road_episodes": 0, "lap_completion_rate": 1.0}
        final["seeds"] = [TEST_SEED, TEST_SEED + 1]
        (run_dir / "final_test.json").write_text(json.dumps(final))
        return run_dir

    return make


@pytest.fixture(autouse=True)
def no_controllers(monkeypatch):
    """The classical controllers' rows are not what these tests are about: none driven."""
    monkeypatch.setattr(rep, "controller_rows", lambda groups, out, seeds: {g: {} for g in groups})


def cte_table(text: str) -> str:
    return text.split("### average CTE")[1].split("###")[0]


def test_an_unreadable_state_json_leaves_that_run_out_with_a_warning(tmp_path, make_run, capsys):
    """Case 11: it raised JSONDecodeError out of `curriculum report`; the sweep tolerates
    the same file (it resumes such a run), so the report leaves the run out, naming it."""
    runs = tmp_path / "runs"
    for seed, cte in enumerate((0.1, 0.2, 0.3)):
        make_run(runs / f"r{seed}", "fab", seed, cte)
    bad = runs / "r1" / "state.json"
    bad.write_text('{"status": "fini')  # a torn write
    (runs / "r2" / "state.json").write_bytes(b"\xff\xfe")  # not even text
    out = tmp_path / "out"
    argv = ["report", str(runs), "--out", str(out), "--reps", str(REPS), "--metric", "avg_cte"]
    assert main(argv) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert f"left out: {bad}: unreadable (JSONDecodeError" in err and "Traceback" not in err
    assert f"{runs / 'r2' / 'state.json'}: unreadable (UnicodeDecodeError" in err
    text = (out / "report.md").read_text()
    assert "| fab | 1 |" in cte_table(text) and "0: 0.100" in cte_table(text)
    assert f"- {bad}: unreadable" in text  # in the report's "Left out" list too


def test_an_unwritable_out_is_refused_before_any_evaluation(
    tmp_path, make_run, monkeypatch, capsys
):
    """Case 11: --out where no directory can be made ended in a traceback; now one line
    before a final test or a controller is evaluated."""
    make_run(tmp_path / "runs" / "r0", "fab", 0, 0.1)

    def evaluated(*args, **kwargs):
        raise AssertionError("evaluated before --out was checked")

    monkeypatch.setattr(rep, "final_table", evaluated)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    for out in (blocker, blocker / "sub"):
        assert main(["report", str(tmp_path / "runs"), "--out", str(out)]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: --out {out}: cannot write")


def test_fewer_than_three_seeds_get_no_interval(tmp_path, make_run):
    """Case 14: one seed printed `0.500 [0.500, 0.500]`, a degenerate interval that reads as
    a tight one; two seeds an interval from resampling two values. The seeds column says
    how many there are; the report says the intervals undercover with few seeds."""
    runs = tmp_path / "runs"
    make_run(runs / "one0", "one", 0, 0.5)
    for seed, cte in enumerate((0.2, 0.4)):
        make_run(runs / f"two{seed}", "two", seed, cte)
    for seed, cte in enumerate((0.1, 0.3, 0.2)):
        make_run(runs / f"three{seed}", "three", seed, cte)
    text = rep.write_report([runs], tmp_path / "out", ["avg_cte"], REPS).read_text()
    table = cte_table(text)
    assert "| one | 1 | 0.500 | 0.500 | 0: 0.500 |" in table
    assert "| two | 2 | 0.300 | 0.300 | 0: 0.200, 1: 0.400 |" in table
    iqm, low, high = rep.iqm_interval([0.1, 0.3, 0.2], REPS)
    assert f"| three | 3 | {iqm:.3f} [{low:.3f}, {high:.3f}] | 0.200 |" in table
    assert "none where fewer than 3 seeds have a value" in text
    assert "covers less than 95%: about 90% over 5 seeds" in text
    summary = rep.summarize("one", [0], [0.5], REPS)
    assert (summary.iqm, summary.low, summary.high) == (0.5, None, None)


def test_stopped_runs_are_marked(tmp_path, make_run):
    """Case 17: a run that stopped (a stage's budget ran out with `on_budget_exhausted: stop`)
    was counted as a final policy beside the finished ones, unmarked."""
    runs = tmp_path / "runs"
    for seed, cte in enumerate((0.1, 0.3, 0.2)):
        status = "stopped" if seed == 2 else "finished"
        state = {"completed_stages": [{"stage": "fixed_speed"}]} if seed == 2 else {}
        make_run(runs / f"r{seed}", "fab", seed, cte, status, **state)
    text = rep.write_report([runs], tmp_path / "out", ["avg_cte"], REPS).read_text()
    assert "| runs | stopped |" in text and f"` | 2{rep.STOPPED} (in fixed_speed) |" in text
    table = cte_table(text)
    assert f"| fab | 3 (1 stopped{rep.STOPPED}) |" in table
    assert f"0: 0.100, 1: 0.300, 2: 0.200{rep.STOPPED} |" in table
    assert rep.STOPPED_NOTE in table
    # All finished: no marker, no note.
    (runs / "r2" / "state.json").write_text(json.dumps({"status": "finished", "env_steps": 300}))
    text = rep.write_report([runs], tmp_path / "out", ["avg_cte"], REPS).read_text()
    assert rep.STOPPED not in text and "` | - |" in text
