"""``curriculum report``: tables over seeds and learning curves from run and sweep directories.

A report groups the finished runs by label (:mod:`curriculum.experiments.run_groups`) and
writes ``<out>/report.md`` with:

- the final policy of every run on the held-out test tracks (``final_test.json``, evaluated
  by :func:`curriculum.evaluate.final_test` when missing or stale): per metric and group the
  interquartile mean over seeds with a 95% stratified-bootstrap interval (rliable), the median
  and the per-seed values, beside the classical controllers on the same tracks;
- each final policy against its last stage's criteria on the test tracks, and the median
  seed's lap against the fastest classical row with the spread (slowest seed over median);
- the env steps until an evaluation first reached reward per step >= 9.8 with no episode off
  road (from the ``eval/`` scalars in ``tb/``; a seed that never did counts as the steps it
  trained, a lower bound printed with ">=");
- learning curves (``<metric>.png``): the median over seeds of ``eval/<metric>`` against env
  steps with a 95% bootstrap band of that median.

The bootstrap is reproducible: every interval draws from ``RandomState(BOOTSTRAP_SEED)``.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import statistics
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from rich.markup import escape

from curriculum.experiments.ablation import stage_summary
from curriculum.experiments.console import cell, console
from curriculum.experiments.run_groups import ReportError, RunRecord, collect_runs
from curriculum.experiments.sweep_plan import TD3
from curriculum.run_dir import RunDir
from tasks.metrics import LAP_TIME_KEYS, dnf

BOOTSTRAP_SEED = 0
"""Seed of each bootstrap interval's random numbers, fresh per interval, so a number does not
depend on what else the report computes. rliable 1.2's ``StratifiedBootstrap`` takes a
``random_state`` but draws its resamples from NumPy's global RNG (``np.random.choice`` in
``update_indices``), so each interval also seeds that, restoring it afterwards."""
TABLE_REPS = 10_000
"""Default bootstrap replications of a table interval."""
CURVE_REPS = 2_000
"""Default bootstrap replications of a learning-curve band (every grid point at once)."""
CURVE_POINTS = 100
"""Grid points of a learning curve."""
MIN_INTERVAL_SEEDS = 3
"""Fewest seeds with a value that get a bootstrap interval (table or curve band): resampling
one or two seeds gives a degenerate or meaningless interval, which would read as a tight one."""
COVERAGE_NOTE = (
    "a percentile-bootstrap interval over few seeds covers less than 95%: about 90% over 5 "
    "seeds and 76% over 3 in a simulation with normally distributed scores (IQM of n draws, "
    "2,000 trials), so read one as narrower than the uncertainty"
)
STOPPED = "†"
"""Marks a seed whose run ``stopped``: a stage's budget ran out with ``on_budget_exhausted:
stop``, so its final policy is the one it stopped with, not a finished curriculum's."""
STOPPED_NOTE = (
    f"{STOPPED} stopped: the run ended when a stage's budget ran out with "
    "`on_budget_exhausted: stop`, before its curriculum's end; its value is the policy it "
    "stopped with, counted beside the finished runs'."
)
REWARD_THRESHOLD = 9.8
"""Reward per step that, with no episode off road, counts as solved (the paper's log)."""
STEERING_CONTROLLERS = ("pid",)
ACCELERATION_CONTROLLERS = ("constant_speed", "curvature_planner", "near_limit")

