"""``curriculum sweep``: seeds x config variants x learners as Ray tasks, resumable.

One task per (learner, ``--set`` combination, ``--ablate`` variant, seed), each in its own run
directory ``<sweep_dir>/<label>_seed<N>`` with the run-directory contract, so ``curriculum
report SWEEP_DIR`` groups the runs by label through ``<sweep_dir>/sweep.json``::

    {"config": "/abs/configs/smoke.yaml", "argv": ["curriculum", "sweep", ...],
     "tasks": [{"label": "smoke-agent.gamma=0.97", "algo": "td3", "seed": 0,
                "overrides": {"agent.gamma": 0.97}, "run_dir": "smoke-agent.gamma=0.97_seed0",
                "config": "/abs/configs/smoke.yaml", "ablation": null,
                "stages": ["fixed_speed", ...]}, ...]}

A sweep started again continues: finished runs with a final test are skipped, finished ones
without are only evaluated, interrupted ones resume from ``checkpoints/latest.pt``. Ray is the
optional extra ``sweep`` and is imported only when a sweep runs.

The tasks are planned in :mod:`curriculum.experiments.sweep_plan` and each runs in a worker
as :mod:`curriculum.experiments.sweep_task` says; here are the Ray driver, the progress board
the tasks push to and the driver's display of it.
"""

from __future__ import annotations

import contextlib
import copy
import os
import signal
import threading
import time
from collections.abc import Iterator, Sequence
from typing import Any

from rich.live import Live
from rich.table import Table

from curriculum.experiments.console import cell, console, stdout
from curriculum.experiments.run_groups import with_lap_rule
from curriculum.experiments.sweep_plan import SweepError, SweepTask, write_manifest
from curriculum.experiments.sweep_task import TaskResult, one_line, run_task, stopped_task_line
from tasks.metrics import dnf

SWEEP_HINT = 'pip install -e ".[sweep]"'
OBJECT_STORE_BYTES = 128 * 1024**2
"""Local Ray's object store: tasks pass only small summaries, so Ray's default (30% of the
memory) would only take memory from the trainings."""


class ProgressBoard:
    """Ray actor: the latest progress of every task, pushed by the tasks, read by the
    driver. {task key: {status, stage, stage_steps, stage_budget, env_steps, eval, ...}}"""

    def __init__(self) -> None:
        self.tasks: dict[str, dict[str, Any]] = {}

    def push(self, key: str, update: dict[str, Any]) -> None:
        self.tasks.setdefault(key, {}).update(update)

    def snapshot(self) -> dict[str, dict[str, Any]]:
        return self.tasks


# ------------------------------------------------------------------ display
def _stage_text(info: dict[str, Any]) -> str:
    """``fixed_speed (1/4)``; the stage name alone for a single-stage run."""
    if info.get("stages", 1) > 1:
        return f"{info['stage']} ({info['stage_index'] + 1}/{info['stages']})"
    return str(info["stage"])


