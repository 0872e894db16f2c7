"""One daemon per endpoint: a second ``sssi serve`` on the same ipc socket is refused.

ZeroMQ binds an ``ipc://`` path over a live socket without complaint (the first daemon
keeps running, unreachable, holding the camera). So before binding, the daemon takes an
exclusive ``flock`` on ``<socket>.lock`` beside each ipc socket and writes its pid there;
the kernel drops the lock when the process ends, however it ends, so a crash leaves
nothing stale. ``tcp://`` endpoints already refuse a second bind (EADDRINUSE).
"""
from __future__ import annotations

import os
from pathlib import Path

from .. import locks


class EndpointBusy(RuntimeError):
    """Another daemon serves this endpoint."""


class EndpointClaim:
    """Holds the locks for a daemon's ipc endpoints until :meth:`release` (or process exit)."""

    def __init__(self, endpoints: list[str]):
        self._fds: list[int] = []
        try:
            for ep in endpoints:
                if ep.startswith("ipc://"):
                    self._claim(Path(ep[len("ipc://"):]), ep)
        except BaseException:
            self.release()
            raise

    def _claim(self, sock: Path, ep: str) -> None:
        # As the daemon makes it: group-readable for the system service, private when run by hand.
        sock.parent.mkdir(parents=True, exist_ok=True, mode=0o750 if os.environ.get("RUNTIME_DIRECTORY") else 0o700)
        try:
            fd = locks.take(sock.with_name(sock.name + ".lock"))
        except locks.Held as e:
            raise EndpointBusy(f"another sssi daemon (pid {e.pid}) is serving {ep}; stop it first "
                               f"(`sssi shutdown`, or `kill {e.pid}`), or give this one another --bind/--events") from None
        self._fds.append(fd)

    def release(self) -> None:
        for fd in self._fds:
            locks.release(fd)  # the file stays (removing it would race a new daemon)
        self._fds.clear()