# Every numeric key of tasks.metrics.compute_metrics: (name, unit for an axis, cell format).
METRIC_INFO: dict[str, tuple[str, str, str]] = {
    "avg_cte": ("average CTE", "world units", "{:.3f}"),
    "max_cte": ("largest CTE", "world units (off road beyond 7)", "{:.2f}"),
    "cte_variance": ("CTE variance", "world units, var(cte / 7) x 7", "{:.3f}"),
    "avg_reward": ("average episode reward", "reward", "{:.1f}"),
    "avg_reward_per_step": ("reward per step", "reward / step", "{:.3f}"),
    "avg_tile_reward": ("reward per tile", "reward / tile", "{:.2f}"),
    "lap_completion_rate": ("laps completed", "fraction of episodes", "{:.0%}"),
    "off_road_episodes": ("off-road episodes", "episodes", "{:.1f}"),
    "stalled_episodes": ("stalled episodes", "episodes", "{:.1f}"),
    "mean_speed": ("mean speed", "world units / s", "{:.2f}"),
    "mean_lap_time_s": ("mean lap time", "s", "{:.2f}"),
    "median_lap_time_s": ("median lap time", "s", "{:.2f}"),
    "min_lap_time_s": ("fastest lap", "s", "{:.2f}"),
    "max_lap_time_s": ("slowest lap", "s", "{:.2f}"),
    "episodes": ("evaluation episodes", "episodes", "{:.0f}"),
    "env_steps": ("env steps", "the whole run", "{:,.0f}"),
    "wall_time_min": ("wall time", "minutes, the whole run on its machine", "{:.1f}"),
    "lap_time_gain": (
        "lap-time gain over the last stage's entry",
        "1 - final / entry mean lap",
        "{:+.1%}",
    ),
}
TABLE_METRICS = (
    "avg_cte",
    "max_cte",
    "cte_variance",
    "avg_reward_per_step",
    "off_road_episodes",
    "lap_completion_rate",
)
ACCELERATION_METRICS = ("mean_lap_time_s",)
"""Table metrics shown for groups whose last stage drives gas and brake only."""
GAIN = "lap_time_gain"
"""Where the last stage kept its entry weights (``entry.evaluate``): how much faster the
final policy laps the test tracks than the weights the stage started from."""
LAP_TIME_NOTE = (
    "A lap time only where the policy completed every lap on the test tracks; DNF (k/n): "
    "k of n laps completed. A group's IQM and median only where every seed completed every "
    "lap (over the finishers alone they would read faster than the group drove)."
)
GAIN_NOTE = (
    "1 - final / entry mean lap time, both on the same test tracks, only where both the "
    "entry and the final policy completed every lap there (else DNF, with the count)."
)
STEPS = "steps_to_threshold"
DEFAULT_CURVES = ("avg_cte", "avg_reward_per_step")
SEED_FORMATS = {"off_road_episodes": "{:.0f}", "stalled_episodes": "{:.0f}", STEPS: "{:,.0f}"}
COST_METRICS = ("env_steps", "wall_time_min")
"""What a run cost, from its state.json: env steps and wall-clock minutes of training."""


def steps_to_threshold(
    scalars: dict[str, dict[int, float]], budget: int, reward: float = REWARD_THRESHOLD
) -> tuple[int, bool]:
    """(env step, reached) of the first evaluation with ``avg_reward_per_step >= reward`` and
    no episode off road; ``(budget, False)`` when none did (a lower bound)."""
    rewards = scalars.get("avg_reward_per_step", {})
    off_road = scalars.get("off_road_episodes", {})
    for step in sorted(rewards):
        if rewards[step] >= reward and off_road.get(step, 1) == 0:
            return step, True
    return budget, False


# ------------------------------------------------------------------ statistics
@contextmanager
def _bootstrap_rng(seed: int) -> Iterator[np.random.RandomState]:
    """A fresh ``RandomState(seed)`` for rliable's ``random_state``, with NumPy's global RNG
    seeded alike for the draws that ignore it (see BOOTSTRAP_SEED) and restored after; and
    arch's notice that ``random_state`` is deprecated silenced."""
    saved = np.random.get_state()  # noqa: NPY002 (the global RNG is what rliable draws from)
    np.random.seed(seed)  # noqa: NPY002
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            yield np.random.RandomState(seed)
    finally:
        np.random.set_state(saved)  # noqa: NPY002


def _iqm(scores: np.ndarray) -> np.ndarray:
    from rliable import metrics

    return np.array([metrics.aggregate_iqm(scores)])


def iqm_interval(
    values: Sequence[float], reps: int = TABLE_REPS, seed: int = BOOTSTRAP_SEED
) -> tuple[float, float, float]:
    """(IQM, lower, upper) over seeds: rliable's interquartile mean of scores shaped
    (seeds, 1 task) and its 95% stratified percentile-bootstrap interval, drawn from
    ``seed`` (see BOOTSTRAP_SEED)."""
    from rliable import library

    scores = np.asarray(values, dtype=float).reshape(-1, 1)
    with _bootstrap_rng(seed) as rng:
        point, interval = library.get_interval_estimates(
            {"x": scores}, _iqm, reps=reps, random_state=rng
        )
    return float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0])


