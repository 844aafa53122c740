"""The runs a report is about: the finished runs under run and sweep directories, grouped by
label (a sweep's ``sweep.json`` label, else the run's config name, plus ``-<algo>`` for a peer
run's ``peer.json``), each with its config, its evaluations from TensorBoard and its final and
entry tests on the held-out tracks (read from the run directory, or evaluated and cached there).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from curriculum.config import ConfigError, RunConfig, load_config
from curriculum.experiments.console import console
from curriculum.experiments.sweep_plan import MANIFEST, TD3
from curriculum.run_dir import RunDir
from curriculum.scheduler import CRITERIA_HELD
from tasks.metrics import lap_gain

FINISHED = ("finished", "stopped")
"""Run statuses whose final policy is reported; other runs are left out, with a warning."""


class ReportError(Exception):
    """A report that cannot be made; the message names the path and the fix."""


@dataclass
class RunRecord:
    """One run directory of a group: its resolved config, seed and, for peers, algorithm."""

    label: str
    run_dir: Path
    config: RunConfig
    seed: int
    algo: str | None = None
    test_seed: int | None = None  # the first test track; None: curriculum.evaluate.TEST_SEED
    _scalars: dict[str, dict[int, float]] | None = field(default=None, repr=False)
    _final: dict[str, Any] | None = field(default=None, repr=False)

    @property
    def state(self) -> dict[str, Any]:
        """state.json ({} where it is missing or unreadable: collect_runs leaves such runs
        out, with a warning)."""
        try:
            return read_state(self.run_dir)
        except ReportError:
            return {}

    @property
    def status(self) -> str:
        """state.json's status: ``finished``, or ``stopped`` (a stage's budget ran out with
        ``on_budget_exhausted: stop``: the curriculum did not reach its end)."""
        return str(self.state.get("status", "new"))

    @property
    def stopped_in(self) -> str | None:
        """The stage a ``stopped`` run ended in (None for other runs)."""
        if self.status != "stopped":
            return None
        completed = self.state.get("completed_stages") or [{}]
        return completed[-1].get("stage")

    def stage_ends(self) -> dict[str, tuple[bool, int]]:
        """{stage: (ended on its criteria, stage steps it trained)} of the stages the run
        completed (state.json's ``completed_stages``); a stage that ran out of budget ended
        on it, whatever its hand-over."""
        ends = {}
        for done in self.state.get("completed_stages") or []:
            on_criteria = str(done.get("reason", "")).startswith(CRITERIA_HELD)
            ends[done["stage"]] = (on_criteria, int(done.get("stage_steps", 0)))
        return ends

    @property
    def acceleration(self) -> bool:
        """Whether the final policy drives gas and brake (its last stage's speed mode)."""
        return self.config.stages[-1].speed_mode == "acceleration"

    @property
    def budget(self) -> int:
        """Env steps the run trained (state.json), else its config's total stage budget."""
        steps = self.state.get("env_steps")
        return int(steps) if steps is not None else sum(s.max_steps for s in self.config.stages)

    def eval_log(self) -> dict[str, dict[int, float]]:
        """The run's evaluations from TensorBoard: {metric: {env step: value}} (cached)."""
        if self._scalars is None:
            self._scalars = eval_log(RunDir(self.run_dir).tb)
        return self._scalars

    @property
    def first_test_track(self) -> int:
        from curriculum.evaluate import TEST_SEED

        return TEST_SEED if self.test_seed is None else self.test_seed

    def final_test(self) -> dict[str, Any]:
        """The final policy's metrics on the test tracks from ``test_seed``:
        ``final_test.json`` (``final_test_<test_seed>.json`` off the default set) while it is
        newer than every checkpoint and covers consecutive tracks from ``test_seed`` (any
        number), else :func:`curriculum.evaluate.final_test`, which evaluates and writes it
        (cached)."""
        if self._final is None:
            self._final = with_lap_rule(self._final_test())
        return self._final

    def _final_test(self) -> dict[str, Any]:
        from curriculum.evaluate import final_test, final_test_name, saved_final_test

        first = self.first_test_track
        saved = saved_final_test(self.run_dir, first=first)  # any number of tracks
        if saved is not None:
            return saved

        name = final_test_name("final", first)
        console.print(f"evaluating {self.run_dir} on the test tracks ({name})")
        try:
            return final_test(self.run_dir, first=first)
        except (FileNotFoundError, ValueError, KeyError) as e:
            raise ReportError(
                f"{self.run_dir}: no {name} and its final policy cannot be evaluated "
                f"({e}); remove the run from the report or rerun it"
            ) from None

    def entry_test(self) -> dict[str, Any] | None:
        """The last stage's entry weights (``checkpoints/<stage>.entry.pt``, kept by
        ``entry.evaluate``) on the final test's tracks, cached in ``entry_test.json``
        (``entry_test_<test_seed>.json`` off the default set); None where the stage kept none."""
        from curriculum.checkpoint import write_json
        from curriculum.evaluate import EvalTarget, final_test_name

        entry = RunDir(self.run_dir).checkpoint(self.config.stages[-1].name, "entry")
        if not entry.is_file():
            return None
        seeds = self.final_test()["seeds"]
        out = self.run_dir / final_test_name("entry", self.first_test_track)
        if out.is_file() and out.stat().st_mtime >= entry.stat().st_mtime:
            saved = json.loads(out.read_text())
            if saved.get("seeds") == seeds:
                return with_lap_rule(saved)
        console.print(f"evaluating {entry} on the test tracks ({out.name})")
        target = EvalTarget.open(entry)
        metrics, _ = target.evaluate(seeds)
        result = {**metrics, "source": target.label, "seeds": seeds}
        write_json(out, result)
        return result

    def lap_time_gain(self) -> float | None:
        """1 - final / entry mean lap time on the same test tracks (0.1: laps 10% faster);
        None where either did not complete every lap there."""
        entry, final = self.entry_test(), self.final_test()
        if entry is None or entry.get("seeds") != final.get("seeds"):
            return None
        return lap_gain(entry, final)


def with_lap_rule(metrics: dict[str, Any]) -> dict[str, Any]:
    """``metrics`` (a final or entry test's JSON) with its lap times under today's rule,
    recomputed from its episodes: a JSON written before it (issue 46) gave the mean over the
    completed laps alone. Without episodes, the lap times stand only where
    ``lap_completion_rate`` says every lap was completed."""
    from tasks.metrics import LAP_TIME_KEYS, lap_time_metrics

    rows = metrics.get("per_episode")
    if rows:
        return {**metrics, **lap_time_metrics(rows)}
    if metrics.get("lap_completion_rate", 1.0) < 1.0:
        return {**metrics, **dict.fromkeys(LAP_TIME_KEYS)}
    return metrics


def eval_log(tb_dir: str | Path) -> dict[str, dict[int, float]]:
    """Every ``eval/<metric>`` scalar in a TensorBoard directory: {metric: {env step: value}}.
    A step logged twice (a resumed run) keeps its last value; no directory gives {}."""
    tb_dir = Path(tb_dir)
    if not tb_dir.is_dir():
        return {}
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0, "images": 1})
    events.Reload()
    tags = [t for t in events.Tags()["scalars"] if t.startswith("eval/")]
    return {t[len("eval/") :]: {e.step: e.value for e in events.Scalars(t)} for t in tags}


