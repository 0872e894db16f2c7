"""Exclusive locks that name their holder: a ``flock`` on a file holding the owner's pid.

The kernel drops a flock when its process ends, however it ends, so a crash leaves nothing stale;
the file itself stays (removing it would race the next owner). Used for a daemon's ipc endpoints
(``service/claim.py``) and for a camera a daemon has open (``drivers/gphoto.py``).
"""
from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path

# A holder() probe keeps its shared lock for microseconds: a take that meets one waits this often, this long.
_PROBE_WAITS, _PROBE_WAIT_S = 20, 0.005

# The files (device, inode) this process holds: a refusal naming our own pid is true only for these (another
# holder may not have written its pid over ours yet).
_HERE: set[tuple[int, int]] = set()


class Held(RuntimeError):
    """Another process holds the lock; ``pid`` is what it wrote ("?" if nothing)."""

    def __init__(self, path: Path, pid: str):
        super().__init__(f"{path} is held by pid {pid}")
        self.path, self.pid = path, pid


def take(path: Path) -> int:
    """Lock ``path`` (made if need be, private) and write our pid into it; the open descriptor, for
    :func:`release`. Raises :class:`Held` when another open file has it (another process, or this one
    through another descriptor)."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o600)
    for wait in range(_PROBE_WAITS + 1):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if wait < _PROBE_WAITS and _only_probed(fd):
                time.sleep(_PROBE_WAIT_S)
                continue
            pid = os.read(fd, 32).decode(errors="replace").strip() or "?"
            if pid == str(os.getpid()) and _key(fd) not in _HERE:
                pid = "?"  # ours from before: the new holder has not written its own yet
            os.close(fd)
            raise Held(path, pid) from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    _HERE.add(_key(fd))
    return fd


def _key(fd: int) -> tuple[int, int]:
    st = os.fstat(fd)
    return st.st_dev, st.st_ino


def _only_probed(fd: int) -> bool:
    """The lock is free but for :func:`holder` probes (shared locks): no one holds it."""
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # (refused while anyone holds it exclusively)
    except BlockingIOError:
        return False
    fcntl.flock(fd, fcntl.LOCK_UN)
    return True


def release(fd: int) -> None:
    _HERE.discard(_key(fd))
    os.close(fd)  # closing drops the flock


def holder(path: Path) -> str | None:
    """The pid that holds ``path``'s lock now, else None (the lock is left as it was found)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NOFOLLOW)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return os.read(fd, 32).decode(errors="replace").strip() or "?"
    finally:
        os.close(fd)
    return None