def median_band(
    curves: np.ndarray, reps: int = CURVE_REPS, seed: int = BOOTSTRAP_SEED
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(median, lower, upper), each (points,), of ``curves`` (seeds, points): the median over
    seeds at each point and rliable's 95% stratified-bootstrap interval of it. Each
    replication resamples whole seeds, so a band is one resampling of curves, not one per
    point."""
    from rliable import library

    scores = np.asarray(curves, dtype=float)[:, None, :]  # (runs, 1 task, points)
    with _bootstrap_rng(seed) as rng:
        point, interval = library.get_interval_estimates(
            {"x": scores}, lambda s: np.median(s[:, 0, :], axis=0), reps=reps, random_state=rng
        )
    return point["x"], interval["x"][0], interval["x"][1]


@dataclass
class Summary:
    """One group's values of one metric over its seeds (None where a seed has no value, such
    as a lap time without a completed lap)."""

    label: str
    seeds: list[int]
    values: list[float | None]
    censored: list[bool]  # steps to threshold: the seed never reached it (value = budget)
    iqm: float | None = None
    low: float | None = None
    high: float | None = None
    median: float | None = None
    stopped: list[bool] = field(default_factory=list)
    """Per seed: the run ``stopped`` (its curriculum did not reach its end); marked STOPPED."""
    dnf: list[str | None] = field(default_factory=list)
    """Per seed of a lap-time metric: ``DNF (k/n)`` where the seed did not complete every lap
    (its value None), else None. A group with one has no IQM or median: over the seeds that
    finished alone it would read faster than the group drove."""

    @property
    def present(self) -> list[float]:
        return [v for v in self.values if v is not None]


def summarize(
    label: str,
    seeds: list[int],
    values: list[float | None],
    reps: int = TABLE_REPS,
    censored: list[bool] | None = None,
    stopped: list[bool] | None = None,
    dnf: list[str | None] | None = None,
) -> Summary:
    """IQM with its interval (MIN_INTERVAL_SEEDS or more values) and the median over the
    seeds that have a value; ``stopped`` marks seeds whose run stopped; ``dnf`` marks
    lap-time seeds that did not complete every lap, and then there is neither."""
    s = Summary(label, seeds, values, censored or [False] * len(values))
    s.stopped = stopped or [False] * len(values)
    s.dnf = dnf or [None] * len(values)
    if any(s.dnf):
        return s
    if len(s.present) >= MIN_INTERVAL_SEEDS:
        s.iqm, s.low, s.high = iqm_interval(s.present, reps)
    elif s.present:  # the IQM alone: no interval over one or two seeds
        s.iqm = float(_iqm(np.asarray(s.present, dtype=float).reshape(-1, 1))[0])
    if s.present:
        s.median = float(statistics.median(s.present))
    return s


def final_table(
    groups: dict[str, list[RunRecord]], reps: int = TABLE_REPS
) -> dict[str, list[Summary]]:
    """{metric: one Summary per group} of the final policies on the test tracks, for
    TABLE_METRICS, the lap time (groups that drive gas and brake) and STEPS."""
    table: dict[str, list[Summary]] = {m: [] for m in (STEPS, *TABLE_METRICS)}
    for label, runs in groups.items():
        seeds = [r.seed for r in runs]
        stopped = [r.status == "stopped" for r in runs]
        finals = [r.final_test() for r in runs]
        metrics = TABLE_METRICS + (ACCELERATION_METRICS if runs[0].acceleration else ())
        for m in metrics:
            values = [f.get(m) for f in finals]
            dnf = [_dnf(f, m) for f in finals]
            summary = summarize(label, seeds, values, reps, stopped=stopped, dnf=dnf)
            table.setdefault(m, []).append(summary)
        if runs[0].acceleration:
            gains = [r.lap_time_gain() for r in runs]
            entries = [r.entry_test() for r in runs]
            if any(e is not None for e in entries):
                dnf = [_gain_dnf(e, f) for e, f in zip(entries, finals, strict=True)]
                gain = summarize(label, seeds, gains, reps, stopped=stopped, dnf=dnf)
                table.setdefault(GAIN, []).append(gain)
            continue  # the steps-to-threshold reward is a steering one (10 a step at most)
        reached = [steps_to_threshold(r.eval_log(), r.budget) for r in runs]
        steps = [float(s) for s, _ in reached]
        censored = [not ok for _, ok in reached]
        table[STEPS].append(summarize(label, seeds, steps, reps, censored, stopped))
    return table


def cost_table(groups: dict[str, list[RunRecord]], reps: int = TABLE_REPS) -> list[str]:
    """The markdown tables of COST_METRICS: one Summary per group of each."""
    lines = []
    for m in COST_METRICS:
        summaries = []
        for label, runs in groups.items():
            states = [r.state for r in runs]
            if m == "env_steps":
                values = [_whole_run(s, "env_steps") for s in states]
            else:
                seconds = [_whole_run(s, "elapsed_s") for s in states]
                values = [None if t is None else t / 60 for t in seconds]
            stopped = [r.status == "stopped" for r in runs]
            seeds = [r.seed for r in runs]
            summaries.append(summarize(label, seeds, values, reps, stopped=stopped))
        lines += [metric_markdown(m, summaries, {}), ""]
    return lines


def _whole_run(state: dict[str, Any], key: str) -> float | None:
    """state.json's ``key`` (env_steps, elapsed_s) over the whole run: with what the run it
    started from had spent to get there, for a run started at a stage (``started_from``)."""
    value = state.get(key)
    if value is None:
        return None
    return value + (state.get("started_from") or {}).get(key, 0)


def stage_ends_markdown(groups: dict[str, list[RunRecord]]) -> list[str]:
    """Per group and stage: on how many seeds the stage ended on its criteria, not its
    budget, and each seed's end (``c 12,345``: criteria after that many stage steps; ``b``:
    budget)."""
    lines = [
        "| group | stage | on its criteria | per seed (c: criteria, b: budget, at stage steps) |",
        "| --- | --- | --- | --- |",
    ]
    for label, runs in groups.items():
        if runs[0].algo not in (None, TD3):
            continue  # a peer's run has no stages
        ends = [r.stage_ends() for r in runs]
        for stage in runs[0].config.stages:
            done = [(r.seed, e[stage.name]) for r, e in zip(runs, ends, strict=True)
                    if stage.name in e]  # fmt: skip
            if not done:  # runs started at a later stage (--from-stage) never ran it
                lines.append(f"| {label} | {stage.name} | - (not run: the runs started later) | |")
                continue
            met = f"{sum(ok for _, (ok, _) in done)} of {len(done)}"
            if stage.min_steps >= stage.max_steps:  # it cannot end before its budget
                met = f"- (runs its whole budget; its last evaluation held them: {met})"
            cells = ", ".join(f"{seed}: {'c' if ok else 'b'} {n:,}" for seed, (ok, n) in done)
            lines.append(f"| {label} | {stage.name} | {met} | {cells} |")
    return lines


def _dnf(metrics: dict[str, Any], key: str) -> str | None:
    """``DNF (k/n)`` where ``metrics`` has no ``key`` lap time (not every lap completed)."""
    if key not in LAP_TIME_KEYS or metrics.get(key) is not None:
        return None
    return dnf(metrics)


def _gain_dnf(entry: dict[str, Any] | None, final: dict[str, Any]) -> str | None:
    """Why a seed has no lap-time gain: its entry or final policy did not complete every lap
    (None where it has one, or where the stage kept no entry weights)."""
    if entry is None:
        return None
    missing = [
        f"{when} {dnf(m)}"
        for when, m in (("entry", entry), ("final", final))
        if m.get("mean_lap_time_s") is None
    ]
    return ", ".join(missing) or None


def group_test_tracks(groups: dict[str, list[RunRecord]]) -> dict[str, list[int]]:
    """{label: the test tracks of its runs' final tests} (the first run's; a warning where
    the runs differ)."""
    out = {}
    for label, runs in groups.items():
        lists = [r.final_test()["seeds"] for r in runs]
        if any(s != lists[0] for s in lists):
            console.print(f"[yellow]warning:[/yellow] {label}'s runs used different test tracks")
        out[label] = lists[0]
    return out


# ------------------------------------------------------------------ classical controllers
def controller_rows(
    groups: dict[str, list[RunRecord]], out: str | Path, seeds: dict[str, list[int]]
) -> dict[str, dict[str, dict[str, Any]]]:
    """{group label: {row label: metrics}} of the classical controllers on each group's last
    stage and test tracks: PID steering for steering stages, the constant speed, the
    curvature planner and the near-limit anchor for gas/brake stages. Groups on the same
    stage and tracks share rows. Each is cached in ``out/controllers/`` under a hash of its
    stage, layout, controller (with its tuned gains, speed plan or racing parameters) and
    tracks, so a second report does not drive it again, whichever config's group first drove it."""
    from agents.classical import steering_gains
    from curriculum.checkpoint import write_json
    from curriculum.evaluate import EvalTarget, tuned_constants

    cache = Path(out) / "controllers"
    done: dict[str, tuple[str, dict[str, Any]]] = {}  # digest: (row label, metrics)
    labels: set[str] = set()
    rows: dict[str, dict[str, dict[str, Any]]] = {}
    for label, runs in groups.items():
        run = runs[0]
        stage = run.config.stages[-1]
        names = ACCELERATION_CONTROLLERS if run.acceleration else STEERING_CONTROLLERS
        rows[label] = {}
        for name in names:
            # What the controller's driving depends on, so groups on the same task share a
            # row whatever their learners' settings (hand-over, criteria, budgets).
            key = {
                "task": stage.task_config(run.config.layout).model_dump(mode="json"),
                "kind": stage.kind,
                "max_episode_steps": stage.max_episode_steps,
                "speed_controller": stage.speed_controller.model_dump(mode="json"),
                "controller": name,
                # Its tuned constants: a re-tune must not be read back from an older cache.
                "gains": steering_gains(stage.speed_mode),
                "plan": repr(tuned_constants(name)),
                "seeds": seeds[label],
            }
            digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]
            if digest not in done:
                row = f"{name} controller ({stage.name})"
                if row in labels:  # another task under the same names: say whose
                    row = f"{name} controller ({label}: {stage.name})"
                labels.add(row)
                # Found under any config's name: the digest says what the row depends on.
                file = f"{stage.name}.{name}.{digest}.json"
                found = sorted(cache.glob(f"*.{file}")) if cache.is_dir() else []
                path = found[0] if found else cache / f"{run.config.name}.{file}"
                if path.is_file():
                    metrics = json.loads(path.read_text())["metrics"]
                else:
                    console.print(f"driving the {name} controller on {label}'s test tracks")
                    target = EvalTarget.open(RunDir(run.run_dir).config, controller=name)
                    metrics, _ = target.evaluate(seeds[label])
                    metrics.pop("per_episode", None)
                    cache.mkdir(parents=True, exist_ok=True)
                    write_json(path, {"key": key, "source": target.label, "metrics": metrics})
                done[digest] = (row, metrics)
            row, metrics = done[digest]
            rows[label][row] = metrics
    return rows


