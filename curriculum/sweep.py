"""``curriculum sweep``: seeds x config variants x learners as Ray tasks, resumable.

One task per (learner, ``--set`` combination, seed), each in its own run directory
``<sweep_dir>/<label>_seed<N>`` with the run-directory contract, so ``curriculum report
SWEEP_DIR`` groups the runs by label through ``<sweep_dir>/sweep.json``::

    {"config": "/abs/configs/smoke.yaml", "argv": ["curriculum", "sweep", ...],
     "tasks": [{"label": "smoke-agent.gamma=0.97", "algo": "td3", "seed": 0,
                "overrides": {"agent.gamma": 0.97}, "run_dir": "smoke-agent.gamma=0.97_seed0",
                "config": "/abs/configs/smoke.yaml"}, ...]}

A sweep started again continues: finished runs with a final test are skipped, finished ones
without are only evaluated, interrupted ones resume from ``checkpoints/latest.pt``. Ray is the
optional extra ``sweep`` and is imported only when a sweep runs.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import json
import os
import re
import shutil
import signal
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from rich.console import Console
from rich.live import Live
from rich.table import Table

from curriculum.checkpoint import write_json
from curriculum.config import ConfigError, RunConfig, load_config, parse_config, read_yaml
from curriculum.run_dir import run_lock

TD3 = "td3"
"""This project's learner: the config run by curriculum.runner.Run."""
SWEEP_HINT = 'pip install -e ".[sweep]"'
PEERS_HINT = 'pip install -e ".[peers]"'
ENDED = ("finished", "stopped")
"""Run statuses after which nothing is left to train."""
PUSH_EVERY_S = 1.0
"""A task sends its progress to the board at most this often (and at every stage change,
evaluation and status change)."""
OBJECT_STORE_BYTES = 128 * 1024**2
"""Local Ray's object store: tasks pass only small summaries, so Ray's default (30% of the
memory) would only take memory from the trainings."""

console = Console(stderr=True)


class SweepError(Exception):
    """A sweep that cannot be planned or run; the message says why and what to do."""


# ------------------------------------------------------------------ parsing
def parse_seeds(text: str) -> list[int]:
    """``"0-9"``, ``"0,3,5"`` or ``"0-4,7"`` -> seeds in that order, duplicates dropped."""
    seeds: list[int] = []
    for part in text.replace(" ", "").split(","):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if m is None or (m[2] is not None and int(m[2]) < int(m[1])):
            raise SweepError(
                f"--seeds {text!r}: expected seeds and ascending ranges of non-negative "
                "integers, e.g. 0-9, 0,3,5 or 0-4,7"
            )
        first, last = int(m[1]), int(m[2] if m[2] is not None else m[1])
        seeds += [s for s in range(first, last + 1) if s not in seeds]
    return seeds


def _split_top_level(text: str) -> list[str]:
    """Split at commas outside brackets, braces and quotes: ``[0,150],[0,100]`` is two."""
    parts, depth, quote, start = [], 0, None, 0
    for i, ch in enumerate(text):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return parts


def parse_set(text: str) -> tuple[str, list[Any]]:
    """``"agent.gamma=0.97,0.99"`` -> ``("agent.gamma", [0.97, 0.99])``; each value is parsed
    with yaml.safe_load, so ``stages.0.task.speed_range=[30,60],[10,80]`` gives two lists."""
    key, sep, rhs = text.partition("=")
    key = key.strip()
    if not sep or not re.fullmatch(r"[A-Za-z0-9_]+(\.[A-Za-z0-9_]+)*", key):
        raise SweepError(
            f"--set {text!r}: expected KEY=V1,V2,... with a dotted key into the config "
            "(list items by index), e.g. agent.gamma=0.97,0.99 or stages.0.max_steps=3000"
        )
    values = []
    for piece in _split_top_level(rhs):
        if not piece.strip():
            raise SweepError(f"--set {text!r}: empty value (write null for None)")
        try:
            values.append(yaml.safe_load(piece))
        except yaml.YAMLError as e:
            problem = str(e).splitlines()[0]
            raise SweepError(f"--set {text!r}: {piece!r} is not a YAML value: {problem}") from None
    return key, values


