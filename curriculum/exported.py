"""Reading a policy ``curriculum export`` wrote: its sidecar, and a runtime that drives its
ONNX file (onnxruntime) or TorchScript file (torch) as a batched policy, so the evaluation
(tasks.evaluation.evaluate, ``curriculum eval``) scores it on the tracks and metrics its
checkpoint was scored on. The writing side is curriculum/export.py."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from curriculum.config import RunConfig, parse_config
from tasks.evaluation import Policy

SIDECAR = "policy.json"
"""The sidecar's name in an export directory: layouts, what follows the graph, the source."""
FILES = {"torchscript": "policy.pt", "onnx": "policy.onnx"}
"""Each format's model file in an export directory."""
SIDECAR_FORMAT = 1
"""The sidecar's layout version (``format`` in it)."""
ONNX_RUNTIME_HINT = 'pip install onnxruntime (it is in the dev extra: pip install -e ".[dev]")'


class MissingRuntime(ImportError):
    """A package an exported format needs is not installed; the message says what to install."""


def export_sidecar(target: str | Path) -> Path | None:
    """The sidecar of ``target`` where it is an export: a directory holding policy.json, an
    .onnx file, or a model file its directory's policy.json lists. None otherwise (a run
    directory, a checkpoint)."""
    target = Path(target)
    if target.is_dir():
        sidecar = target / SIDECAR
        return sidecar if sidecar.is_file() else None
    sidecar = target.parent / SIDECAR
    if target.suffix == ".onnx":
        return sidecar
    if sidecar.is_file():
        try:
            files = json.loads(sidecar.read_text()).get("files", {})
        except (ValueError, AttributeError):
            return None
        if target.name in files.values():
            return sidecar
    return None


class OnnxPolicy:
    """An exported ONNX policy on onnxruntime's CPU provider, one thread:
    observations (n, obs_dim) -> actions (n, act_dim) float64."""

    def __init__(self, path: str | Path) -> None:
        try:
            import onnxruntime as ort
        except ImportError:
            raise MissingRuntime(f"running {path} needs onnxruntime: {ONNX_RUNTIME_HINT}") from None
        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.input = self.session.get_inputs()[0].name

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        feed = {self.input: np.asarray(obs, dtype=np.float32)}
        return self.session.run(None, feed)[0].astype(np.float64)


class TorchScriptPolicy:
    """An exported TorchScript policy on the CPU: observations (n, obs_dim) -> actions
    (n, act_dim) float64."""

    def __init__(self, path: str | Path) -> None:
        import warnings

        import torch

        with warnings.catch_warnings():  # torch 2.13 deprecates TorchScript; it still loads
            warnings.simplefilter("ignore", DeprecationWarning)
            self.module = torch.jit.load(str(path), map_location="cpu").eval()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            out = self.module(torch.as_tensor(np.asarray(obs, dtype=np.float32)))
        return out.numpy().astype(np.float64)


RUNTIMES = {"onnx": OnnxPolicy, "torchscript": TorchScriptPolicy}


@dataclass
class Exported:
    """An exported policy: its model file, format, runtime and sidecar."""

    path: Path
    format: str
    policy: Policy
    sidecar: dict[str, Any]

    @property
    def config(self) -> RunConfig:
        """The run config of the checkpoint it was exported from."""
        return parse_config(self.sidecar["source"]["config"], f"{self.path} (sidecar)")

    @property
    def stage(self) -> str:
        return self.sidecar["source"]["stage"]


def read_sidecar(path: str | Path) -> dict[str, Any]:
    """A sidecar's contents; ValueError in one line where it is not one of this version's."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no sidecar {path}: an exported policy needs its {SIDECAR}")
    try:
        sidecar = json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path} is not JSON: {e}") from None
    if not isinstance(sidecar, dict) or sidecar.get("format") != SIDECAR_FORMAT:
        raise ValueError(f"{path} is not a sidecar of this version (format {SIDECAR_FORMAT})")
    return sidecar


def open_export(target: str | Path, format: str | None = None) -> Exported:
    """The exported policy at ``target``: a model file, or an export directory, whose ONNX
    file is taken where it has one (``format`` picks). MissingRuntime names the package to
    install."""
    target = Path(target)
    sidecar_path = export_sidecar(target) or target / SIDECAR
    sidecar = read_sidecar(sidecar_path)
    files = sidecar.get("files", {})
    if target.is_dir():
        format = format or ("onnx" if "onnx" in files else "torchscript")
        if format not in files:
            raise ValueError(f"{target} holds no {format} export; it has {sorted(files)}")
        path = target / files[format]
    else:
        path = target
        format = next((f for f, name in files.items() if name == target.name), None)
        if format is None:
            raise ValueError(f"{sidecar_path} does not describe {target.name}")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the sidecar lists it, but it is missing")
    return Exported(path, format, RUNTIMES[format](path), sidecar)
