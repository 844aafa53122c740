"""`curriculum sweep` refuses what it cannot do honestly, says truly what a stop left behind,
and keeps its own Ray on the loopback address (issue 46, cases 6, 9, 13 and 18).

Every refusal: exit code 2 before Ray starts or anything is written, one line naming the
argument, no traceback. Only loopback addresses are used here.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from run_helpers import sigterm_after_first_evaluation

from curriculum.cli import main
from curriculum.config import dump_config
from curriculum.experiments import sweep, sweep_plan, sweep_task

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
LOOPBACK = ("127.0.0.1", "::1", "::ffff:127.0.0.1")


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    assert "Traceback" not in err
    return lines[0]


# ------------------------------------------------------------------ refusals
def test_a_huge_seed_range_is_refused_before_it_is_expanded(tmp_path):
    """Case 9: the range is counted, not listed (a list of 1e9 seeds filled the memory).
    The command as a user types it, in a subprocess: a list that grows fails by its timeout."""
    argv = ["sweep", str(SMOKE), "--seeds", "0-1000000000", "--sweep-dir", str(tmp_path / "s")]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-m", "curriculum.cli", *argv],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        cwd=tmp_path,
    )
    assert done.returncode == 2
    line = one_error_line(done.stderr)
    assert "--seeds '0-1000000000': 1,000,000,001 seeds, more than the 1,000" in line
    assert not (tmp_path / "s").exists()
    assert sweep_plan.parse_seeds("0-999") == list(range(1000))  # the bound itself is taken
    with pytest.raises(sweep_plan.SweepError, match=r"1,001 seeds, more than the 1,000"):
        sweep_plan.parse_seeds("0-1000")


@pytest.mark.parametrize("jobs", ["0", "-1"])
def test_non_positive_jobs_are_refused(jobs, tmp_path, monkeypatch, capsys):
    """Case 9: --jobs 0 used every CPU, -1 got Ray's message. Ray hidden: the refusal comes
    before Ray is imported, let alone started."""
    monkeypatch.setitem(sys.modules, "ray", None)
    argv = ["sweep", str(SMOKE), "--seeds", "0", "--jobs", jobs, "--sweep-dir", str(tmp_path)]
    assert main(argv) == 2
    line = one_error_line(capsys.readouterr().err)
    assert f"--jobs {jobs}: expected a positive number" in line
    assert not any(tmp_path.iterdir())  # not even sweep.json


def test_set_seed_is_refused(tmp_path, capsys):
    """Case 6: --seeds set every task's seed over --set seed=5,7, so the two labels trained
    the same seeds."""
    with pytest.raises(sweep_plan.SweepError, match="pass --seeds instead"):
        sweep_plan.plan_sweep(SMOKE, [0], {"seed": [5, 7]}, sweep_dir=tmp_path)
    argv = ["sweep", str(SMOKE), "--seeds", "0", "--set", "seed=5,7", "--sweep-dir", str(tmp_path)]
    assert main(argv) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "--set seed=5,7" in line and "--seeds" in line
    assert not any(tmp_path.iterdir())


# ------------------------------------------------------------------ the embedded Ray
def _descendants(pid: int) -> set[int]:
    """``pid`` and every process under it, from /proc."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    found, grew = {pid}, True
    while grew:
        more = {child for child, parent in parents.items() if parent in found} - found
        found |= more
        grew = bool(more)
    return found


def _listening(pids: set[int]) -> list[tuple[str, str]]:
    """(local address, process) of every listening TCP socket of ``pids`` (``ss -ltnpH``)."""
    out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout
    sockets = []
    for line in out.splitlines():
        fields = line.split()
        owners = [int(p.split("=")[1]) for p in line.split(",") if p.startswith("pid=")]
        if any(p in pids for p in owners):
            address = fields[3].rsplit(":", 1)[0].strip("[]")
            sockets.append((address, line.split("users:")[-1]))
    return sockets


class FakeRay:
    """Stands in for ``ray`` in sys.modules: records ``init``'s arguments, then fails it."""

    def __init__(self):
        self.kwargs = None

    def is_initialized(self):
        return False

    def init(self, **kwargs):
        self.kwargs = kwargs
        raise RuntimeError("stopped here by the test")


def test_a_local_sweep_starts_ray_on_loopback_and_a_cluster_is_left_as_given(tmp_path, monkeypatch):
    """Case 18: the init arguments of the sweep's own Ray name the loopback address (and no
    dashboard); a cluster given with --address gets only its address."""
    fake = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    tasks = sweep_plan.plan_sweep(SMOKE, [0], sweep_dir=tmp_path)
    with pytest.raises(sweep_plan.SweepError, match="cannot start or reach a local Ray"):
        sweep.run_sweep(tasks, jobs=1, display=False)
    assert fake.kwargs["_node_ip_address"] == "127.0.0.1"
    assert fake.kwargs["include_dashboard"] is False and fake.kwargs["num_cpus"] == 1
    with pytest.raises(sweep_plan.SweepError, match="the Ray cluster at ray://127.0.0.1:1"):
        sweep.run_sweep(tasks, address="ray://127.0.0.1:1", display=False)
    assert fake.kwargs == {"address": "ray://127.0.0.1:1"}


