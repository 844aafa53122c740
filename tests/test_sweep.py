"""`curriculum sweep`: seeds and --set variants as Ray tasks, restart semantics, failures.

One local Ray (2 CPUs) per module; the trainings are configs/smoke.yaml with a 300-step first
stage (about 6 s each).
"""

import copy
import fcntl
import json
import signal
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
from run_helpers import sigterm_after_first_evaluation

from curriculum.cli import main
from curriculum.config import ConfigError, dump_config, parse_config
from curriculum.evaluate import final_test
from curriculum.experiments import sweep, sweep_plan, sweep_task
from curriculum.run_dir import run_lock
from curriculum.runner import Run

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
SETS = ["stages.0.max_steps=300", "eval.plot=false"]  # no lap images: 1.5 s less a run
LABEL = "smoke-stages.0.max_steps=300-eval.plot=false"


@pytest.fixture(scope="session")
def smoke_config(smoke):
    """``smoke_config(seed, **agent)``: configs/smoke.yaml with SETS applied by hand, as a
    plain Run would get it."""

    def config(seed: int, **agent) -> object:
        data = smoke.data()
        data["stages"][0]["max_steps"] = 300
        data["eval"]["plot"] = False
        data["agent"].update(agent)
        return parse_config({**data, "seed": seed}, "smoke")

    return config


def without_source(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k != "source"}  # names the run dir


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    sweep.init_local_ray(ray, jobs=2)  # the sweep's own settings: loopback only
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def first(ray_local, tmp_path_factory):
    """Seeds 0 and 1 swept on 2 workers."""
    root = tmp_path_factory.mktemp("sweep")
    tasks = sweep_plan.plan_sweep(SMOKE, [0, 1], SETS, sweep_dir=root)
    results = sweep.run_sweep(tasks, jobs=2, display=False)
    return root, tasks, results


@pytest.fixture(scope="module")
def second(first, smoke_config):
    """The sweep started again over seeds 0-3: 0 and 1 finished, 2 interrupted after its
    first evaluation, 3's directory holding a run of another config."""
    root, tasks, _ = first
    files = [t.run_dir / f for t in tasks for f in ("final_test.json", "checkpoints/latest.pt")]
    mtimes = {f: f.stat().st_mtime_ns for f in files}

    planned = sweep_plan.plan_sweep(SMOKE, [0, 1, 2, 3], SETS, sweep_dir=root)
    interrupted = planned[2].run_dir

    def stop_after_first_eval(info):
        if info["last_eval"] is not None:
            raise KeyboardInterrupt  # as Ctrl-C: Run writes latest.pt and state.json

    run = Run(planned[2].config, interrupted, progress=stop_after_first_eval)
    run.create()
    with pytest.raises(KeyboardInterrupt):
        run.train()
    cut = json.loads((interrupted / "state.json").read_text())
    (interrupted / "marker").write_text("a fresh start would delete this")

    other = planned[3].run_dir
    other.mkdir()
    (other / "config.yaml").write_text(dump_config(smoke_config(3, gamma=0.5)))

    results = sweep.run_sweep(planned, jobs=2, display=False)
    return root, planned, results, mtimes, cut


def test_sweep_matches_plain_runs(first, tmp_path, smoke_config):
    root, tasks, results = first
    assert [(r.label, r.seed, r.status, r.action) for r in results] == [
        (LABEL, 0, "finished", "fresh"),
        (LABEL, 1, "finished", "fresh"),
    ]
    for task, result in zip(tasks, results, strict=True):
        config = smoke_config(task.seed)
        assert task.config == config and task.run_dir == root / f"{LABEL}_seed{task.seed}"
        plain = tmp_path / f"plain{task.seed}"
        run = Run(config, plain)
        run.create()
        assert run.train() == "finished"
        expected = without_source(final_test(plain))
        swept = json.loads((task.run_dir / "final_test.json").read_text())
        assert without_source(swept) == expected  # every float identical, per episode too
        assert result.metrics["avg_cte"] == expected["avg_cte"]
        assert "per_episode" not in result.metrics and result.error is None
        assert result.train_elapsed_s > 0
    # Different seeds trained differently.
    a, b = (json.loads((t.run_dir / "final_test.json").read_text()) for t in tasks)
    assert a["avg_reward_per_step"] != b["avg_reward_per_step"]
    manifest = json.loads((root / "sweep.json").read_text())
    assert manifest["config"] == str(SMOKE)
    assert manifest["tasks"][1] == {
        "label": LABEL,
        "algo": "td3",
        "seed": 1,
        "overrides": {"stages.0.max_steps": 300, "eval.plot": False},
        "run_dir": f"{LABEL}_seed1",
        "config": str(SMOKE),
        "ablation": None,  # the config itself, not an --ablate variant
        "stages": ["fixed_speed", "sampled_speed", "masked_acceleration", "full_acceleration"],
    }


