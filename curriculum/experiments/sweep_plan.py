"""The sweep's plan: ``--seeds``, ``--set`` and ``--ablate`` parsed, expanded into one
:class:`SweepTask` per (learner, override combination, ablation, seed) with its config
validated, and ``sweep.json`` written.

Imports no Ray and trains nothing: ``curriculum sweep`` checks every config before a task starts.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from curriculum.checkpoint import write_json
from curriculum.config import ConfigError, RunConfig, parse_config, read_yaml
from curriculum.experiments.ablation import Ablation, AblationError, ablate, parse_ablation

TD3 = "td3"
"""This project's learner: the config run by curriculum.runner.Run."""
PEERS_HINT = 'pip install -e ".[peers]"'
MANIFEST = "sweep.json"
"""The sweep directory's list of tasks and their labels, which ``curriculum report`` reads."""
MAX_SEEDS = 1000
"""Most seeds one sweep takes: each is a training run, and a range is counted before it is
expanded, so ``--seeds 0-1000000000`` is refused at once instead of filling the memory."""


class SweepError(Exception):
    """A sweep that cannot be planned or run; the message says why and what to do."""


# ------------------------------------------------------------------ parsing
def parse_seeds(text: str) -> list[int]:
    """``"0-9"``, ``"0,3,5"`` or ``"0-4,7"`` -> seeds in that order, duplicates dropped."""
    ranges: list[tuple[int, int]] = []
    for part in text.replace(" ", "").split(","):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if m is None or (m[2] is not None and int(m[2]) < int(m[1])):
            raise SweepError(
                f"--seeds {text!r}: expected seeds and ascending ranges of non-negative "
                "integers, e.g. 0-9, 0,3,5 or 0-4,7"
            )
        ranges.append((int(m[1]), int(m[2] if m[2] is not None else m[1])))
    count = sum(last - first + 1 for first, last in ranges)  # before expanding any range
    if count > MAX_SEEDS:
        raise SweepError(
            f"--seeds {text!r}: {count:,} seeds, more than the {MAX_SEEDS:,} one sweep takes "
            "(each seed is a training run); give fewer"
        )
    return list(dict.fromkeys(s for first, last in ranges for s in range(first, last + 1)))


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
    """A value as it appears in a label: 0.97, true, null, [0,150], strings as they are, a
    mapping as [key=value,...] (``{weights: best, confirm_episodes: 10}`` ->
    ``[weights=best,confirm_episodes=10]``)."""

    def plain(v: Any) -> str:
        if isinstance(v, dict):
            return "[" + ",".join(f"{k}={plain(x)}" for k, x in v.items()) + "]"
        if isinstance(v, list | tuple):
            return "[" + ",".join(plain(x) for x in v) + "]"
        return v if isinstance(v, str) else json.dumps(v)

    return re.sub(r"[^A-Za-z0-9._,=+\-\[\]]", "_", plain(value))  # safe in a directory name


def with_overrides(
    raw: dict[str, Any], overrides: Mapping[str, Any], path: str | Path
) -> tuple[dict[str, Any], str]:
    """A copy of the raw config mapping ``raw`` (read from ``path``) with each dotted override
    set (set_path), and the source its errors name: ``<path> with --set key=value ...``."""
    shown = " ".join(f"{k}={_value_text(v)}" for k, v in overrides.items())
    source = f"{path} with --set {shown}" if overrides else str(path)
    data = copy.deepcopy(raw)
    for key, value in overrides.items():
        set_path(data, key, value, source)
    return data, source


# ------------------------------------------------------------------ planning
@dataclass(frozen=True)
class SweepTask:
    """One training run of a sweep: a learner on a resolved config with one seed."""

    label: str
    """Config name, ``-key=value`` per override, ``-<ablation>`` for a variant (its config's
    name is ``<name>-<ablation>``), ``-<algo>`` for a peer; groups seeds."""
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
    ablation: str | None = None
    """The ``--ablate`` of this variant (``drop:sampled_speed``), None for the config itself."""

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
            "ablation": self.ablation,
            "stages": [s.name for s in self.config.stages],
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
    ablations: Sequence[str | Ablation] = (),
) -> list[SweepTask]:
    """Every (algo, override combination, ablation, seed) of a sweep, each config validated.

    Args:
        config_path: the YAML run config.
        seeds: training seeds (each task's ``config.seed``).
        sets: ``["agent.gamma=0.97,0.99", ...]`` (as ``--set``) or ``{"agent.gamma": [0.97,
            0.99]}``; the grid is the product over keys.
        algos: ``td3`` (this project's learner) and/or peer names (``sb3_td3``, ...).
        sweep_dir: default ``sweeps/<config name>``.
        ablations: ``["drop:sampled_speed", "last-alone", "scale:fixed_speed=0.5"]`` (as
            ``--ablate``; curriculum.experiments.ablation): each a variant of every override
            combination, beside the config itself; applied after the ``--set`` values, whose
            stage indices are the config file's.

    Raises:
        ConfigError: a missing or invalid config, an override it does not allow (named), or
            an ablation that cannot run as configured (with the reason).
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
        if key == "seed":  # plan_sweep sets each task's seed from ``seeds``, over any override
            raise SweepError(
                f"--set seed={','.join(map(str, values))}: the training seeds come from "
                "--seeds, which would override it; pass --seeds instead"
            )
        if key in grid:
            raise SweepError(f"--set {key} is given twice; put every value in one --set")
        grid[key] = list(values)
    try:
        variants = [a if isinstance(a, Ablation) else parse_ablation(a) for a in ablations]
    except AblationError as e:
        raise SweepError(str(e)) from None
    texts = [a.text for a in variants]
    repeated = sorted({t for t in texts if texts.count(t) > 1})
    if repeated:
        raise SweepError(f"--ablate {', '.join(repeated)} is given twice; give each once")
    root = Path(sweep_dir) if sweep_dir is not None else Path("sweeps") / base.name
    root = root.resolve()

    tasks: list[SweepTask] = []
    for combo in itertools.product(*grid.values()):
        overrides = dict(zip(grid, combo, strict=True))
        full, source = with_overrides(raw, overrides, path)
        parse_config(full, source)
        parts = "".join(f"-{k}={_value_text(v)}" for k, v in overrides.items())
        for variant in [None, *variants]:
            data = full if variant is None else ablate(full, variant, source)
            # The ablation after the --set values, in the order they are applied.
            variant_part = "" if variant is None else f"-{variant.suffix}"
            for algo in algos:
                label = base.name + parts + variant_part + ("" if algo == TD3 else f"-{algo}")
                for seed in dict.fromkeys(seeds):
                    seeded = parse_config({**data, "seed": seed}, source)
                    tasks.append(
                        SweepTask(
                            label,
                            algo,
                            seed,
                            overrides,
                            seeded,
                            str(path.resolve()),
                            root,
                            variant.text if variant else None,
                        )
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
        out = root / MANIFEST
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
