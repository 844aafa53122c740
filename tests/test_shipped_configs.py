"""Every config the repository ships parses: a key renamed in the models cannot leave a config
that README or docs/results.md tell users to run refused at its first command."""

from pathlib import Path

import pytest

from curriculum.config import load_config

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))


def test_the_configs_folder_is_found():
    assert {"full.yaml", "three_stage.yaml", "smoke.yaml"} <= {p.name for p in CONFIGS}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_a_shipped_config_parses(path):
    config = load_config(path)
    assert config.stages and config.name == path.stem
