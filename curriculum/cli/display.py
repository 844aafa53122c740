"""What ``curriculum run``, ``resume``, ``peer`` and ``eval`` print: a progress bar per stage,
and a stage's metrics beside the paper's published row."""

from __future__ import annotations

from typing import Any

from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from curriculum.experiments.console import cell, console, stdout
from tasks.metrics import LAP_TIME_KEYS, dnf

PAPER_TABLES = {  # docs/reference.md, "Published numbers"
    "fixed_speed": ("Table 1", [0.010, 18698.4, 9.917, 63.40, 0.179]),
    "sampled_speed": ("Table 2", [0.084, 16810.1, 9.784, 58.07, 0.585]),
    "full_acceleration": ("Table 3", [0.433, 12449.6, 15.201, 42.89, 1.502]),
}


def fail(message: str, code: int = 2) -> int:
    """Print ``message`` as one error line on stderr; returns ``code``, the exit status."""
    # The message is text, not rich markup: ".[video]" in an install hint must print as it is.
    console.print(f"[red]error:[/red] {escape(message)}", highlight=False, soft_wrap=True)
    return code


ROWS = [
    ("Variance of CTE", "cte_variance", "{:.3f}"),
    ("Average reward", "avg_reward", "{:.1f}"),
    ("Average reward per timestep", "avg_reward_per_step", "{:.3f}"),
    ("Average tile reward", "avg_tile_reward", "{:.2f}"),
    ("Average CTE", "avg_cte", "{:.3f}"),
    ("Largest CTE (off road beyond 7)", "max_cte", "{:.2f}"),
    ("Lap completion rate", "lap_completion_rate", "{:.0%}"),
    ("Off-road episodes", "off_road_episodes", "{}"),
    ("Stalled episodes", "stalled_episodes", "{}"),
    ("Mean speed (world units/s)", "mean_speed", "{:.2f}"),
    # Lap times only where every lap was completed, else DNF (laps completed/episodes).
    ("Mean lap time (s)", "mean_lap_time_s", "{:.2f}"),
    ("Median lap time (s)", "median_lap_time_s", "{:.2f}"),
    ("Fastest lap (s)", "min_lap_time_s", "{:.2f}"),
    ("Slowest lap (s)", "max_lap_time_s", "{:.2f}"),
]


class RunProgress:
    """A rich progress bar per stage, fed by Run's progress callback."""

    def __init__(self) -> None:
        self.bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            TextColumn("left ~{task.fields[left]}"),
            console=console,
        )
        self.task = None
        self.stage = None

    def __call__(self, info: dict[str, Any]) -> None:
        label = f"{info['stage']} ({info['stage_index'] + 1}/{info['stages']})"
        if info["stage"] != self.stage:
            if self.task is not None:
                self.bar.stop_task(self.task)
            self.task = self.bar.add_task(label, total=info["stage_budget"], info="", left="?")
            self.stage = info["stage"]
        parts = [f"ep {info['episodes']}"]
        if info["recent_return"] is not None:
            parts.append(f"return {info['recent_return']:.0f}")
        if info["last_eval"]:
            ev = info["last_eval"]
            parts.append(
                f"eval r/step {ev['avg_reward_per_step']:.3f} CTE {ev['avg_cte']:.3f} "
                f"off-road {ev['off_road_episodes']}"
            )
        done = info["stage_steps"]
        rate = info["env_steps"] / max(info["elapsed_s"], 1e-9)
        left = (info["stage_budget"] - done) / rate if rate > 0 else 0
        self.bar.update(
            self.task,
            completed=min(done, info["stage_budget"]),
            info="  ".join(parts),
            left=f"{left / 60:.1f} min (stage budget)",
        )


def print_table(metrics: dict[str, Any], kind: str, title: str) -> None:
    """The paper's five metrics and the extras, beside the paper's published row."""
    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    paper = PAPER_TABLES.get(kind)
    if paper:
        table.add_column(f"paper, {paper[0]}", justify="right")
    for k, (label, key, fmt) in enumerate(ROWS):
        value = metrics.get(key)
        shown = dnf(metrics) if value is None and key in LAP_TIME_KEYS else cell(value, fmt)
        cells = [label, shown]
        if paper:
            cells.append(fmt.format(paper[1][k]) if k < len(paper[1]) else "")
        table.add_row(*cells)
    stdout().print(table)
