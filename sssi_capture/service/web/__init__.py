"""The live-view page: ``sssi serve --http HOST:PORT``.

``launch.py`` runs in the daemon: it binds the HTTP socket (so a busy port fails before the
ready line), makes or takes the access token and starts the web side as its own process
(``python -m sssi_capture.service.web``), handing it the socket and its settings. That
process (``app.py``, Starlette on uvicorn; ``hub.py``) is an ordinary client of the daemon's
ZeroMQ protocol: it subscribes to the events, sends commands, and pushes what it hears to
every browser over a WebSocket. A slow or stalled browser only ever delays its own queue,
and the daemon's PUB socket never waits for the web side, so stacking cannot be slowed by
either. ``static/`` is the page itself (plain HTML, JS and CSS, nothing fetched from elsewhere).
"""
from __future__ import annotations

from .launch import WebSide, WebUnavailable

__all__ = ["WebSide", "WebUnavailable"]