class _Display:
    """The driver's view of the board: a rich Live table on a terminal, else one line per
    stage change, evaluation and end of a task."""

    def __init__(self, tasks: Sequence[SweepTask], live: bool) -> None:
        self.tasks = {str(t.run_dir): t for t in tasks}
        self.snapshot: dict[str, dict[str, Any]] = {}
        self.live = Live(self._table(), console=console, refresh_per_second=2) if live else None
        self.started = time.monotonic()

    def __enter__(self) -> _Display:
        if self.live is not None:
            self.live.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.live is not None:
            self.live.update(self._table())
            self.live.__exit__(*exc)

    def update(self, snapshot: dict[str, dict[str, Any]]) -> None:
        if self.live is not None:
            self.snapshot = copy.deepcopy(snapshot)
            self.live.update(self._table())
            return
        for key, now in snapshot.items():
            before = self.snapshot.get(key, {})
            was_eval = (before.get("eval") or {}).get("env_steps")
            is_eval = (now.get("eval") or {}).get("env_steps")
            event = None
            if now.get("status") != before.get("status") and now.get("status") != "running":
                event = now.get("status")
            elif now.get("stage") != before.get("stage"):
                event = "entered a stage"
            elif is_eval != was_eval:
                event = "evaluated"
            if event is not None:
                console.print(self._line(key, now, event), highlight=False, soft_wrap=True)
        self.snapshot = copy.deepcopy(snapshot)

    def _line(self, key: str, info: dict[str, Any], event: str) -> str:
        """``smoke seed 0 evaluated: fixed_speed (1/4) 436/600 steps, eval CTE 2.467 ...``"""
        task = self.tasks[key]
        head = f"{task.label} seed {task.seed} {event}"
        if info.get("error"):
            return f"{head}: {info['error']}"
        if info.get("metrics"):
            m = info["metrics"]
            return (
                f"{head}: test CTE {cell(m.get('avg_cte'), '{:.3f}')} "
                f"r/step {cell(m.get('avg_reward_per_step'), '{:.3f}')} "
                f"off-road {cell(m.get('off_road_episodes'), '{}')}"
            )
        if info.get("stage") is None:
            return head
        ev = info.get("eval") or {}
        return (
            f"{head}: {_stage_text(info)} {info['stage_steps']:,}/{info['stage_budget']:,} "
            f"steps, eval CTE {cell(ev.get('avg_cte'), '{:.3f}')} "
            f"r/step {cell(ev.get('avg_reward_per_step'), '{:.3f}')} "
            f"off-road {cell(ev.get('off_road_episodes'), '{}')}, "
            f"{cell(info.get('elapsed_s'), '{:.0f}')} s"
        )

    def _table(self) -> Table:
        table = Table(title=f"sweep: {len(self.tasks)} task(s)")
        table.add_column("label", overflow="fold")  # wrapped, never cut: labels tell runs apart
        for column in ("seed", "status", "stage", "steps/budget"):
            table.add_column(column)
        for column in ("eval CTE", "r/step", "off-road", "elapsed (s)"):
            table.add_column(column, justify="right")
        for key, task in self.tasks.items():
            info = self.snapshot.get(key, {})
            ev = info.get("eval") or {}
            stage = info.get("stage")
            steps = f"{info['stage_steps']:,}/{info['stage_budget']:,}" if stage else "-"
            table.add_row(
                task.label,
                str(task.seed),
                info.get("status", "queued"),
                _stage_text(info) if stage else "-",
                steps,
                cell(ev.get("avg_cte"), "{:.3f}"),
                cell(ev.get("avg_reward_per_step"), "{:.3f}"),
                cell(ev.get("off_road_episodes"), "{}"),
                cell(info.get("elapsed_s"), "{:.0f}"),
            )
        return table


def print_results(results: Sequence[TaskResult]) -> None:
    """Every task's final-test metrics on stdout; failures on stderr, one line each."""
    laps = any(
        (r.metrics or {}).get("laps_completed") or (r.metrics or {}).get("mean_lap_time_s")
        for r in results
    )
    table = Table(title="final policy on the held-out test tracks")
    table.add_column("label", overflow="fold")
    for column in ("seed", "status"):
        table.add_column(column)
    columns = [("avg CTE", "avg_cte", "{:.3f}"), ("off-road", "off_road_episodes", "{}")]
    columns.append(("reward/step", "avg_reward_per_step", "{:.3f}"))
    if laps:
        columns.append(("lap time (s)", "mean_lap_time_s", "{:.2f}"))
    for label, _, _ in columns:
        table.add_column(label, justify="right")
    table.add_column("train (s)", justify="right")
    for r in results:
        m = with_lap_rule(r.metrics) if r.metrics else {}  # a final test cached before it, too
        cells = [
            dnf(m)
            if m and key == "mean_lap_time_s" and m.get(key) is None
            else cell(m.get(key), fmt)
            for _, key, fmt in columns
        ]
        status = r.status if r.action in ("skip", "none", "fresh") else f"{r.status} ({r.action})"
        table.add_row(r.label, str(r.seed), status, *cells, cell(r.train_elapsed_s, "{:.0f}"))
    stdout().print(table)
    for r in results:
        if r.failed:
            console.print(
                f"[red]failed:[/red] {r.label} seed {r.seed}: {r.error}",
                highlight=False,
                soft_wrap=True,
            )


