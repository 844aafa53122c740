"""`curriculum resume` with a changed config, and a truncated latest.pt (issue 46, cases 3
and 12)."""

from __future__ import annotations

import pytest

from curriculum.checkpoint import load_checkpoint
from curriculum.cli import main
from curriculum.config import load_config
from curriculum.runner import Run


class Crash(BaseException):
    pass


@pytest.fixture
def crashed(tmp_path, smoke):
    """A smoke run (two stages) crashed after fixed_speed's first evaluation."""

    def progress(info):
        if info["last_eval"] is not None:
            raise Crash

    run = Run(smoke.config(2), tmp_path / "run", progress=progress)
    run.create()
    with pytest.raises(Crash):
        run.train()
    return tmp_path / "run"


def test_resume_force_rebuilds_the_run_from_the_given_config(tmp_path, monkeypatch, crashed, smoke):
    changed = tmp_path / "changed.yaml"
    smoke.write(changed, 2)
    changed.write_text(changed.read_text().replace("batch_size: 64", "batch_size: 32")
                       .replace("min_gradient_steps: 50", "min_gradient_steps: 70"))  # fmt: skip
    seen = []
    train = Run.train

    def spy(self):
        seen.append((self.trainer.config.batch_size, self.trainer.config.min_gradient_steps))
        return train(self)

    monkeypatch.setattr(Run, "train", spy)
    assert main(["resume", str(crashed), "--config", str(changed), "--force"]) == 0
    assert seen == [(32, 70)]  # the trainer trains with the given config
    assert load_config(crashed / "config.yaml") == load_config(changed)
    latest = load_checkpoint(crashed / "checkpoints" / "latest.pt")
    assert latest["config"]["agent"]["batch_size"] == 32 and latest["status"] == "finished"


def test_resume_force_refuses_another_observation_layout_in_one_line(
    tmp_path, capsys, crashed, smoke
):
    changed = smoke.write(tmp_path / "changed.yaml", 2)
    changed.write_text(changed.read_text().replace("- 20", "- 20\n  - 40"))
    assert len(load_config(changed).layout.lookahead) == 2
    before = (crashed / "config.yaml").read_text()
    latest = crashed / "checkpoints" / "latest.pt"
    saved = latest.read_bytes()
    assert main(["resume", str(crashed), "--config", str(changed), "--force"]) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1
    assert "observation" in err and "layout" in err
    assert (crashed / "config.yaml").read_text() == before and latest.read_bytes() == saved


def test_a_truncated_latest_checkpoint_says_what_remains(crashed, capsys):
    latest = crashed / "checkpoints" / "latest.pt"
    data = latest.read_bytes()
    latest.write_bytes(data[: len(data) // 2])
    assert main(["resume", str(crashed)]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "Traceback" not in err
    assert f"{latest} is truncated or damaged" in err
    assert "--overwrite" in err and "fixed_speed.best.pt" in err