def test_restart_skips_finished_seeds(first, second):
    _, _, before = first
    _, _, results, mtimes, _ = second
    for old, new in zip(before, results[:2], strict=True):
        assert (new.status, new.action) == ("done", "skip")
        assert new.metrics == old.metrics
    for path, mtime in mtimes.items():
        assert path.stat().st_mtime_ns == mtime, f"{path} was rewritten"


def test_restart_resumes_an_interrupted_seed(second):
    _, planned, results, _, cut = second
    run_dir = planned[2].run_dir
    assert cut["status"] == "interrupted"
    assert (results[2].status, results[2].action) == ("finished", "resume")
    assert (run_dir / "marker").is_file()  # continued in place, not started afresh
    state = json.loads((run_dir / "state.json").read_text())
    assert state["status"] == "finished" and state["env_steps"] > cut["env_steps"] >= 300
    assert [s["stage"] for s in state["completed_stages"]][-1] == "full_acceleration"
    assert results[2].metrics["seeds"][0] == 1_000_001_000


def test_sigterm_to_the_driver_cancels_the_tasks_and_they_checkpoint(ray_local, tmp_path):
    """`kill` of the sweep (a scheduler's SIGTERM) stops it as Ctrl-C does: the running task
    writes latest.pt and state.json on its way out, so the same command resumes it."""
    sets = ["stages.0.max_steps=3000", "eval.plot=false"]
    (task,) = sweep_plan.plan_sweep(SMOKE, [5], sets, sweep_dir=tmp_path)
    state_file = task.run_dir / "state.json"
    killer = sigterm_after_first_evaluation(state_file)
    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep([task], jobs=1, display=False)
    killer.join()
    assert signal.getsignal(signal.SIGTERM) is previous  # the driver's handler is put back
    state = json.loads(state_file.read_text())
    assert state["status"] == "interrupted" and state["env_steps"] < 3000
    assert (task.run_dir / "checkpoints" / "latest.pt").is_file()


def test_a_failing_task_is_reported_and_the_others_finish(second):
    _, planned, results, _, _ = second
    failed = [r for r in results if r.failed]
    assert [(r.label, r.seed, r.action) for r in failed] == [(LABEL, 3, "none")]
    error = failed[0].error
    assert "another config" in error and "agent.gamma: saved 0.5 -> now 0.99" in error
    assert "--overwrite" in error and "\n" not in error
    assert [r.status for r in results[:3]] == ["done", "done", "finished"]
    # Its directory is left as it was.
    saved = yaml.safe_load((planned[3].run_dir / "config.yaml").read_text())
    assert saved["agent"]["gamma"] == 0.5 and not (planned[3].run_dir / "checkpoints").exists()


def test_cli_exit_codes_and_final_table(second, capsys):
    root = second[0]
    argv = ["sweep", str(SMOKE), "--seeds", "0-3", "--sweep-dir", str(root)]
    argv += ["--set", SETS[0], "--set", SETS[1]]
    assert main(argv) == 1  # seed 3 still fails; the rest are skipped
    out, err = capsys.readouterr()
    assert "final policy on the held-out test tracks" in out and out.count(LABEL) == 4
    assert f"failed: {LABEL} seed 3: SweepError:" in " ".join(err.split())
    assert main([*argv[:3], "0-2", *argv[4:]]) == 0
    manifest = json.loads((root / "sweep.json").read_text())
    assert manifest["argv"][:5] == ["curriculum", "sweep", str(SMOKE), "--seeds", "0-2"]
    assert [t["seed"] for t in manifest["tasks"]] == [0, 1, 2, 3]  # merged, not replaced


def test_overwrite_replaces_a_run_of_another_config(tmp_path, smoke_config):
    (task,) = sweep_plan.plan_sweep(SMOKE, [0], sweep_dir=tmp_path)
    task.run_dir.mkdir()
    (task.run_dir / "config.yaml").write_text(dump_config(smoke_config(0, gamma=0.5)))
    with pytest.raises(sweep_plan.SweepError, match="holds a run of another config"):
        sweep_task._check_run_dir(task, overwrite=False)
    sweep_task._check_run_dir(task, overwrite=True)
    assert not task.run_dir.exists()
    (task.run_dir / "eval").mkdir(parents=True)  # a run killed while creating its folders
    sweep_task._check_run_dir(task, overwrite=False)
    (task.run_dir / "notes.txt").write_text("not a run")
    with pytest.raises(sweep_plan.SweepError, match="not a run directory"):
        sweep_task._check_run_dir(task, overwrite=False)


