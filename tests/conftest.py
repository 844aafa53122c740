"""Shared fixtures: the step-by-step traces, the authors' published actors, the smoke config."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # headless pygame for render tests

from run_helpers import SMOKE, crash_in_first_iteration, crashed_run  # noqa: E402

import tasks  # noqa: E402,F401  (registers PathFollowing-v0)
from curriculum.config import RunConfig, load_config, parse_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"  # described in tests/data/README.md
ACTORS_DIR = "PAPER_ACTORS_DIR"
ACTORS_REQUIRED = "PAPER_ACTORS_REQUIRED"
ACTOR_FILES = ("fixed_speed_actor.pth", "sampled_speed_actor.pth", "acceleration_actor.pth")


@pytest.fixture(scope="session")
def traces_dir() -> Path:
    """The folder of the step-by-step traces (``paper_env_traces.json`` and ``.npz``)."""
    return DATA


@pytest.fixture(scope="session")
def paper_actors() -> Path:
    """The folder of the authors' published actors, named by ``PAPER_ACTORS_DIR``.

    They are not in the repository (tests/data/README.md says why): without the variable or
    the files the test is skipped, or fails where ``PAPER_ACTORS_REQUIRED=1`` (CI)."""
    folder = os.environ.get(ACTORS_DIR)
    if not folder:
        problem = f"{ACTORS_DIR} is not set"
    else:
        missing = [name for name in ACTOR_FILES if not (Path(folder) / name).is_file()]
        if not missing:
            return Path(folder)
        problem = f"{ACTORS_DIR}={folder} lacks {', '.join(missing)}"
    reason = f"the authors' published actors are not in the repository and {problem}"
    if os.environ.get(ACTORS_REQUIRED) == "1":
        pytest.fail(f"{reason} ({ACTORS_REQUIRED}=1)")
    pytest.skip(reason)


class SmokeConfig:
    """configs/smoke.yaml, whole or cut to some of its stages; every call returns a fresh
    copy, free to edit."""

    path = ROOT / "configs" / "smoke.yaml"

    def data(self, stages: int | slice | None = None, **stage: Any) -> dict[str, Any]:
        """The config as a plain mapping (the YAML, unvalidated).

        Args:
            stages: keep only these stages: an int ``n`` keeps the first ``n``, a slice
                those it selects; None keeps all.
            **stage: keys set on every stage kept (e.g. ``max_steps=300``).
        """
        data = yaml.safe_load(self.path.read_text())
        if stages is not None:
            cut = slice(stages) if isinstance(stages, int) else stages
            data["stages"] = data["stages"][cut]
        for kept in data["stages"]:
            kept.update(stage)
        return data

    def config(self, stages: int | slice | None = None, **stage: Any) -> RunConfig:
        """:meth:`data`, validated."""
        return parse_config(self.data(stages, **stage), str(self.path))

    def write(self, path: Path, stages: int | slice | None = None, **stage: Any) -> Path:
        """:meth:`data` written to ``path`` as YAML (for the command line); returns ``path``."""
        path.write_text(yaml.safe_dump(self.data(stages, **stage), sort_keys=False))
        return path


@pytest.fixture(scope="session")
def smoke() -> SmokeConfig:
    """configs/smoke.yaml: ``smoke.path``, ``smoke.data(...)``, ``smoke.config(...)``,
    ``smoke.write(...)``, each whole or cut to some of its stages."""
    return SmokeConfig()


@pytest.fixture
def smoke_stage_checkpoint(tmp_path):
    """checkpoints/fixed_speed.pt of a smoke run stopped in sampled_speed's first iteration."""
    source = tmp_path / "source"
    crashed_run(load_config(SMOKE), source, crash_in_first_iteration("sampled_speed"))
    return source / "checkpoints" / "fixed_speed.pt"


@pytest.fixture
def one_thread():
    """Small nets gain nothing from intra-op threads, and lose a lot when the cores are busy."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