# ------------------------------------------------------------------ the sweep
def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise SweepError(
            f"`curriculum sweep` runs on Ray, which is not installed: {SWEEP_HINT}"
        ) from None
    return ray


LOOPBACK = "127.0.0.1"


def local_ray_options(jobs: int | None = None) -> dict[str, Any]:
    """``ray.init`` arguments of the sweep's own local Ray: ``jobs`` CPUs (default all), no
    dashboard, a small object store, and every server on the loopback address only."""
    import logging

    return {
        "num_cpus": jobs or os.cpu_count() or 1,
        "include_dashboard": False,
        "object_store_memory": OBJECT_STORE_BYTES,
        "log_to_driver": False,  # worker output would break the live table (Ray logs it)
        "logging_level": logging.WARNING,
        "_node_ip_address": LOOPBACK,
    }


@contextlib.contextmanager
def _loopback_node_ip(ray: Any) -> Iterator[None]:
    """Within the block, Ray takes this machine's address to be the loopback one.

    On Linux Ray replaces a ``_node_ip_address`` of 127.0.0.1 with the address of the default
    route, and its gRPC servers (GCS, raylet, workers) then listen on every interface; with
    ``ENABLE_RAY_CLUSTER`` off (its value on macOS and Windows, or
    RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 before Ray is imported) the node address stays
    127.0.0.1 and every server binds to it alone. Ray 2.x keeps the switch in
    ``ray._private.ray_constants``; :func:`init_local_ray` checks the outcome."""
    constants = getattr(getattr(ray, "_private", None), "ray_constants", None)
    if constants is None or not hasattr(constants, "ENABLE_RAY_CLUSTER"):
        yield
        return
    saved = constants.ENABLE_RAY_CLUSTER
    constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        constants.ENABLE_RAY_CLUSTER = saved


def init_local_ray(ray: Any, jobs: int | None = None) -> None:
    """Start the sweep's local Ray (:func:`local_ray_options`), listening on loopback only;
    refuse (SweepError, Ray shut down again) where this Ray took another node address."""
    with _loopback_node_ip(ray):
        ray.init(**local_ray_options(jobs))
    addresses = {n.get("NodeManagerAddress") for n in ray.nodes()}
    if addresses != {LOOPBACK}:
        ray.shutdown()
        raise SweepError(
            f"the local Ray took the node address {sorted(map(str, addresses))}, not "
            f"{LOOPBACK}, so its servers would listen beyond this machine; start a Ray "
            "cluster bound as you want it and pass --address"
        )


def _result_of_error(task: SweepTask, e: BaseException) -> TaskResult:
    """A task Ray could not run (its worker died, the project is not importable there)."""
    message = one_line(e)
    if "No module named" in message:
        message += f" (install the project on every Ray node: {SWEEP_HINT})"
    return TaskResult(
        task.label, task.algo, task.seed, str(task.run_dir), "failed", "none", error=message
    )