# ------------------------------------------------------------------ against the goals
def criteria_markdown(groups: dict[str, list[RunRecord]]) -> list[str]:
    """A row per group: how many seeds' final policies held every criterion of the run's last
    stage on the test tracks, and each miss as ``seed: metric=value not op threshold``. The
    criteria picked the weights on the evaluation tracks; here they are read on tracks that
    chose nothing, so a pick at their edge shows."""
    from curriculum.scheduler import check_criteria_list

    lines = [
        "| group | criteria | seeds that held them all | misses |",
        "| --- | --- | --- | --- |",
    ]
    for label, runs in groups.items():
        criteria = runs[0].config.stages[-1].criteria
        held, misses = 0, []
        for r in runs:
            final = r.final_test()
            known = [c for c in criteria if c.metric in final]
            failed = [c for c in check_criteria_list(known, final) if not c["held"]]
            held += not failed
            misses += [
                f"{r.seed}: {c['metric']}={cell(c['value'], '{:.4g}')} not {c['op']} "
                f"{c['threshold']:g}"
                for c in failed
            ]
        names = "; ".join(str(c) for c in criteria) or "none"
        lines.append(f"| {label} | {names} | {held} of {len(runs)} | {', '.join(misses) or '-'} |")
    return lines


def lap_markdown(
    summaries: list[Summary], controllers: dict[str, dict[str, dict[str, Any]]]
) -> list[str]:
    """A row per lap-time group: its median seed's mean lap against the fastest classical
    row on the same tracks (positive: slower), and the spread, the slowest seed over the
    median seed. Neither where a seed did not complete every lap."""
    lines = [
        "| group | median seed (s) | fastest classical row (s) | median over it | "
        "slowest seed over the median |",
        "| --- | --- | --- | --- | --- |",
    ]
    for s in summaries:
        rows = {
            row: m["mean_lap_time_s"]
            for row, m in controllers[s.label].items()
            if m.get("mean_lap_time_s") is not None
        }
        best = min(rows, key=rows.__getitem__) if rows else None
        anchor = f"{rows[best]:.2f} ({best})" if best else "-"
        if s.median is None:
            lines.append(f"| {s.label} | {_median_cell(s, '{:.2f}')} | {anchor} | - | - |")
            continue
        gap = f"{s.median / rows[best] - 1:+.1%}" if best else "-"
        slow = max(s.present)
        lines.append(
            f"| {s.label} | {s.median:.2f} | {anchor} | {gap} | "
            f"{slow / s.median - 1:+.1%} (seed {s.seeds[s.values.index(slow)]}) |"
        )
    return lines