def set_path(data: Any, key: str, value: Any, source: str = "<config>") -> None:
    """Set the dotted ``key`` (list items by index) in the raw config mapping ``data``;
    missing mappings on the way are created, so ``stages.0.task.speed=60`` works on a stage
    without ``task``. A key the config does not allow is left to parse_config to name."""
    parts = key.split(".")
    node = data
    for depth, part in enumerate(parts):
        here = ".".join(parts[: depth + 1])
        last = depth == len(parts) - 1
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ConfigError(
                    f"{source}: --set {key}: {here} indexes a list of {len(node)} item(s); "
                    f"use 0..{len(node) - 1}"
                )
            index: int | str = int(part)
        elif isinstance(node, dict):
            index = part
            if not last and node.get(part) is None:
                node[part] = {}
        else:
            parent = ".".join(parts[:depth]) or "(top level)"
            raise ConfigError(
                f"{source}: --set {key}: {parent} is {type(node).__name__} {node!r}, "
                "not a mapping or list"
            )
        if last:
            node[index] = value
        else:
            node = node[index]


def _value_text(value: Any) -> str:
    """A value as it appears in a label: JSON (0.97, true, [0,150]), strings as they are."""
    text = value if isinstance(value, str) else json.dumps(value, separators=(",", ":"))
    return re.sub(r"[^A-Za-z0-9._,=+\-\[\]]", "_", text)  # safe in a directory name


# ------------------------------------------------------------------ planning
@dataclass(frozen=True)
class SweepTask:
    """One training run of a sweep: a learner on a resolved config with one seed."""

    label: str
    """Config name, ``-key=value`` per override, ``-<algo>`` for a peer; groups seeds."""
    algo: str
    """``td3`` (curriculum.runner.Run) or a peer of curriculum.experiments.peers.PEER_ALGOS
    (``sb3_td3``, ``rsl_rl_ppo``, ...), as given to ``--algo``."""
    seed: int
    overrides: dict[str, Any]
    """The ``--set`` values of this task, by dotted key."""
    config: RunConfig
    """The resolved config, seed included."""
    config_path: str
    """Absolute path of the YAML the config came from."""
    sweep_dir: Path
    """Absolute; the run directory is ``sweep_dir / f"{label}_seed{seed}"``."""

    @property
    def run_dir(self) -> Path:
        return self.sweep_dir / f"{self.label}_seed{self.seed}"

    def manifest_entry(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "algo": self.algo,
            "seed": self.seed,
            "overrides": self.overrides,
            "run_dir": self.run_dir.name,
            "config": self.config_path,
        }


def _peer_algos() -> tuple[str, ...]:
    try:
        from curriculum.experiments.peers import PEER_ALGOS
    except ImportError as e:
        raise SweepError(
            f"peer learners need curriculum/experiments/peers.py and the peers extra ({e}); "
            f"install it with {PEERS_HINT}"
        ) from None
    return tuple(PEER_ALGOS)


def plan_sweep(
    config_path: str | Path,
    seeds: Sequence[int],
    sets: Sequence[str] | Mapping[str, Sequence[Any]] = (),
    algos: Sequence[str] = (TD3,),
    sweep_dir: str | Path | None = None,
) -> list[SweepTask]:
    """Every (algo, override combination, seed) of a sweep, each config validated.

    Args:
        config_path: the YAML run config.
        seeds: training seeds (each task's ``config.seed``).
        sets: ``["agent.gamma=0.97,0.99", ...]`` (as ``--set``) or ``{"agent.gamma": [0.97,
            0.99]}``; the grid is the product over keys.
        algos: ``td3`` (this project's learner) and/or peer names (``sb3_td3``, ...).
        sweep_dir: default ``sweeps/<config name>``.

    Raises:
        ConfigError: a missing or invalid config, or an override it does not allow (named).
        SweepError: bad arguments (unknown algo, duplicate keys or labels, no seeds).
    """
    path = Path(config_path)
    raw = read_yaml(path)
    base = parse_config(raw, str(path))  # the config's own errors, before any override's
    if not seeds:
        raise SweepError("no seeds: pass --seeds, e.g. 0-9")
    if not algos:
        raise SweepError(f"no learner: pass --algo, e.g. {TD3}")
    if any(a != TD3 for a in algos):
        peers = _peer_algos()
        bad = [a for a in algos if a != TD3 and a not in peers]
        if bad:
            known = [TD3, *peers]
            raise SweepError(
                f"unknown --algo {bad}; known: {known} (td3 is this project's learner)"
            )

    grid: dict[str, list[Any]] = {}
    pairs = sets.items() if isinstance(sets, Mapping) else map(parse_set, sets)
    for key, values in pairs:
        if key in grid:
            raise SweepError(f"--set {key} is given twice; put every value in one --set")
        grid[key] = list(values)
    root = Path(sweep_dir) if sweep_dir is not None else Path("sweeps") / base.name
    root = root.resolve()

    tasks: list[SweepTask] = []
    for combo in itertools.product(*grid.values()):
        overrides = dict(zip(grid, combo, strict=True))
        shown = " ".join(f"{k}={_value_text(v)}" for k, v in overrides.items())
        source = f"{path} with --set {shown}" if overrides else str(path)
        data = copy.deepcopy(raw)
        for key, value in overrides.items():
            set_path(data, key, value, source)
        config = parse_config(data, source)
        parts = "".join(f"-{k}={_value_text(v)}" for k, v in overrides.items())
        for algo in algos:
            label = config.name + parts + ("" if algo == TD3 else f"-{algo}")
            for seed in dict.fromkeys(seeds):
                seeded = parse_config({**data, "seed": seed}, source)
                tasks.append(
                    SweepTask(label, algo, seed, overrides, seeded, str(path.resolve()), root)
                )
    dirs = [t.run_dir for t in tasks]
    if len(set(dirs)) < len(dirs):
        raise SweepError(
            "two tasks would share a run directory (values that differ only in characters a "
            "directory name cannot hold); use values that differ in letters or digits"
        )
    return tasks


