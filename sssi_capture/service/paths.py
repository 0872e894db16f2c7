"""Where a daemon's sockets and endpoints.json are: light on imports, for the client commands."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


def default_runtime_dir() -> Path:
    """Where the sockets and endpoints.json go: the directory systemd made for the service
    (``RuntimeDirectory=`` sets ``$RUNTIME_DIRECTORY``), else ``$XDG_RUNTIME_DIR/sssi-capture-UID``."""
    from .systemd import runtime_directory

    service = runtime_directory()
    if service is not None:
        return service
    base = os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()
    return Path(base) / f"sssi-capture-{os.getuid()}"