# ------------------------------------------------------------------ learning curves
def learning_curves(
    groups: dict[str, list[RunRecord]],
    metric: str,
    path: str | Path,
    reps: int = CURVE_REPS,
    points: int = CURVE_POINTS,
) -> Path | None:
    """Draw ``eval/<metric>`` against env steps into the PNG ``path``: per group, every seed
    interpolated linearly onto a common grid of env steps (from the latest first evaluation
    to the shortest seed's last), the median over seeds as a line and its 95% bootstrap band
    (:func:`median_band`). Returns None (nothing drawn) when no run logged the metric."""
    from matplotlib.figure import Figure  # no pyplot: no global backend, Agg when saved

    name, unit, _ = METRIC_INFO.get(metric, (metric, "", ""))
    fig = Figure(figsize=(7.5, 4.5), layout="constrained")
    ax = fig.add_subplot()
    colours = [f"C{i % 10}" for i in range(len(groups))]
    drawn = 0
    for colour, (label, runs) in zip(colours, groups.items(), strict=True):
        logs = [r.eval_log().get(metric) for r in runs]
        logs = [log for log in logs if log]
        if not logs:
            continue
        start = max(min(log) for log in logs)
        end = min(max(log) for log in logs)
        grid = np.linspace(start, end, points) if end > start else np.array([float(end)])
        curves = np.stack(
            [np.interp(grid, *zip(*sorted(log.items()), strict=True)) for log in logs]
        )
        median, low, high = median_band(curves, reps)
        seeds = f"{len(logs)} seed{'s' if len(logs) > 1 else ''}"
        ax.plot(grid, median, color=colour, label=f"{label} ({seeds})")
        if len(logs) >= MIN_INTERVAL_SEEDS:
            ax.fill_between(grid, low, high, color=colour, alpha=0.2, linewidth=0)
        drawn += 1
    if not drawn:
        return None
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"{name} ({unit})" if unit else name)
    ax.set_title(
        f"eval/{metric}: median over seeds, 95% bootstrap band of the median "
        f"({MIN_INTERVAL_SEEDS}+ seeds)"
    )
    ax.grid(alpha=0.3)
    ax.legend()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