def write_manifest(tasks: Sequence[SweepTask], argv: Sequence[str] | None = None) -> list[Path]:
    """Write ``sweep.json`` in each sweep directory of ``tasks``, merged with the tasks an
    earlier sweep (other options) listed there; returns the files written."""
    written = []
    by_dir: dict[Path, list[SweepTask]] = {}
    for t in tasks:
        by_dir.setdefault(t.sweep_dir, []).append(t)
    for root, group in by_dir.items():
        out = root / "sweep.json"
        entries: dict[str, dict[str, Any]] = {}
        if out.is_file():
            with contextlib.suppress(ValueError, KeyError, TypeError):
                entries = {e["run_dir"]: e for e in json.loads(out.read_text())["tasks"]}
        entries.update({t.run_dir.name: t.manifest_entry() for t in group})
        manifest = {
            "config": group[0].config_path,
            "argv": list(argv) if argv is not None else None,
            "tasks": list(entries.values()),
        }
        write_json(out, manifest)
        written.append(out)
    return written


# ------------------------------------------------------------------ one task
@dataclass
class TaskResult:
    """What one task did: its final-test metrics, or the one-line reason it failed."""

    label: str
    algo: str
    seed: int
    run_dir: str
    status: str
    """done (finished earlier, skipped), finished / stopped (the run's end), failed."""
    action: str
    """skip, evaluate (final test only), resume (from latest.pt), fresh, or none (failed
    before any)."""
    metrics: dict[str, Any] | None = None
    """final_test.json without per_episode."""
    elapsed_s: float = 0.0
    """Wall-clock of this task in this sweep, seconds."""
    train_elapsed_s: float | None = None
    """The run's training wall-clock over all its resumes (state.json), seconds."""
    error: str | None = None

    @property
    def failed(self) -> bool:
        return self.status == "failed"


def _one_line(e: BaseException) -> str:
    text = " ".join(line.strip() for line in str(e).splitlines() if line.strip())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


class _Pusher:
    """Run's progress callback inside a task: forwards a compact dict to the progress board
    at most every PUSH_EVERY_S, and at once on a stage change, an evaluation or a status."""

    EVAL_KEYS = ("avg_cte", "avg_reward_per_step", "off_road_episodes", "mean_lap_time_s")

    def __init__(self, board: Any, key: str) -> None:
        self.board, self.key = board, key
        self.sent_at = -float("inf")
        self.seen: tuple[Any, Any] = (None, None)

    def status(self, status: str, **extra: Any) -> None:
        if self.board is not None:
            self.board.push.remote(self.key, {"status": status, **extra})

    def __call__(self, info: dict[str, Any], force: bool = False) -> None:
        ev = info.get("last_eval")
        seen = (info.get("stage"), ev.get("env_steps") if ev else None)
        now = time.monotonic()
        recent = now - self.sent_at < PUSH_EVERY_S and seen == self.seen and not force
        if self.board is None or recent:
            return
        self.sent_at, self.seen = now, seen
        keys = ("stage", "stage_index", "stages", "stage_steps", "stage_budget", "env_steps")
        update = {k: info.get(k) for k in (*keys, "elapsed_s")}
        update["eval"] = {k: ev.get(k) for k in (*self.EVAL_KEYS, "env_steps")} if ev else None
        self.board.push.remote(self.key, {"status": "running", **update})


def _read_state(run_dir: Path) -> dict[str, Any]:
    try:
        return json.loads((run_dir / "state.json").read_text())
    except (OSError, ValueError):
        return {}


