import os
from pathlib import Path

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # headless pygame for render tests

import tasks  # noqa: E402,F401  (registers PathFollowing-v0)

ARTIFACTS = Path(__file__).resolve().parents[2] / "shared" / "paper_artifacts"


@pytest.fixture(scope="session")
def artifacts() -> Path:
    path = Path(os.environ.get("PAPER_ARTIFACTS", ARTIFACTS))
    if not path.is_dir():
        pytest.fail(f"paper artifacts not found at {path}; set PAPER_ARTIFACTS")
    return path