# ------------------------------------------------------------------ markdown
def _group_dnf(s: Summary) -> str | None:
    """A lap-time group's IQM and median where a seed did not complete every lap."""
    k = sum(d is not None for d in s.dnf)
    return f"DNF ({k} of {len(s.seeds)} seeds)" if k else None


def _interval_cell(s: Summary, fmt: str) -> str:
    if _group_dnf(s):
        return _group_dnf(s)
    if s.iqm is None:
        return "-"
    bound = ">=" if any(s.censored) else ""
    if s.low is None or s.high is None:  # fewer than MIN_INTERVAL_SEEDS: the seeds column
        return f"{bound}{fmt.format(s.iqm)}"
    return f"{bound}{fmt.format(s.iqm)} [{fmt.format(s.low)}, {fmt.format(s.high)}]"


def _median_cell(s: Summary, fmt: str) -> str:
    if _group_dnf(s):
        return _group_dnf(s)
    if s.median is None:
        return "-"
    # A median is a lower bound when it reaches a censored value.
    censored = [v for v, c in zip(s.values, s.censored, strict=True) if c and v is not None]
    bound = ">=" if censored and s.median >= min(censored) else ""
    return bound + fmt.format(s.median)


def _seed_cells(s: Summary, fmt: str) -> str:
    cells = []
    rows = zip(s.seeds, s.values, s.censored, s.stopped, s.dnf, strict=True)
    for seed, value, cens, stop, dnf_ in rows:
        shown = dnf_ or cell(value, fmt)
        cells.append(f"{seed}: {'>=' if cens else ''}{shown}{STOPPED if stop else ''}")
    return ", ".join(cells)