def _check_run_dir(task: SweepTask, overwrite: bool) -> None:
    """Refuse (or with ``overwrite`` delete) a run directory that holds another config's run,
    or files that are not a run's."""
    from curriculum.cli import _config_diff

    run_dir = task.run_dir
    if not run_dir.exists():
        return
    saved_yaml = run_dir / "config.yaml"
    if saved_yaml.is_file():
        try:
            saved = load_config(saved_yaml)
        except ConfigError as e:  # e.g. written by a version with other config keys
            saved, problem = None, f"{run_dir} holds a run of a config that no longer loads ({e})"
        if saved == task.config:
            return
        if saved is not None:
            diff = _config_diff(saved.model_dump(mode="json"), task.config.model_dump(mode="json"))
            shown = "; ".join(f"{k}: saved {a!r} -> now {b!r}" for k, a, b in diff[:5])
            more = f" (and {len(diff) - 5} more)" if len(diff) > 5 else ""
            problem = f"{run_dir} holds a run of another config ({shown}{more})"
    elif any(p.is_file() for p in run_dir.rglob("*")):
        problem = f"{run_dir} exists but is not a run directory (no config.yaml)"
    else:
        return  # only empty folders: a run killed while creating its directory
    if not overwrite:
        raise SweepError(f"{problem}; pass --overwrite to retrain it, or use another --sweep-dir")
    shutil.rmtree(run_dir)


def _train(task: SweepTask, overwrite: bool, pusher: _Pusher) -> tuple[str, str]:
    """Bring the run to its end as the restart rules say; returns (action, run status)."""
    run_dir = task.run_dir
    _check_run_dir(task, overwrite)
    status = _read_state(run_dir).get("status")
    if status in ENDED:
        from curriculum.evaluate import held_out_tracks, saved_final_test

        saved = saved_final_test(run_dir, held_out_tracks(task.config.eval.episodes))
        return ("skip" if saved else "evaluate"), status
    latest = run_dir / "checkpoints" / "latest.pt"
    if task.algo != TD3:  # a peer's --algo value is its peer_run name
        try:
            from curriculum.experiments.peers import train_peer
        except ImportError as e:
            raise SweepError(f"peer {task.algo} cannot run here ({e}); {PEERS_HINT}") from None
        action = "resume" if latest.is_file() else "fresh"
        pusher.status("resuming" if action == "resume" else "starting")
        return action, _ended(train_peer(task.algo, task.config, run_dir, progress=pusher))

    from curriculum.runner import Run

    if latest.is_file():
        run = Run.from_checkpoint(latest, run_dir)
        if run.config != task.config:
            raise SweepError(f"{latest} was saved by another config than {run_dir}/config.yaml")
        if run.status in ENDED:  # killed between latest.pt and state.json
            return "evaluate", run.status
        run.progress, action = pusher, "resume"
    else:
        run = Run(task.config, run_dir, progress=pusher)
        run.create(overwrite=True)  # at most empty folders or a config.yaml are there
        action = "fresh"
    pusher.status("resuming" if action == "resume" else "starting")
    status = run.train()
    pusher(run.progress_info(), force=True)  # where it ended, past the throttle
    return action, _ended(status)


def _ended(status: str) -> str:
    """A training's returned status, which must be an end (a peer stopped by a signal returns
    "interrupted"): no final test of a run that has not ended."""
    if status not in ENDED:
        raise SweepError(f"training returned {status!r}; run the sweep again to resume it")
    return status