def test_manifest_merges_tasks_of_other_options(tmp_path):
    a = sweep_plan.plan_sweep(SMOKE, [0, 1], sweep_dir=tmp_path)
    b = sweep_plan.plan_sweep(SMOKE, [1], ["agent.gamma=0.9"], sweep_dir=tmp_path)
    sweep_plan.write_manifest(a, ["first"])
    sweep_plan.write_manifest([a[1], *b], ["second"])
    manifest = json.loads((tmp_path / "sweep.json").read_text())
    assert manifest["argv"] == ["second"]
    assert [(t["label"], t["seed"]) for t in manifest["tasks"]] == [
        ("smoke", 0),
        ("smoke", 1),
        ("smoke-agent.gamma=0.9", 1),
    ]


def test_the_lock_waits_for_another_holder(tmp_path):
    run_dir = tmp_path / "run_seed0"
    holder = open(tmp_path / "run_seed0.lock", "a")  # as another process would hold it
    fcntl.flock(holder, fcntl.LOCK_EX)
    events = []

    def task():
        with run_lock(run_dir, on_wait=lambda: events.append("waiting")):
            events.append("working")

    thread = threading.Thread(target=task)
    thread.start()
    time.sleep(0.3)
    assert events == ["waiting"]
    fcntl.flock(holder, fcntl.LOCK_UN)
    holder.close()
    thread.join(5)
    assert events == ["waiting", "working"]


# ------------------------------------------------------------------ parsing and planning
def test_parse_seeds():
    assert sweep_plan.parse_seeds("0-9") == list(range(10))
    assert sweep_plan.parse_seeds("0,3,5") == [0, 3, 5]
    assert sweep_plan.parse_seeds("0-4,7") == [0, 1, 2, 3, 4, 7]
    assert sweep_plan.parse_seeds("3, 1-2,3") == [3, 1, 2]
    for bad in ("", "a", "5-2", "-1", "1-", "0..3"):
        with pytest.raises(sweep_plan.SweepError, match="expected seeds"):
            sweep_plan.parse_seeds(bad)


def test_parse_set():
    assert sweep_plan.parse_set("agent.gamma=0.97,0.99") == ("agent.gamma", [0.97, 0.99])
    assert sweep_plan.parse_set("stages.0.max_steps=3000") == ("stages.0.max_steps", [3000])
    assert sweep_plan.parse_set("stages.2.task.speed_range=[30,60],[10, 80]") == (
        "stages.2.task.speed_range",
        [[30, 60], [10, 80]],
    )
    assert sweep_plan.parse_set("eval.plot=false,true") == ("eval.plot", [False, True])
    assert sweep_plan.parse_set("agent.device=cuda:0,'a,b'") == ("agent.device", ["cuda:0", "a,b"])
    for bad in ("agent.gamma", "=1", "agent..gamma=1", "agent.gamma=1,", "a=[1"):
        with pytest.raises(sweep_plan.SweepError, match="--set"):
            sweep_plan.parse_set(bad)


def test_grid_expansion():
    sets = ["agent.gamma=0.97,0.99", "stages.0.max_steps=300,400"]
    tasks = sweep_plan.plan_sweep(SMOKE, [0, 1], sets, sweep_dir="/tmp/grid")
    assert len(tasks) == 8
    labels = sorted({t.label for t in tasks})
    assert labels == [
        f"smoke-agent.gamma={g}-stages.0.max_steps={n}" for g in (0.97, 0.99) for n in (300, 400)
    ]
    for t in tasks:
        assert t.config.seed == t.seed and t.algo == "td3"
        assert t.config.agent.gamma == t.overrides["agent.gamma"]
        assert t.config.stages[0].max_steps == t.overrides["stages.0.max_steps"]
        assert t.config.stages[1].max_steps == 300  # untouched
        assert t.run_dir == Path("/tmp/grid") / f"{t.label}_seed{t.seed}"
    # A mapping works as well, and a new nested key is created on the way.
    (t,) = sweep_plan.plan_sweep(SMOKE, [5], {"stages.0.task.speed": [60]}, sweep_dir="/tmp/g")
    assert t.config.stages[0].task == {"speed": 60} and t.label == "smoke-stages.0.task.speed=60"
    # A mapping value reads as its keys and values in the label and the run dir's name.
    (t,) = sweep_plan.plan_sweep(
        SMOKE, [0], ["stages.3.hand_over={weights: best, confirm_episodes: 2}"], sweep_dir="/g"
    )
    assert t.label == "smoke-stages.3.hand_over=[weights=best,confirm_episodes=2]"
    assert t.config.stages[3].hand_over.confirm_episodes == 2
    # The default sweep dir is sweeps/<config name>.
    (t,) = sweep_plan.plan_sweep(SMOKE, [0])
    assert t.run_dir == Path("sweeps").resolve() / "smoke" / "smoke_seed0"


