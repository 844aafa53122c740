"""``curriculum export``: a checkpoint's deterministic policy as a TorchScript and an ONNX file
that map an observation to the action the car receives, a sidecar that says what goes in and
comes out (curriculum/export_layout.py), and the check that the files act as the checkpoint's
policy on observations from real episodes. Reading an export back is curriculum/exported.py.

Folded into the graph, as ``TD3.evaluate_act`` and the env apply them: the actor (its mirror
symmetry included), the tanh's map onto the action box, the env's clip to the box, and 0 for
the actions the car does not take from the policy (gas and brake at a forced wheel speed, or
masked for the speed controller). A speed controller and the speed-command filter depend on
more than the observation (a target speed, the last target); the sidecar's
``after_the_graph`` says what a receiver applies, and the evaluation of an export applies the
stage's own env wrappers, as the checkpoint's evaluation does.
"""

from __future__ import annotations

import copy
import hashlib
import importlib.util
import logging
import os
import subprocess
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from agents.symmetric import MirrorSymmetric
from agents.td3 import TD3
from curriculum.checkpoint import atomic_rename, write_json
from curriculum.evaluate import TEST_SEED, Checkpoint
from curriculum.export_layout import (
    ACTIONS,
    action_layout,
    action_roles,
    after_the_graph,
    observation_layout,
)
from curriculum.exported import FILES, RUNTIMES, SIDECAR, SIDECAR_FORMAT, MissingRuntime
from curriculum.stage_env import stage_env_fn
from tasks.evaluation import Policy, evaluate

FORMATS = tuple(FILES)
TOLERANCE = 1e-5
"""Largest difference from the checkpoint's action the check accepts, per action component."""
CHECK_OBSERVATIONS = 10_000
EXPORT_HINT = 'pip install -e ".[export]"'
ROOT = Path(__file__).resolve().parents[1]


def missing_exporter(formats: Sequence[str]) -> str | None:
    """One line naming what to install where a format's exporter is missing; None if none is."""
    if "onnx" not in formats:
        return None
    missing = [name for name in ("onnx", "onnxscript") if importlib.util.find_spec(name) is None]
    if not missing:
        return None
    return (
        f"ONNX export needs {' and '.join(missing)} (torch's exporter), the export extra: "
        f"{EXPORT_HINT}; or export --format torchscript alone"
    )


class _SlicedMirror(nn.Module):
    """MirrorSymmetric's forward with the stacked batch split by slices: the same values, and
    torch's ONNX exporter keeps the batch dimension dynamic (chunk fixes it to the example's)."""

    def __init__(self, mirror: MirrorSymmetric) -> None:
        super().__init__()
        self.net = mirror.net
        self.register_buffer("in_sign", mirror.in_sign.clone())
        self.register_buffer("out_sign", mirror.out_sign.clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = x.shape[0]
        y = self.net(torch.cat([x, x * self.in_sign]))
        return (y[:n] + self.out_sign * y[n:]) / 2


def _exportable(module: nn.Module) -> nn.Module:
    """A CPU copy of ``module`` with each MirrorSymmetric in it made a _SlicedMirror."""

    def sliced(m: nn.Module) -> nn.Module:
        if isinstance(m, MirrorSymmetric):
            return _SlicedMirror(m)
        for name, child in m.named_children():
            setattr(m, name, sliced(child))
        return m

    return sliced(copy.deepcopy(module).cpu())


class ExportedActor(nn.Module):
    """The policy as the car receives it: observations (B, obs_dim) float32 -> actions
    (B, act_dim) float32, ``centre + half_range * actor(obs)`` (TD3.evaluate_act), clipped to
    the env's action box ``[low, high]``, times ``keep`` (1 where the policy drives, else 0)."""

    def __init__(self, agent: TD3, keep: Sequence[bool]) -> None:
        super().__init__()
        judged = agent.actor_average is not None and agent.average_judged
        self.actor = _exportable(agent.actor_average if judged else agent.actor).eval()
        self.register_buffer("centre", agent.centre.detach().cpu().clone())
        self.register_buffer("half_range", agent.half_range.detach().cpu().clone())
        self.register_buffer("low", agent.action_low.detach().cpu().clone())
        self.register_buffer("high", agent.action_high.detach().cpu().clone())
        self.register_buffer("keep", torch.tensor([float(k) for k in keep]))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        action = self.centre + self.half_range * self.actor(obs)
        return torch.minimum(torch.maximum(action, self.low), self.high) * self.keep


def driven(checkpoint: Checkpoint, act_dim: int) -> list[bool]:
    """Per action, whether the car takes it from the policy (action_roles)."""
    roles = action_roles(checkpoint.stage, act_dim)
    return [roles[name] in ("policy", "speed_command") for name in ACTIONS[:act_dim]]


def reference_policy(agent: TD3, keep: Sequence[bool]) -> Policy:
    """The checkpoint's policy with what the export folds in, in numpy: ``evaluate_act``
    clipped to the action box and 0 where ``keep`` is False; (n, obs_dim) -> (n, act_dim)."""
    low, high = agent.action_low.cpu().numpy(), agent.action_high.cpu().numpy()
    mask = np.asarray(keep, dtype=np.float64)

    def policy(obs: np.ndarray) -> np.ndarray:
        return np.clip(agent.evaluate_act(obs), low, high) * mask

    return policy


def _quiet_onnx_export(module: nn.Module, example: torch.Tensor) -> bytes:
    """torch's ONNX exporter (torch.export, then onnxscript) on ``module``, batch dimension
    dynamic; its progress lines and warnings are not the user's concern."""
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                module,
                (example,),
                input_names=["obs"],
                output_names=["action"],
                dynamic_shapes={"obs": {0: torch.export.Dim("batch")}},
                dynamo=True,
                verbose=False,
            )
    finally:
        log.setLevel(level)
    return program.model_proto.SerializeToString()