def run_task(
    task: SweepTask, overwrite: bool = False, board: Any = None, key: str | None = None
) -> TaskResult:
    """Train (or resume, or skip) one task and run its final test; never raises for a
    failure of the task itself (the result says failed, with a one-line error).

    Runs inside a Ray task in a sweep; callable directly too. ``board`` is the progress
    board actor (or None), ``key`` the task's name on it."""
    from curriculum.evaluate import final_test

    start = time.perf_counter()
    pusher = _Pusher(board, key or str(task.run_dir))
    result = TaskResult(task.label, task.algo, task.seed, str(task.run_dir), "failed", "none")
    try:
        with run_lock(task.run_dir, on_wait=lambda: pusher.status("waiting for lock")):
            result.action, result.status = _train(task, overwrite, pusher)
            if result.action == "skip":
                result.status = "done"
                metrics = json.loads((task.run_dir / "final_test.json").read_text())
            else:
                pusher.status("testing")
                metrics = final_test(task.run_dir)
        result.metrics = {k: v for k, v in metrics.items() if k != "per_episode"}
        result.train_elapsed_s = _read_state(task.run_dir).get("elapsed_s")
    except Exception as e:  # reported per task; the sweep goes on
        result.status, result.error = "failed", _one_line(e)
    result.elapsed_s = time.perf_counter() - start
    pusher.status(result.status, error=result.error, metrics=result.metrics)
    return result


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
def _num(value: Any, fmt: str) -> str:
    return "-" if value is None else fmt.format(value)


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
                f"{head}: test CTE {_num(m.get('avg_cte'), '{:.3f}')} "
                f"r/step {_num(m.get('avg_reward_per_step'), '{:.3f}')} "
                f"off-road {_num(m.get('off_road_episodes'), '{}')}"
            )
        if info.get("stage") is None:
            return head
        ev = info.get("eval") or {}
        return (
            f"{head}: {_stage_text(info)} {info['stage_steps']:,}/{info['stage_budget']:,} "
            f"steps, eval CTE {_num(ev.get('avg_cte'), '{:.3f}')} "
            f"r/step {_num(ev.get('avg_reward_per_step'), '{:.3f}')} "
            f"off-road {_num(ev.get('off_road_episodes'), '{}')}, "
            f"{_num(info.get('elapsed_s'), '{:.0f}')} s"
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
                _num(ev.get("avg_cte"), "{:.3f}"),
                _num(ev.get("avg_reward_per_step"), "{:.3f}"),
                _num(ev.get("off_road_episodes"), "{}"),
                _num(info.get("elapsed_s"), "{:.0f}"),
            )
        return table


def print_results(results: Sequence[TaskResult]) -> None:
    """Every task's final-test metrics on stdout; failures on stderr, one line each."""
    laps = any((r.metrics or {}).get("mean_lap_time_s") is not None for r in results)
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
        m = r.metrics or {}
        cells = [_num(m.get(key), fmt) for _, key, fmt in columns]
        status = r.status if r.action in ("skip", "none", "fresh") else f"{r.status} ({r.action})"
        table.add_row(r.label, str(r.seed), status, *cells, _num(r.train_elapsed_s, "{:.0f}"))
    out = Console() if os.isatty(1) else Console(width=120)
    out.print(table)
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


def _result_of_error(task: SweepTask, e: BaseException) -> TaskResult:
    """A task Ray could not run (its worker died, the project is not importable there)."""
    message = _one_line(e)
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
    the others go on. Ctrl-C or SIGTERM cancels the running tasks, which checkpoint on the way
    out, and raises KeyboardInterrupt.
    """
    ray = _import_ray()
    write_manifest(tasks, argv)
    owned = not ray.is_initialized()
    try:
        if owned and address is not None:
            ray.init(address=address)
        elif owned:
            import logging

            ray.init(
                num_cpus=jobs or os.cpu_count() or 1,
                include_dashboard=False,
                object_store_memory=OBJECT_STORE_BYTES,
                log_to_driver=False,  # worker output would break the live table (Ray logs it)
                logging_level=logging.WARNING,
            )
    except Exception as e:  # Ray raises several types (ConnectionError, ValueError, ...)
        where = f"the Ray cluster at {address}" if address else "a local Ray"
        raise SweepError(f"cannot start or reach {where}: {_one_line(e)}") from None
    try:
        board = ray.remote(num_cpus=0)(ProgressBoard).remote()
        # Not retried on a worker's death: a sweep started again resumes the run instead.
        remote = ray.remote(num_cpus=1, max_retries=0)(run_task)
        refs = {remote.remote(t, overwrite, board, str(t.run_dir)): t for t in tasks}
        done: dict[Any, TaskResult] = {}
        live = display and console.is_terminal
        with (
            _Display(tasks, live) if display else contextlib.nullcontext() as view,
            _sigterm_as_interrupt(),
        ):
            try:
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
                # ray.cancel raises KeyboardInterrupt in each task: Run takes it as a stop
                # signal and writes latest.pt at its next safe point.
                pending = [r for r in refs if r not in done]
                for ref in pending:
                    ray.cancel(ref)
                ray.wait(pending, num_returns=len(pending), timeout=60)
                raise
        results = [done[r] for r in refs]
    finally:
        if owned:
            ray.shutdown()
    if display:
        print_results(results)
    return results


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
    "SweepError",
    "SweepTask",
    "TaskResult",
    "parse_seeds",
    "parse_set",
    "plan_sweep",
    "print_results",
    "run_lock",
    "run_sweep",
    "run_task",
    "set_path",
    "write_manifest",
]
