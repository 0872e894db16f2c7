"""What the daemon needs from systemd, without a dependency on libsystemd.

``notify`` is ``sd_notify(3)``: one datagram of ``KEY=VALUE`` lines to ``$NOTIFY_SOCKET``
(a path, or an abstract socket written with a leading ``@``); nothing happens when the
variable is unset, i.e. when the daemon is not started by systemd with ``Type=notify``.

``runtime_directory`` is the directory systemd made for ``RuntimeDirectory=``
(``$RUNTIME_DIRECTORY``): when it is set the daemon runs as the system service and shares its
sockets with the service's group.
"""
from __future__ import annotations

import logging
import os
import socket
from pathlib import Path

log = logging.getLogger("sssi.systemd")


def _address(value: str) -> str | None:
    if value.startswith("@"):
        return "\0" + value[1:]  # abstract namespace
    if value.startswith("/"):
        return value
    return None  # e.g. vsock:, which this daemon never meets


def notify(*fields: str) -> bool:
    """Send ``fields`` (``"READY=1"``, ``"STATUS=..."``) to the service manager.

    Returns whether a message was sent. Never raises: a daemon that cannot tell systemd it is
    ready is killed by systemd's start timeout, which says more than a traceback here would.
    """
    target = os.environ.get("NOTIFY_SOCKET")
    if not target or not fields:
        return False
    addr = _address(target)
    if addr is None:
        log.warning("NOTIFY_SOCKET %r is not a unix socket; not notifying", target)
        return False
    msg = "\n".join(f.replace("\n", " ") for f in fields).encode()
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.connect(addr)
            s.sendall(msg)
    except OSError as e:
        log.warning("could not notify systemd at %s: %s", target, e)
        return False
    return True


def ready(status: str | None = None) -> bool:
    return notify("READY=1", *([f"STATUS={status}"] if status else []))


def stopping(status: str | None = None) -> bool:
    return notify("STOPPING=1", *([f"STATUS={status}"] if status else []))


def status(text: str) -> bool:
    return notify(f"STATUS={text}")


def runtime_directory() -> Path | None:
    """``$RUNTIME_DIRECTORY`` (its first entry: systemd joins several with ':'), or None."""
    value = os.environ.get("RUNTIME_DIRECTORY", "")
    first = value.split(":", 1)[0]
    return Path(first) if first else None