def run_sweep(
    tasks: Sequence[SweepTask],
    jobs: int | None = None,
    address: str | None = None,
    overwrite: bool = False,
    display: bool = True,
    argv: Sequence[str] | None = None,
) -> list[TaskResult]:
    """Run every task as a Ray task (num_cpus=1) and return their results in task order.

    Args:
        tasks: from :func:`plan_sweep`.
        jobs: tasks at once on a local Ray (default: this machine's CPU count); ignored with
            ``address`` or when Ray is already initialised (that cluster's CPUs decide).
        address: an existing Ray cluster (``ray.init(address=...)``); the run directories
            must then be on a filesystem every node shares, and the project installed on
            every node.
        overwrite: delete and retrain run directories holding another config's run.
        display: live progress (a table on a terminal, lines otherwise) and the final table.
        argv: the command line, recorded in sweep.json.

    A task that fails is reported in its result (``status == "failed"``, one-line ``error``);
    the others go on. Ctrl-C or SIGTERM cancels the tasks and waits for the running ones to
    checkpoint at their next safe point (a second signal kills them), then raises
    :class:`SweepInterrupted`, which says what each unfinished task has on disk.
    """
    if jobs is not None and jobs < 1:  # 0 would mean every CPU, -1 a message from Ray
        raise SweepError(f"--jobs {jobs}: expected a positive number of runs at once (1 or more)")
    ray = _import_ray()
    write_manifest(tasks, argv)
    owned = not ray.is_initialized()
    try:
        if owned and address is not None:
            ray.init(address=address)  # the user's cluster, bound as they set it up
        elif owned:
            init_local_ray(ray, jobs)
    except SweepError:
        raise
    except Exception as e:  # Ray raises several types (ConnectionError, ValueError, ...)
        where = f"the Ray cluster at {address}" if address else "a local Ray"
        raise SweepError(f"cannot start or reach {where}: {one_line(e)}") from None
    try:
        board = ray.remote(num_cpus=0)(ProgressBoard).remote()
        # Not retried on a worker's death: a sweep started again resumes the run instead.
        remote = ray.remote(num_cpus=1, max_retries=0)(run_task)
        refs: dict[Any, SweepTask] = {}
        done: dict[Any, TaskResult] = {}
        live = display and console.is_terminal
        with (
            _Display(tasks, live) if display else contextlib.nullcontext() as view,
            _sigterm_as_interrupt(),
        ):
            try:
                for t in tasks:  # one by one: an interrupt here knows each task submitted
                    refs[remote.remote(t, overwrite, board, str(t.run_dir))] = t
                while len(done) < len(refs):
                    pending = [r for r in refs if r not in done]
                    ready, _ = ray.wait(pending, num_returns=len(pending), timeout=0.5)
                    for ref in ready:
                        try:
                            done[ref] = ray.get(ref)
                        except ray.exceptions.RayError as e:
                            done[ref] = _result_of_error(refs[ref], e)
                    if view is not None:
                        view.update(ray.get(board.snapshot.remote()))
            except KeyboardInterrupt:
                pending = [r for r in refs if r not in done]
                cut_off = _stop_tasks(ray, pending)
                raise SweepInterrupted(
                    [stopped_task_line(refs[r], r in cut_off) for r in pending]
                ) from None
        results = [done[r] for r in refs]
    finally:
        if owned:
            ray.shutdown()
    if display:
        print_results(results)
    return results


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM stopped the sweep; ``lines``: what each task left unfinished had on
    disk once it stopped (:func:`~curriculum.experiments.sweep_task.stopped_task_line`)."""

    def __init__(self, lines: Sequence[str]) -> None:
        super().__init__("\n".join(lines))
        self.lines = list(lines)


def _stop_tasks(ray: Any, pending: Sequence[Any]) -> set[Any]:
    """Cancel the ``pending`` tasks and wait for each to reach its run's next safe point,
    where it writes latest.pt and state.json; a second Ctrl-C or SIGTERM ends the wait and
    kills the tasks still running. Returns those killed ones (cut off before a safe point).

    ray.cancel raises KeyboardInterrupt in each task: Run takes it as a stop signal and
    stops at its next safe point, which may lie past a long evaluation, so there is no
    time limit here (a limit followed by ray.shutdown killed tasks still evaluating)."""
    left = list(pending)
    try:
        for ref in pending:
            ray.cancel(ref)
        if left:
            console.print(
                f"stopping {len(left)} task(s): each running one writes its checkpoint at its "
                "next safe point; Ctrl-C or SIGTERM again stops them at once",
                highlight=False,
                soft_wrap=True,
            )
        while left:
            _, left = ray.wait(left, num_returns=len(left), timeout=0.5)
    except KeyboardInterrupt:
        for ref in left:
            ray.cancel(ref, force=True)  # its worker exits now: nothing it writes after this
        with contextlib.suppress(Exception):
            ray.wait(left, num_returns=len(left), timeout=10)
    return set(left)


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM (a scheduler, `kill`) stops the sweep as Ctrl-C does, so the
    tasks are cancelled and checkpoint; otherwise Ray's own handler ends the driver at once and
    its workers die with whatever they had not saved. Main thread only, where signals land."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


__all__ = [
    "ProgressBoard",
    "SweepInterrupted",
    "init_local_ray",
    "local_ray_options",
    "print_results",
    "run_sweep",
]
