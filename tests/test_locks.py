"""The writer's lock (bench.storage.locks, issue 32 items 7 and 8): the four properties its docstring names, which
are why it is not filelock, and a check that the reason still holds (filelock's native lock leaves its file)."""

from __future__ import annotations

import fcntl
import subprocess
import sys

import pytest

from bench.storage import locks
from bench.storage.errors import RunFolderError
from bench.storage.locks import release_lock, writer_lock

LINKED = "is a symbolic link; calbench does not follow links for its lock and staging files; remove it"


def test_a_second_writer_is_refused_and_the_file_goes_with_the_lock(tmp_path):
    lock, target = tmp_path / ".run.lock", tmp_path / "run"
    first = writer_lock(lock, target)
    with pytest.raises(RunFolderError, match=f"another calbench process is writing {target} "):
        writer_lock(lock, target)  # a second holder in the same process too
    release_lock(first, lock)
    assert not lock.exists()
    again = writer_lock(lock, target)  # and the next writer takes the path afresh
    release_lock(again, lock)
    assert list(tmp_path.iterdir()) == []


def test_a_writer_in_another_process_is_refused_until_it_ends(tmp_path):
    lock, target = tmp_path / ".run.lock", tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", f"""
from pathlib import Path
from bench.storage.locks import writer_lock
writer_lock(Path({str(lock)!r}), Path({str(target)!r}))
print("held", flush=True)
input()
"""], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        with pytest.raises(RunFolderError, match="another calbench process is writing"):
            writer_lock(lock, target)
    finally:
        holder.kill()  # (4) a killed writer's flock goes with it; its file stays until the next writer ends
        holder.communicate()
    handle = writer_lock(lock, target)
    release_lock(handle, lock)
    assert not lock.exists()


@pytest.mark.parametrize("dangling", [False, True])
def test_a_lock_path_that_is_a_link_is_refused_and_its_target_untouched(tmp_path, dangling):
    target = tmp_path / "elsewhere" / "precious.txt"
    if not dangling:
        target.parent.mkdir()
        target.write_text("keep me")
    (tmp_path / ".run.lock").symlink_to(target)
    with pytest.raises(RunFolderError, match=LINKED):
        writer_lock(tmp_path / ".run.lock", tmp_path / "run")
    if dangling:
        assert not target.parent.exists()
    else:
        assert target.read_text() == "keep me"


def test_a_writer_that_opened_the_file_its_holder_removed_locks_the_path_afresh(tmp_path, monkeypatch):
    """The race of :func:`release_lock`: the second writer has opened the file when the holder removes it and lets go;
    its ``flock`` then succeeds on the removed file, which it sees and opens the path again, so it holds the lock on
    the file at the path (not a refusal, and never two holders on two files of one path)."""
    lock, target = tmp_path / ".run.lock", tmp_path / "run"
    holder = writer_lock(lock, target)
    real_flock = fcntl.flock
    calls = []

    def holder_lets_go_first(handle, operation):
        if not calls:
            release_lock(holder, lock)
        calls.append(handle)
        return real_flock(handle, operation)

    monkeypatch.setattr(locks.fcntl, "flock", holder_lets_go_first)
    handle = writer_lock(lock, target)
    monkeypatch.undo()
    assert len(calls) == 2  # locked the removed file, then the path's new one
    assert locks._is_the_file_at(handle, lock)
    release_lock(handle, lock)
    assert not lock.exists()


def test_filelock_still_leaves_its_lock_file_which_is_why_calbench_keeps_its_own(tmp_path):
    """bench.storage.locks' docstring: filelock's native lock keeps its file after ``release()``. If this fails,
    filelock now removes it: re-check the docstring's other properties and replace the hand-written lock by it."""
    filelock = pytest.importorskip("filelock")
    lock = filelock.UnixFileLock(tmp_path / ".run.lock", timeout=0)
    lock.acquire()
    lock.release()
    assert (tmp_path / ".run.lock").exists()