def test_the_local_ray_listens_on_loopback_only():
    """Case 18: the sweep's own Ray bound its GCS, raylet and worker servers to every
    interface (0.0.0.0 / *); now every one binds 127.0.0.1. A cluster given with --address
    is the user's and is left as given."""
    options = sweep.local_ray_options(jobs=1)
    assert options["_node_ip_address"] == "127.0.0.1" and options["include_dashboard"] is False
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        pytest.skip("another test's Ray is running in this process")
    if subprocess.run(["which", "ss"], capture_output=True).returncode != 0:
        pytest.skip("no `ss` to list the listening sockets")
    sweep.init_local_ray(ray, jobs=1)
    try:
        assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
        sockets = _listening(_descendants(os.getpid()))
    finally:
        ray.shutdown()
    assert any("gcs_server" in who for _, who in sockets)  # the sockets were found at all
    assert any("raylet" in who for _, who in sockets)
    wide = [(a, who) for a, who in sockets if a not in LOOPBACK]
    assert not wide, f"listening beyond loopback: {wide}"


def test_a_ray_that_takes_another_address_is_refused(monkeypatch):
    """Should a Ray version ignore the loopback switch, the sweep stops instead of serving
    on the network."""

    class WideRay:
        shut = False

        def init(self, **kwargs):
            self.kwargs = kwargs

        def nodes(self):
            return [{"NodeManagerAddress": "192.0.2.2"}]  # a documentation address

        def shutdown(self):
            self.shut = True

    fake = WideRay()
    with pytest.raises(sweep_plan.SweepError, match="listen beyond this machine.*--address"):
        sweep.init_local_ray(fake, jobs=1)
    assert fake.shut and fake.kwargs["_node_ip_address"] == "127.0.0.1"


# ------------------------------------------------------------------ what a stop left
@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    sweep.init_local_ray(ray, jobs=1)
    yield ray
    ray.shutdown()


def test_sigterm_message_says_what_each_task_has_on_disk(ray_local, tmp_path, capsys):
    """Case 13: the CLI said "the running tasks wrote their checkpoints" whatever happened;
    now it names each task and the env steps of the checkpoint it wrote, read back from its
    state.json once it stopped."""
    sets = ["stages.0.max_steps=3000", "eval.plot=false"]
    (task,) = sweep_plan.plan_sweep(SMOKE, [5], sets, sweep_dir=tmp_path)
    state_file = task.run_dir / "state.json"
    killer = sigterm_after_first_evaluation(state_file)
    argv = ["sweep", str(SMOKE), "--seeds", "5", "--sweep-dir", str(tmp_path)]
    assert main([*argv, "--set", sets[0], "--set", sets[1]]) == 130
    killer.join()
    err = capsys.readouterr().err
    state = json.loads(state_file.read_text())
    assert state["status"] == "interrupted" and state["env_steps"] < 3000
    latest = task.run_dir / "checkpoints" / "latest.pt"
    assert latest.is_file()
    said = " ".join(err.split())
    assert f"{task.label} seed 5: checkpointed at {state['env_steps']:,} env steps" in said
    assert str(latest) in said and "wrote their checkpoints" not in said


def test_a_task_cut_off_by_a_second_signal_is_named(tmp_path):
    """A second signal while waiting kills the tasks still running (force); the lines say
    which were cut off and the checkpoint each resumes from."""

    class Ray:
        def __init__(self):
            self.cancelled, self.waits = [], 0

        def cancel(self, ref, force=False):
            self.cancelled.append((ref, force))

        def wait(self, refs, num_returns, timeout):
            self.waits += 1
            if self.waits == 1:
                return ["a"], [r for r in refs if r != "a"]  # "a" reached its safe point
            if self.waits == 2:
                raise KeyboardInterrupt  # the second Ctrl-C
            return refs, []

    fake = Ray()
    assert sweep._stop_tasks(fake, ["a", "b"]) == {"b"}
    assert fake.cancelled == [("a", False), ("b", False), ("b", True)]

    tasks = sweep_plan.plan_sweep(SMOKE, [0, 1, 2, 3], sweep_dir=tmp_path)
    steps = {0: ("interrupted", 1200), 1: ("running", 400)}
    for task in tasks[:2]:
        (task.run_dir / "checkpoints").mkdir(parents=True)
        (task.run_dir / "config.yaml").write_text(dump_config(task.config))
        (task.run_dir / "checkpoints" / "latest.pt").write_bytes(b"weights")
        status, env_steps = steps[task.seed]
        state = {"status": status, "env_steps": env_steps}
        (task.run_dir / "state.json").write_text(json.dumps(state))
    tasks[2].run_dir.mkdir()
    (tasks[2].run_dir / "config.yaml").write_text(dump_config(tasks[2].config))
    lines = [sweep_task.stopped_task_line(t, cut_off=t.seed in (1, 2)) for t in tasks]
    latest = [t.run_dir / "checkpoints" / "latest.pt" for t in tasks]
    assert lines == [
        f"smoke seed 0: checkpointed at 1,200 env steps ({latest[0]}); it resumes from there",
        f"smoke seed 1: cut off before its next safe point; it resumes from its last "
        f"checkpoint, {latest[1]} at 400 env steps (state.json), and trains again what it did "
        "since",
        "smoke seed 2: stopped before its first checkpoint; it starts afresh",
        "smoke seed 3: not started",
    ]