def metric_markdown(
    metric: str,
    summaries: list[Summary],
    controllers: dict[str, dict[str, Any]],
    note: str = "",
) -> str:
    """One metric's table: a row per group (IQM [95% CI], median, per seed), then a row per
    controller that has the metric (one deterministic evaluation)."""
    name, unit, fmt = METRIC_INFO.get(metric, ("steps to threshold", "env steps", "{:,.0f}"))
    seed_fmt = SEED_FORMATS.get(metric, fmt)
    steps = metric == STEPS
    head = ["group", "seeds"] + (["reached"] if steps else [])
    head += ["IQM [95% CI]", "median", "per seed"]
    lines = [f"| {' | '.join(head)} |", "|" + " --- |" * len(head)]
    for s in summaries:
        short = len(s.present) < len(s.seeds) and not any(s.dnf)
        n = f"{len(s.present)} of {len(s.seeds)}" if short else len(s.seeds)
        if any(s.stopped):
            n = f"{n} ({s.stopped.count(True)} stopped{STOPPED})"
        cells = [s.label, str(n)]
        if steps:
            cells.append(f"{s.censored.count(False)} of {len(s.seeds)}")
        cells += [_interval_cell(s, fmt), _median_cell(s, fmt), _seed_cells(s, seed_fmt)]
        lines.append(f"| {' | '.join(cells)} |")
    if not steps:
        for row, metrics in controllers.items():
            if metric in metrics:
                value = cell(metrics[metric], fmt)
                lines.append(f"| {row} | - | {value} | - | deterministic |")
    if any(any(s.stopped) for s in summaries):
        lines += ["", STOPPED_NOTE]
    if metric in LAP_TIME_KEYS or metric == GAIN:
        note = " ".join(filter(None, [LAP_TIME_NOTE if metric != GAIN else GAIN_NOTE, note]))
    title = f"### {name} ({unit})" if unit else f"### {name}"
    return title + "\n\n" + (note + "\n\n" if note else "") + "\n".join(lines)


