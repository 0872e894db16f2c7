"""The camera's and the endpoints' lock (sssi_capture/locks.py) with real processes: a holder killed -9 leaves
nothing held, a pid left in the file by a process gone is not taken for a holder, and a live holder is named."""
import os
import signal
import subprocess
import sys
import types

import pytest

from sssi_capture import locks

_HOLD = ("import sys, time; from pathlib import Path; from sssi_capture import locks; "
         "locks.take(Path(sys.argv[1])); print('held', flush=True); time.sleep(600)")


@pytest.fixture
def holder_process(tmp_path):
    path = tmp_path / "cam.lock"
    p = subprocess.Popen([sys.executable, "-c", _HOLD, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        yield p, path
    finally:
        if p.poll() is None:
            p.kill()
        p.wait(timeout=60)


def test_a_live_holder_is_named_and_refuses_a_second_taker(holder_process):
    p, path = holder_process
    assert locks.holder(path) == str(p.pid)
    with pytest.raises(locks.Held) as e:
        locks.take(path)
    assert e.value.pid == str(p.pid) and str(p.pid) in str(e.value)
    assert locks.holder(path) == str(p.pid)  # the refused take (and the probe) left it held


def test_a_holder_killed_minus_9_leaves_nothing_held(holder_process):
    p, path = holder_process
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=60)
    assert path.read_text().strip() == str(p.pid)  # the dead holder's pid is still written there
    assert locks.holder(path) is None  # but names no holder
    fd = locks.take(path)
    try:
        assert path.read_text() == f"{os.getpid()}\n"
        assert locks.holder(path) == str(os.getpid())
    finally:
        locks.release(fd)
    assert locks.holder(path) is None


def test_a_lock_file_that_is_a_symlink_is_not_followed(tmp_path):
    target = tmp_path / "elsewhere"
    target.write_text("keep me\n")
    (tmp_path / "cam.lock").symlink_to(target)
    with pytest.raises(OSError):
        locks.take(tmp_path / "cam.lock")
    assert target.read_text() == "keep me\n"


def test_a_pid_left_in_the_file_is_not_a_holder_and_is_replaced_whole(tmp_path):
    path = tmp_path / "cam.lock"
    path.write_text("4194304999 left by a process gone\n")  # longer than any pid: none of it may stay
    assert locks.holder(path) is None
    fd = locks.take(path)
    try:
        assert path.read_text() == f"{os.getpid()}\n"
    finally:
        locks.release(fd)


def test_a_take_while_another_process_probes_the_lock_is_not_refused(tmp_path, monkeypatch):
    """``holder`` probes with a shared lock for a moment (a daemon naming who has a camera, as a USB claim
    failed): a daemon opening a free camera in that moment was refused, "held by pid" of a process long
    gone (what the file still said). Here the probe is a real one, from another process, ending as the
    taker waits for it (its wait, ``time.sleep``, is where the probe is let go)."""
    path = tmp_path / "cam.lock"
    path.write_text("4194304 gone\n")
    probe = subprocess.Popen([sys.executable, "-c", "import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDONLY); "
                              "fcntl.flock(fd, fcntl.LOCK_SH); print('probing', flush=True); sys.stdin.readline()",
                              str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert probe.stdout.readline().strip() == "probing"

        def probe_ends(_s):
            probe.stdin.close()
            probe.wait(timeout=60)
        monkeypatch.setattr(locks, "time", types.SimpleNamespace(sleep=probe_ends), raising=False)
        fd = locks.take(path)
        locks.release(fd)
    finally:
        if probe.poll() is None:
            probe.kill()
            probe.wait(timeout=60)


def test_a_holder_that_has_not_written_its_pid_yet_is_not_taken_for_this_process(tmp_path):
    """This process held the lock and let it go (a camera closed after a disconnect); another daemon took
    it and has not yet written its pid over ours. The refusal named this process's own pid, which the gphoto
    driver takes for "this process's other driver": both daemons then used the camera."""
    path = tmp_path / "cam.lock"
    locks.release(locks.take(path))
    assert path.read_text() == f"{os.getpid()}\n"
    p = subprocess.Popen([sys.executable, "-c", "import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDWR); "
                          "fcntl.flock(fd, fcntl.LOCK_EX); print('locked', flush=True); sys.stdin.readline()",
                          str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        with pytest.raises(locks.Held) as e:
            locks.take(path)
        assert e.value.pid != str(os.getpid())
    finally:
        p.kill()
        p.wait(timeout=60)
    held = locks.take(path)  # held by this process itself, through another descriptor: named as itself
    try:
        with pytest.raises(locks.Held) as e:
            locks.take(path)
        assert e.value.pid == str(os.getpid())
    finally:
        locks.release(held)
