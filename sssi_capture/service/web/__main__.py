"""The web process: ``python -m sssi_capture.service.web``, started by the daemon (``launch.py``).

Reads its settings (``models.WebConfig``) as one JSON line on stdin, serves on the socket the
daemon bound and passed down, and stops when stdin ends (the daemon stopped, or died) or on
SIGTERM. Ctrl-C in the terminal is the daemon's to handle: this process keeps serving until
the daemon has saved the partial result and closes stdin, so pages see how it ended.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
import sys
import threading
import time

_DRAIN_S = 0.5  # after stdin ends: the daemon's last events are still on their way


class _Json(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        d = {"ts": round(record.created, 3), "level": record.levelname.lower(), "msg": record.getMessage(),
             "process": "web"}
        d.update(getattr(record, "fields", {}))
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d, default=str)


def main() -> int:
    from pydantic import ValidationError

    from .models import WebConfig

    line = sys.stdin.buffer.readline()
    try:
        cfg = WebConfig.model_validate_json(line)
    except ValidationError as e:
        print(f"sssi web: error: bad settings on stdin (this process is started by `sssi serve --http`): {e}",
              file=sys.stderr)
        return 2
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(_Json())
    root = logging.getLogger()
    root.handlers[:] = [h]
    root.setLevel("WARNING")
    logging.getLogger("sssi").setLevel(cfg.log_level.upper())

    import uvicorn

    from .app import create_app

    def ready() -> None:
        sys.stdout.write(json.dumps({"event": "web_ready"}) + "\n")
        sys.stdout.flush()
        os.dup2(os.open(os.devnull, os.O_WRONLY), 1)  # the daemon reads one line, then closes its end

    app = create_app(cfg, on_ready=ready)
    config = uvicorn.Config(app, log_config=None, access_log=False, ws="websockets-sansio", lifespan="on",
                            server_header=False, ws_per_message_deflate=False, ws_ping_interval=10.0,
                            ws_ping_timeout=10.0, timeout_graceful_shutdown=2, proxy_headers=False)
    server = _Server(config)
    sock = socket.socket(fileno=cfg.fd)

    def watch_stdin() -> None:
        with contextlib.suppress(Exception):
            while sys.stdin.buffer.read(65536):
                pass
        time.sleep(_DRAIN_S)
        server.should_exit = True

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: setattr(server, "should_exit", True))
    threading.Thread(target=watch_stdin, name="web-stdin", daemon=True).start()
    asyncio.run(server.serve(sockets=[sock]))
    return 0


class _Server:
    """uvicorn's Server without its signal handlers (this process has its own, above)."""

    def __new__(cls, config):
        import uvicorn

        class Server(uvicorn.Server):
            @contextlib.contextmanager
            def capture_signals(self):
                yield

        return Server(config)


if __name__ == "__main__":
    sys.exit(main())