def _check_writable(out: Path) -> None:
    """Create ``out`` and write a file there, before any evaluation: a report that cannot be
    written is refused up front (ReportError), not after the work."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as e:
        raise ReportError(
            f"--out {out}: cannot write the report there ({e.strerror or e}); give a "
            "writable directory"
        ) from None


def _machine() -> str:
    return f"{platform.platform()}, {platform.processor() or platform.machine()}, " + (
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}"
    )


def write_report(
    paths: Sequence[str | Path],
    out: str | Path | None = None,
    metrics: Sequence[str] | None = None,
    reps: int | None = None,
    command: str | None = None,
    test_seed: int | None = None,
) -> Path:
    """Write ``<out>/report.md`` and one ``<metric>.png`` per curve metric; returns the
    report's path. ``out`` defaults to ``reports/<basename of the first path>``, ``metrics``
    to DEFAULT_CURVES; ``reps`` sets both the table's and the curves' bootstrap replications
    (default TABLE_REPS and CURVE_REPS); ``command`` is quoted in the header; ``test_seed``
    is the first test track (default curriculum.evaluate.TEST_SEED)."""
    if not paths:
        raise ReportError("give at least one run or sweep directory")
    metrics = list(metrics or DEFAULT_CURVES)
    unknown = [m for m in metrics if m not in METRIC_INFO]
    if unknown:
        raise ReportError(f"unknown metric {unknown}; known: {', '.join(METRIC_INFO)}")
    if reps is not None and reps < 1:
        raise ReportError(f"--reps must be a positive number of replications, not {reps}")
    table_reps, curve_reps = (TABLE_REPS, CURVE_REPS) if reps is None else (reps, reps)
    out = Path(out) if out is not None else Path("reports") / Path(paths[0]).resolve().name
    skipped: list[str] = []
    groups = collect_runs(paths, skipped)
    if test_seed is not None:
        from curriculum.evaluate import TEST_SEED

        if test_seed < TEST_SEED:
            raise ReportError(
                f"--test-seed {test_seed} is below {TEST_SEED}: tracks there are training "
                "(below 1e9) or evaluation tracks, which chose the weights"
            )
        for run in (r for runs in groups.values() for r in runs):
            run.test_seed = test_seed
    for line in skipped:
        console.print(f"[yellow]left out:[/yellow] {escape(line)}", highlight=False, soft_wrap=True)
    _check_writable(out)

    table = final_table(groups, table_reps)
    seeds = group_test_tracks(groups)
    controllers = controller_rows(groups, out, seeds)
    figures = []
    for m in metrics:
        png = learning_curves(groups, m, out / f"{m}.png", curve_reps)
        if png is None:
            skipped.append(f"learning curve of {m}: no run logged eval/{m}")
        else:
            figures.append((m, png))

    from importlib.metadata import version

    cmd = command or "curriculum report " + " ".join(map(str, paths))
    lines = [
        f"# Report: {', '.join(groups)}",
        "",
        f"- machine: {_machine()}",
        f"- date: {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}",
        f"- command: `{cmd}`",
        f"- intervals: 95% stratified percentile bootstrap over seeds (rliable "
        f"{version('rliable')}), {table_reps:,} replications for the tables, {curve_reps:,} "
        f"per learning curve, `numpy.random.RandomState({BOOTSTRAP_SEED})`; none where fewer "
        f"than {MIN_INTERVAL_SEEDS} seeds have a value (the seeds column says how many); "
        + COVERAGE_NOTE,
        "",
        "| group | algorithm | stages | seeds | test tracks | runs | stopped |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, runs in groups.items():
        algo = runs[0].algo or "TD3 (`curriculum run`)"
        tracks = seeds[label]
        stopped = ", ".join(
            f"{r.seed}{STOPPED} (in {r.stopped_in or '?'})" for r in runs if r.status == "stopped"
        )
        lines.append(
            f"| {label} | {algo} | {', '.join(stage_summary(runs[0].config))} | "
            f"{', '.join(str(r.seed) for r in runs)} | "
            f"{tracks[0]}..{tracks[-1]} ({len(tracks)}) | "
            + ", ".join(f"`{r.run_dir}`" for r in runs)
            + f" | {stopped or '-'} |"
        )
    lines += [
        "",
        "## Final policies on the held-out test tracks",
        "",
        "Each run's final policy (`final_test*.json`) on tracks nothing trained on or chose "
        'weights with. IQM: interquartile mean over seeds; seeds: how many ("2 of 3": '
        "those with a value); a lap time only where every lap was completed, else DNF with "
        "the count; the classical controllers drive the same tracks once (deterministic, no "
        "interval).",
        "",
    ]
    for m, summaries in table.items():
        if m == STEPS:
            continue
        beside = {r: v for s in summaries for r, v in controllers[s.label].items()}
        lines += [metric_markdown(m, summaries, beside), ""]
    lines += [
        "## Against the last stage's criteria and the classical rows",
        "",
        "Each final policy on the test tracks against the criteria its last stage chose "
        "weights by (on the evaluation tracks); metrics the test does not measure are left out.",
        "",
        *criteria_markdown(groups),
        "",
    ]
    laps = table.get("mean_lap_time_s", [])
    if laps:
        lines += [*lap_markdown(laps, controllers), ""]
    lines += ["## What each run cost", ""]
    if any("started_from" in r.state for runs in groups.values() for r in runs):
        lines += [
            "A run started at a stage from another run's checkpoint (`curriculum run "
            "--from-stage S --init CHECKPOINT`) counts the env steps and wall time that run "
            "had spent by the end of the checkpoint's stage (state.json's `started_from`); "
            "where that run did not record its wall time there (`elapsed_at: checkpoint`), "
            "the time at the checkpoint, which reads low where the stage handed over earlier "
            "weights than its last.",
            "",
        ]
    lines += cost_table(groups, table_reps)
    lines += [
        "## How each stage ended",
        "",
        "A stage ends on its criteria (promoted) or on its budget (`max_steps`); the run's "
        "`state.json` says which, with the reason.",
        "",
        *stage_ends_markdown(groups),
        "",
    ]
    note = (
        f"Env steps until an evaluation (the run's evaluation tracks, from "
        f"{next(iter(groups.values()))[0].config.eval.seed}) first reached reward per step >= "
        f"{REWARD_THRESHOLD} with no episode off road. A seed that never did counts as the "
        "env steps it trained, a lower bound (>=)."
    )
    if table[STEPS]:
        lines += [metric_markdown(STEPS, table[STEPS], {}, note), ""]
    if figures:
        lines += ["## Learning curves", ""]
        lines += [
            "Evaluations during training (the runs' evaluation tracks), each seed "
            "interpolated onto a common grid of env steps up to the shortest seed's last "
            "evaluation: the median over seeds, and its 95% bootstrap band (seeds resampled).",
            "",
        ]
        for m, png in figures:
            lines += [f"![{METRIC_INFO[m][0]} against env steps]({png.name})", ""]
    if skipped:
        lines += ["Left out:", ""] + [f"- {s}" for s in skipped] + [""]
    report = out / "report.md"
    report.write_text("\n".join(lines))
    return report