def _opset(model: bytes) -> int | None:
    """The ONNX model's default-domain opset: the oldest runtime that can load it."""
    import onnx

    proto = onnx.load_model_from_string(model)
    return next((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), None)


def _save_torchscript(module: nn.Module, path: Path) -> None:
    # torch 2.13 deprecates TorchScript for torch.export, but TorchScript is what C++ (libtorch)
    # and many robot stacks load; its warning is not the user's to act on.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(torch.jit.script(module), str(path))


def _write(path: Path, write: Callable[[Path], None]) -> None:
    """``write`` to a temporary file beside ``path``, then rename it over ``path``."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        atomic_rename(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _commit() -> dict[str, Any]:
    """The git commit of the code exporting (a checkpoint records none of its own)."""

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": dirty}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def episode_observations(
    policy: Policy, env_fn: Callable, count: int, first: int = TEST_SEED
) -> tuple[np.ndarray, list[int]]:
    """``count`` observations, (count, obs_dim) float32, from episodes ``policy`` drives on
    the tracks from ``first``, in track then step order; and the tracks driven. Ten tracks
    side by side first, then as many as the steps still wanted take at their rate so far."""
    seen: list[np.ndarray] = []
    tracks: list[int] = []
    total, batch = 0, 10
    while total < count:
        steps: list[np.ndarray] = []

        def recording(obs: np.ndarray, steps: list = steps) -> np.ndarray:
            steps.append(np.array(obs, copy=True))
            return policy(obs)

        seeds = list(range(first + len(tracks), first + len(tracks) + batch))
        episodes = evaluate(recording, seeds, env_fn)
        stacked = np.stack(steps)  # (calls, batch, obs_dim); a row is stepped while it runs
        for k, episode in enumerate(episodes):
            seen.append(stacked[: len(episode.reward), k])
            total += len(episode.reward)
        tracks.extend(seeds)
        per_track = total / len(tracks)
        batch = int(min(100, max(1, np.ceil((count - total) / per_track))))
    return np.concatenate(seen)[:count], tracks


def check_export(
    agent: TD3,
    keep: Sequence[bool],
    files: dict[str, Path],
    env_fn: Callable,
    count: int = CHECK_OBSERVATIONS,
) -> dict[str, Any]:
    """The exported files' largest difference from the checkpoint's policy (reference_policy)
    on ``count`` observations from its own episodes on the test tracks, every observation fed
    at once and one at a time; None for a format whose runtime is missing."""
    reference = reference_policy(agent, keep)
    obs, tracks = episode_observations(agent.evaluate_act, env_fn, count)
    expected = reference(obs)
    diffs: dict[str, dict[str, float] | None] = {}
    for fmt, path in files.items():
        try:
            run = RUNTIMES[fmt](path)
        except MissingRuntime:
            diffs[fmt] = None
            continue
        batched = run(obs)
        single = np.concatenate([run(obs[i : i + 1]) for i in range(len(obs))])
        diffs[fmt] = {
            "all_at_once": float(np.abs(batched - expected).max()),
            "one_at_a_time": float(np.abs(single - expected).max()),
        }
    return {
        "observations": len(obs),
        "tracks": [tracks[0], tracks[-1]],
        "max_abs_diff": diffs,
        "tolerance": TOLERANCE,
        "against": "the checkpoint's TD3.evaluate_act, clipped to the action box and 0 where "
        "the car does not take the policy's action",
    }


def export_checkpoint(
    checkpoint: Checkpoint,
    out: str | Path,
    formats: Sequence[str] = FORMATS,
    best: bool = False,
    check: int = CHECK_OBSERVATIONS,
) -> dict[str, Any]:
    """Write ``checkpoint``'s policy into ``out`` in ``formats`` with the sidecar policy.json,
    checked on ``check`` observations (0: unchecked); returns the sidecar. Model files of
    formats not exported are removed, so the sidecar describes every one left."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(checkpoint.config.torch_threads)  # as its run: small nets, few cores
    agent = checkpoint.agent()
    evaluated = checkpoint.stage.evaluated()
    env_fn = stage_env_fn(evaluated, checkpoint.config.layout)
    env = env_fn()
    names, task = list(env.unwrapped.obs_names), env.unwrapped.config
    obs_sign, act_sign = (np.asarray(m).tolist() for m in env.unwrapped.mirror_signs)
    env.close()
    keep = driven(checkpoint, agent.act_dim)
    module = ExportedActor(agent, keep).eval()
    example = torch.zeros(2, agent.obs_dim)
    files, opset = {}, None
    for fmt in formats:
        path = out / FILES[fmt]
        if fmt == "torchscript":
            _write(path, lambda p: _save_torchscript(module, p))
        else:
            data = _quiet_onnx_export(module, example)
            _write(path, lambda p, data=data: p.write_bytes(data))
            opset = _opset(data)
        files[fmt] = path
    for fmt in set(FORMATS) - set(formats):
        (out / FILES[fmt]).unlink(missing_ok=True)
    mirror = checkpoint.config.agent.mirror_symmetry
    evaluation = checkpoint.payload.get("last_eval") or {}  # the evaluation that chose it
    sidecar = {
        "format": SIDECAR_FORMAT,
        "files": {fmt: path.name for fmt, path in files.items()},
        "input": {"name": "obs", "shape": ["batch", agent.obs_dim], "dtype": "float32"},
        "output": {"name": "action", "shape": ["batch", agent.act_dim], "dtype": "float32"},
        "onnx_opset": opset,
        "observation": observation_layout(task, names),
        "reference_point": f"the centre-line point of segment_rule {task.segment_rule!r} "
        "(docs/reference.md#the-nearest-segment-rule)",
        "lookahead": list(task.lookahead),
        "action": action_layout(checkpoint.stage, agent.act_dim),
        "masked": [n for n, m in zip(ACTIONS, checkpoint.stage.masked, strict=False) if m],
        "after_the_graph": after_the_graph(evaluated),
        "folded_in": [
            *(
                [
                    "mirror symmetry (agents/symmetric.py): (f(x) + s_a * f(s_o * x)) / 2 "
                    f"before the tanh, s_o = {obs_sign}, s_a = {act_sign}"
                ]
                if mirror != "none"
                else []
            ),
            "tanh output u onto the action box: centre + half_range * u",
            "clip to the action box",
            "0 for actions the car does not take from the policy (driven_by unused or "
            "speed_controller)",
        ],
        "source": {
            "checkpoint": str(checkpoint.path.resolve()),
            "sha256": _sha256(checkpoint.path),
            "stage": checkpoint.stage.name,
            "kind": checkpoint.stage.kind,
            "best": best,
            "evaluated_at_env_steps": evaluation.get("env_steps"),
            **_commit(),
            "torch": torch.__version__,
            "config": checkpoint.config.model_dump(mode="json"),
        },
    }
    if check:
        sidecar["check"] = check_export(agent, keep, files, env_fn, check)
    write_json(out / SIDECAR, sidecar)
    return sidecar