def read_state(run_dir: Path) -> dict[str, Any]:
    """A run's state.json ({} where there is none yet); ReportError naming the file where
    it cannot be read or is not a JSON object."""
    path = RunDir(run_dir).state
    if not path.is_file():
        return {}
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError) as e:  # UnicodeDecodeError and JSONDecodeError included
        raise ReportError(f"{path}: unreadable ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict):
        raise ReportError(f"{path}: unreadable (a JSON {type(state).__name__}, not an object)")
    return state


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ReportError(f"{path}: not valid JSON ({e})") from None


def _record(
    run_dir: Path, label: str | None, seed: int | None, algo: str | None, named: str | None
) -> RunRecord:
    """``named`` (from ``LABEL=PATH``) replaces the config's name, but a peer's run keeps its
    ``-<algo>`` suffix, so a peer is never averaged with TD3 runs under one label."""
    try:
        config = load_config(RunDir(run_dir).config)
    except ConfigError as e:
        raise ReportError(f"{run_dir}: its config.yaml does not load: {e}") from None
    peer = run_dir / "peer.json"
    if algo is None and peer.is_file():
        algo = _read_json(peer).get("algo")
    peer_suffix = f"-{algo}" if algo and algo != TD3 else ""
    if named is not None:
        label = named + peer_suffix
    elif label is None:
        label = config.name + peer_suffix
    return RunRecord(label, run_dir, config, config.seed if seed is None else seed, algo)


def _sweep_records(sweep_dir: Path) -> Iterable[tuple[Path, dict]]:
    manifest = _read_json(sweep_dir / MANIFEST)
    tasks = manifest.get("tasks") if isinstance(manifest, dict) else None
    if not isinstance(tasks, list):
        raise ReportError(f"{sweep_dir / MANIFEST}: expected a 'tasks' list")
    for task in tasks:
        if "run_dir" not in task:
            raise ReportError(f"{sweep_dir / MANIFEST}: a task has no 'run_dir': {task}")
        yield sweep_dir / task["run_dir"], task


def _labelled(raw: str | Path) -> tuple[Path, str | None]:
    """``LABEL=PATH`` -> (PATH, LABEL); a plain path (also one whose name holds "=") -> (path,
    None)."""
    text = str(raw)
    label, sep, rest = text.partition("=")
    if not sep or Path(text).exists() or not label or "/" in label:
        return Path(raw), None
    return Path(rest), label


def collect_runs(
    paths: Sequence[str | Path], skipped: list[str] | None = None
) -> dict[str, list[RunRecord]]:
    """Group the runs under ``paths`` by label: {label: runs sorted by seed}.

    A path is a run directory (has ``config.yaml``), a sweep directory (has ``sweep.json``,
    whose tasks give each run's label) or a directory whose subdirectories are run
    directories; ``LABEL=PATH`` puts every run under PATH in group LABEL, a peer's runs in
    LABEL-<algo> (runs of one config started with different ``--set``s otherwise share its
    name). Runs that have not finished (state.json's status) are left out, each with a line
    appended to ``skipped``; raises :class:`ReportError` for a path that is none of these, or
    when no finished run is left."""
    skipped = [] if skipped is None else skipped
    found: list[tuple[Path, dict]] = []
    for raw in paths:
        path, named = _labelled(raw)
        start = len(found)
        if not path.is_dir():
            raise ReportError(f"{path}: no such directory; give run or sweep directories")
        if (path / MANIFEST).is_file():
            found += list(_sweep_records(path))
        elif RunDir(path).config.is_file():
            found.append((path, {}))
        else:
            runs = sorted(p for p in path.iterdir() if RunDir(p).config.is_file())
            if not runs:
                raise ReportError(
                    f"{path}: not a run directory (no config.yaml), a sweep directory (no "
                    "sweep.json) or a directory of run directories; give the directory that "
                    "`curriculum run` or `curriculum sweep` wrote"
                )
            found += [(p, {}) for p in runs]
        if named is not None:
            found[start:] = [(p, {**task, "named": named}) for p, task in found[start:]]
    groups: dict[str, list[RunRecord]] = {}
    seen: set[Path] = set()
    for run_dir, task in found:
        if run_dir.resolve() in seen:
            continue
        seen.add(run_dir.resolve())
        if not RunDir(run_dir).config.is_file():
            skipped.append(f"{run_dir}: not started (no config.yaml)")
            continue
        try:
            status = read_state(run_dir).get("status", "new")
        except ReportError as e:  # as the sweep does: the run is not taken as finished
            skipped.append(f"{e}; the run is left out")  # write_report prints it
            continue
        record = _record(
            run_dir, task.get("label"), task.get("seed"), task.get("algo"), task.get("named")
        )
        if status not in FINISHED:
            skipped.append(f"{run_dir}: {status}, not finished")
            continue
        groups.setdefault(record.label, []).append(record)
    if not groups:
        raise ReportError(
            "no finished run under "
            + ", ".join(map(str, paths))
            + ("; " if skipped else "")
            + "; ".join(skipped)
        )
    for label, runs in groups.items():
        runs.sort(key=lambda r: (r.seed, str(r.run_dir)))
        seeds = [r.seed for r in runs]
        if len(set(seeds)) < len(seeds):
            console.print(f"[yellow]warning:[/yellow] group {label} repeats a seed: {seeds}")
    return groups