def test_override_errors_name_the_key(capsys):
    with pytest.raises(ConfigError, match=r"agent\.gama: unknown key"):
        sweep_plan.plan_sweep(SMOKE, [0], ["agent.gama=0.9"])
    with pytest.raises(ConfigError, match=r"stages\.7 indexes a list of 4 item"):
        sweep_plan.plan_sweep(SMOKE, [0], ["stages.7.max_steps=10"])
    with pytest.raises(ConfigError, match=r"max_steps.*greater than 0"):
        sweep_plan.plan_sweep(SMOKE, [0], ["stages.0.max_steps=100,0"])
    with pytest.raises(ConfigError, match=r"agent\.batch_size is int 64, not a mapping"):
        sweep_plan.plan_sweep(SMOKE, [0], ["agent.batch_size.x=1"])
    with pytest.raises(sweep_plan.SweepError, match="given twice"):
        sweep_plan.plan_sweep(SMOKE, [0], ["agent.gamma=0.9", "agent.gamma=0.8"])
    with pytest.raises(sweep_plan.SweepError, match="unknown --algo"):
        sweep_plan.plan_sweep(SMOKE, [0], algos=["td3", "ppo_by_hand"])
    # On the command line: a clean message and exit code 2, no traceback.
    assert main(["sweep", str(SMOKE), "--seeds", "0", "--set", "agent.gama=0.9"]) == 2
    assert main(["sweep", str(SMOKE), "--seeds", "nine"]) == 2
    assert main(["sweep", "configs/missing.yaml", "--seeds", "0"]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "agent.gama: unknown key" in err and "--seeds 'nine'" in err
    assert "config file not found" in err and "Traceback" not in err


def test_clear_error_without_ray(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    tasks = sweep_plan.plan_sweep(SMOKE, [0], sweep_dir=tmp_path)  # planning needs no Ray
    with pytest.raises(sweep_plan.SweepError, match=r'pip install -e "\.\[sweep\]"'):
        sweep.run_sweep(tasks)
    assert main(["sweep", str(SMOKE), "--seeds", "0", "--sweep-dir", str(tmp_path)]) == 2
    assert "Ray, which is not installed" in capsys.readouterr().err


def test_clear_error_without_the_peers(monkeypatch):
    monkeypatch.setitem(sys.modules, "curriculum.experiments.peers", None)
    with pytest.raises(sweep_plan.SweepError, match=r"peers extra.*\.\[peers\]"):
        sweep_plan.plan_sweep(SMOKE, [0], algos=["sb3_td3"])


def test_peer_labels():
    pytest.importorskip("curriculum.experiments.peers")
    peers = ["sb3_td3", "sb3_sac", "rsl_rl_ppo"]
    tasks = sweep_plan.plan_sweep(SMOKE, [0], ["agent.gamma=0.9"], ["td3", *peers], "/tmp/p")
    label = "smoke-agent.gamma=0.9"
    assert [t.label for t in tasks] == [label] + [f"{label}-{a}" for a in peers]
    assert [t.algo for t in tasks] == ["td3", *peers]
    with pytest.raises(sweep_plan.SweepError, match=r"known: \['td3', 'sb3_td3', 'sb3_sac'"):
        sweep_plan.plan_sweep(SMOKE, [0], algos=["nothing"])


def test_progress_lines_on_a_non_tty(capsys, tmp_path):
    (task,) = sweep_plan.plan_sweep(SMOKE, [0], sweep_dir=tmp_path)
    key = str(task.run_dir)
    view = sweep._Display([task], live=False)
    step = {"status": "running", "stage": "fixed_speed", "stage_index": 0, "stages": 4,
            "stage_steps": 200, "stage_budget": 600, "env_steps": 200, "elapsed_s": 1.0,
            "eval": None}  # fmt: skip
    evaluation = {"avg_cte": 2.5, "avg_reward_per_step": -3.0, "off_road_episodes": 2}
    evaluation["env_steps"] = 300
    snapshots = [
        {key: step},
        {key: {**step, "stage_steps": 250}},  # no event: no line
        {key: {**step, "eval": evaluation}},
        {key: {**step, "status": "failed", "error": "RunError: boom"}},
    ]
    for snapshot in snapshots:
        view.update(copy.deepcopy(snapshot))
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [
        "smoke seed 0 entered a stage: fixed_speed (1/4) 200/600 steps, eval CTE - r/step - "
        "off-road -, 1 s",
        "smoke seed 0 evaluated: fixed_speed (1/4) 200/600 steps, eval CTE 2.500 r/step -3.000 "
        "off-road 2, 1 s",
        "smoke seed 0 failed: RunError: boom",
    ]
