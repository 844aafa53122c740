"""The run directory's lock and files (issue 46, cases 5 and 12): one lock whatever the path
typed, no lock file left behind, files written with the user's umask."""

from __future__ import annotations

import os
import stat
import threading
import time

import pytest

from curriculum.checkpoint import save_checkpoint, write_json
from curriculum.run_dir import RunDir, RunDirLocked, run_lock


def test_one_lock_whatever_the_path_typed(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    (run_dir / "checkpoints").mkdir(parents=True)
    (tmp_path / "link").symlink_to(run_dir)
    monkeypatch.chdir(tmp_path)
    aliases = [tmp_path / "link", run_dir / "checkpoints" / "..", "run", "./run/"]
    assert {RunDir(p).lock for p in aliases} == {RunDir(run_dir).lock}
    with run_lock(run_dir):
        for alias in aliases:
            with pytest.raises(RunDirLocked), run_lock(alias, wait=False):
                pass


def test_the_lock_file_goes_with_its_holder(tmp_path):
    run_dir = tmp_path / "run"
    lock = RunDir(run_dir).lock
    with run_lock(run_dir):
        assert lock.is_file()
    assert not lock.exists()
    with pytest.raises(RuntimeError), run_lock(run_dir):
        raise RuntimeError("a failed run")
    assert not lock.exists()


def test_a_waiter_holds_the_lock_its_holder_removed(tmp_path):
    # The holder deletes the lock file as it lets go; a process already waiting on it must
    # then hold the lock of the path, not of the deleted file, so a third is still refused.
    run_dir = tmp_path / "run"
    taken, release = threading.Event(), threading.Event()

    def waiter():
        with run_lock(run_dir):
            taken.set()
            release.wait(30)

    with run_lock(run_dir):
        thread = threading.Thread(target=waiter)
        thread.start()
        time.sleep(0.3)  # the waiter is blocked in flock on the file about to be deleted
    assert taken.wait(30)
    try:
        with pytest.raises(RunDirLocked), run_lock(run_dir, wait=False):
            pass
    finally:
        release.set()
        thread.join(30)
    assert not RunDir(run_dir).lock.exists()


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_written_files_honour_the_umask(tmp_path, umask, mode):
    before = os.umask(umask)
    try:
        write_json(tmp_path / "state.json", {"a": 1})
        save_checkpoint(tmp_path / "latest.pt", {"a": 1})
    finally:
        os.umask(before)
    for name in ("state.json", "latest.pt"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode, name
