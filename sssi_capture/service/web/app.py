"""The live-view page's HTTP side: a Starlette app, served by uvicorn in the web process.

Who may do what:

- every request and WebSocket must carry the access token: the cookie set by opening the
  ``/?token=...`` link, or ``Authorization: Bearer TOKEN``;
- anything that is not GET/HEAD, and every WebSocket, must come from the page itself: an
  ``Origin`` equal to this server's, or (for scripts, which send none) the token in the header;
- GET never changes anything: commands are POSTs with a JSON body, each checked by a model
  with unknown fields refused;
- downloads are names in the output folder, never paths.
"""
from __future__ import annotations

import contextlib
import hmac
import json
import logging
import os
import re
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.requests import HTTPConnection, Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket

from ...capture import ExposureRequest
from ...notation import NotationError, parse_seconds, setting_text
from ..protocol import SetConfigArgs
from .hub import Browser, DaemonCallError, Hub
from .models import (AbortBody, ApiError, ApiErrorBody, ApiOk, PageRequest, ResultFiles, ResultItem, ResultsList,
                     StopBody, WebConfig)

log = logging.getLogger("sssi.web")

STATIC = Path(__file__).parent / "static"
MAX_BODY_BYTES = 64 * 1024
_FILE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,200}$")
_CONTENT_TYPES = {".tiff": "image/tiff", ".tif": "image/tiff", ".fits": "application/fits", ".fit": "application/fits",
                  ".fts": "application/fits", ".jpg": "image/jpeg", ".json": "application/json"}
_RESULT_KEYS = {".tiff": "tiff", ".tif": "tiff", ".fits": "fits", ".fit": "fits", ".fts": "fits", ".jpg": "preview",
                ".json": "sidecar"}
_SECURITY_HEADERS = [
    (b"content-security-policy", (b"default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
                                  b"connect-src 'self'; form-action 'self'; base-uri 'none'; frame-ancestors 'none'")),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"DENY"),
    (b"cache-control", b"no-cache"),
]
# The daemon's error codes as HTTP statuses (the body keeps the code and the message).
_STATUS = {"busy": 409, "stopping": 503, "bad_args": 400, "bad_name": 400, "bad_request": 400, "unsupported": 400,
           "no_result": 404, "camera_unavailable": 503, "camera_error": 502, "output_unavailable": 507,
           "daemon_timeout": 504}


def api_error(status: int, code: str, message: str) -> JSONResponse:
    return JSONResponse(ApiError(error=ApiErrorBody(code=code, message=message)).model_dump(), status_code=status)


def _explain(e: ValidationError) -> str:
    """In the words of the daemon's settings errors (``service/config.py``): ``unknown setting 'x'``,
    ``key: what is wrong``, and a rule of the whole request in its own words."""
    parts = []
    for err in e.errors()[:5]:
        loc = ".".join(str(x) for x in err["loc"])
        msg = err["msg"].removeprefix("Value error, ")
        parts.append(f"unknown setting {loc!r}" if err["type"] == "extra_forbidden" else f"{loc}: {msg}" if loc else msg)
    return "; ".join(parts)


# ---------------------------------------------------------------------- the guard
class Guard:
    """Pure ASGI middleware (HTTP and WebSocket alike): token, then Origin, then security headers."""

    def __init__(self, app, cfg: WebConfig):
        self.app, self.cfg = app, cfg
        self.token = cfg.token.encode()

    def _token_ok(self, presented: str) -> bool:
        return hmac.compare_digest(presented.encode(), self.token)

    def _refusal(self, conn: HTTPConnection) -> tuple[int, str, str] | None:
        method = conn.scope.get("method", "WS")
        if conn.url.path == "/" and method in ("GET", "HEAD") and "token" in conn.query_params:
            return None  # the login link: the route checks the token and sets the cookie
        auth = conn.headers.get("authorization", "")
        via = None
        if auth.lower().startswith("bearer "):
            presented, via = auth[7:].strip(), "header"
        elif self.cfg.cookie_name in conn.cookies:
            presented, via = conn.cookies[self.cfg.cookie_name], "cookie"
        if via is None:
            return 401, "token_required", ("this page needs its access token: open the link `sssi serve` printed "
                                           "(it ends in /?token=...), or send 'Authorization: Bearer TOKEN'")
        if not self._token_ok(presented):
            return 403, "token_refused", ("wrong access token (a token made up by the daemon changes at each start): "
                                          "open the link `sssi serve` printed last, or set http_token to keep one")
        if method not in ("GET", "HEAD"):  # commands and sockets: only from the page itself
            origin = conn.headers.get("origin")
            mine = f"{conn.url.scheme.replace('ws', 'http')}://{conn.headers.get('host', '')}"
            if origin is None and via != "header":
                return 403, "origin_required", ("no Origin header: commands with the cookie are taken only from the "
                                                "page itself; scripts send 'Authorization: Bearer TOKEN'")
            if origin is not None and origin != mine:
                return 403, "cross_origin", (f"Origin {origin} is not this page ({mine}): commands are taken only "
                                             "from the page itself")
        return None

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)

        async def send_with_headers(message):
            if message["type"] in ("http.response.start", "websocket.http.response.start"):
                message = {**message, "headers": [*message.get("headers", []), *_SECURITY_HEADERS]}
            await send(message)

        conn = HTTPConnection(scope)
        refused = self._refusal(conn)
        if refused is None:
            return await self.app(scope, receive, send_with_headers)
        status, code, message = refused
        log.warning("request refused", extra={"fields": {"path": conn.url.path, "code": code,
                                                         "peer": conn.client.host if conn.client else None}})
        if scope["type"] == "websocket":
            ws = WebSocket(scope, receive, send_with_headers)
            if "websocket.http.response" in scope.get("extensions", {}):
                await ws.send_denial_response(api_error(status, code, message))
            else:
                await ws.close(code=1008, reason=code)
            return
        if conn.url.path == "/" or conn.url.path.endswith(".html"):
            page = _message_page("sssi live view: access refused", message)
            return await HTMLResponse(page, status_code=status)(scope, receive, send_with_headers)
        return await api_error(status, code, message)(scope, receive, send_with_headers)


def _message_page(title: str, message: str) -> str:
    from html import escape

    return (f"<!doctype html><html lang='en'><meta charset='utf-8'><meta name='viewport' "
            f"content='width=device-width, initial-scale=1'><title>{escape(title)}</title>"
            f"<body><h1>{escape(title)}</h1><p id='refusal'>{escape(message)}</p></body></html>")


# ---------------------------------------------------------------------- the app
def create_app(cfg: WebConfig, hub: Hub | None = None, on_ready=None) -> Starlette:
    hub = hub or Hub(cfg)
    out_dir = Path(cfg.output_dir)

    async def body(request: Request, model: type[BaseModel], seconds: tuple[str, ...] = (),
                   within: str | None = None) -> BaseModel:
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            raise _ApiProblem(415, "json_required", "send the body as JSON with 'Content-Type: application/json'")
        raw = b""
        async for chunk in request.stream():
            raw += chunk
            if len(raw) > MAX_BODY_BYTES:
                raise _ApiProblem(413, "too_large", f"the body is over {MAX_BODY_BYTES} bytes")
        if seconds:
            raw = _seconds_in_words(raw, seconds, within)
        try:
            return model.model_validate_json(raw or b"{}")
        except ValidationError as e:
            raise _ApiProblem(400, "bad_args", _explain(e)) from None

    async def command(cmd: str, args: dict[str, Any] | None = None, then=None) -> JSONResponse:
        try:
            result, _ = await hub.link.call(cmd, args)
        except DaemonCallError as e:
            return api_error(_STATUS.get(e.code, 500), e.code, e.message)
        return JSONResponse(ApiOk(result=then(result) if then else result).model_dump())

    async def index(request: Request) -> Response:
        if "token" in request.query_params:
            if not hmac.compare_digest(request.query_params["token"].encode(), cfg.token.encode()):
                return HTMLResponse(_message_page("sssi live view: access refused",
                                                  "this link's token is not the daemon's (a token it made up changes at "
                                                  "each start): open the link `sssi serve` printed last"), 403)
            resp = RedirectResponse("/", status_code=303)  # the token leaves the address bar and the history
            resp.set_cookie(cfg.cookie_name, cfg.token, max_age=cfg.cookie_max_age_s, httponly=True, samesite="lax",
                            path="/")
            return resp
        return FileResponse(STATIC / "index.html", media_type="text/html")

    async def state(request: Request) -> Response:
        return JSONResponse(hub.hello().model_dump())

    async def get_config(request: Request) -> Response:
        return await command("get_config", then=_seconds_for_the_page)

    async def set_config(request: Request) -> Response:
        args = await body(request, SetConfigArgs, seconds=("exposure_s", "interval_s"), within="values")
        return await command("set_config", args.model_dump(exclude_none=True))

    async def expose(request: Request) -> Response:
        args = await body(request, ExposureRequest, seconds=("exposure_s", "interval_s", "total_s"))
        return await command("expose", args.model_dump(exclude_none=True))

    async def abort(request: Request) -> Response:
        await body(request, AbortBody)
        return await command("abort")

    async def stop(request: Request) -> Response:
        await body(request, StopBody)
        return await command("stop")

    async def results(request: Request) -> Response:
        items = await run_in_threadpool(list_results, out_dir)
        return JSONResponse(ResultsList(output_dir=str(out_dir), results=items).model_dump())

    async def files(request: Request) -> Response:
        name = request.path_params["name"]
        path = confined_file(out_dir, name)
        suffix = path.suffix.lower()
        disp = "inline" if suffix == ".jpg" else "attachment"
        return FileResponse(path, media_type=_CONTENT_TYPES[suffix], content_disposition_type=disp, filename=path.name)

    async def ws_endpoint(ws: WebSocket) -> None:
        peer = f"{ws.client.host}:{ws.client.port}" if ws.client else "?"
        if len(hub.browsers) >= cfg.max_browsers:
            await ws.send_denial_response(api_error(503, "too_many_browsers", f"{cfg.max_browsers} pages are already "
                                                    "watching; close one and reload"))
            return
        await ws.accept()
        b = Browser(hub, ws.send_text, ws.send_bytes, lambda code, why: ws.close(code, why), peer)
        hub.add(b)
        try:
            while not b.dropped:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    break
                try:
                    PageRequest.model_validate_json(msg.get("text") or msg.get("bytes") or b"")
                except ValidationError:
                    hub.drop(b, "sent a message that is not {\"type\": \"ping\"}", code=1003)
                    break
        finally:
            hub.drop(b, "closed")

    async def problem(request: Request, exc: Exception) -> Response:
        if isinstance(exc, _ApiProblem):
            return api_error(exc.status, exc.code, exc.message)
        if isinstance(exc, HTTPException) and exc.status_code == 405:
            return api_error(405, "method_not_allowed", f"{request.method} is not taken here: commands are POSTs with "
                             "a JSON body, and GET never changes anything")
        if isinstance(exc, HTTPException) and exc.status_code == 404:
            return api_error(404, "not_found", f"nothing at {request.url.path}; the page is at /")
        status = getattr(exc, "status_code", 500)
        return api_error(status, "http_error", str(getattr(exc, "detail", exc)))

    @contextlib.asynccontextmanager
    async def lifespan(app):
        await hub.start()
        if on_ready is not None:
            on_ready()
        try:
            yield
        finally:
            await hub.stop()

    routes = [
        Route("/", index, methods=["GET", "HEAD"]),
        Route("/api/state", state, methods=["GET"]),
        Route("/api/config", get_config, methods=["GET"]),
        Route("/api/config", set_config, methods=["POST"]),
        Route("/api/expose", expose, methods=["POST"]),
        Route("/api/abort", abort, methods=["POST"]),
        Route("/api/stop", stop, methods=["POST"]),
        Route("/api/results", results, methods=["GET"]),
        Route("/files/{name:path}", files, methods=["GET", "HEAD"]),
        WebSocketRoute("/ws", ws_endpoint),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(routes=routes, lifespan=lifespan,
                    exception_handlers={_ApiProblem: problem, HTTPException: problem})
    app.state.hub = hub
    return Guard(app, cfg)


def _seconds_in_words(raw: bytes, fields: tuple[str, ...], within: str | None = None) -> bytes:
    """The body with ``fields`` (of its object ``within``, if given) as text (the page's 1/100,
    10ms, 0.01) read as seconds, as `sssi config set` reads them; a word that is not seconds is
    refused, saying how to write it."""
    try:
        top = json.loads(raw or b"{}")
    except ValueError:
        return raw  # the model says what is wrong with it
    obj = top.get(within) if within is not None and isinstance(top, dict) else top
    if not isinstance(obj, dict) or not any(isinstance(obj.get(k), str) for k in fields):
        return raw
    for k in fields:
        if isinstance(obj.get(k), str):
            try:
                obj[k] = parse_seconds(obj[k], k)
            except NotationError as e:
                raise _ApiProblem(400, "bad_args", str(e)) from None
    return json.dumps(top).encode()


def _seconds_for_the_page(got: dict[str, Any]) -> dict[str, Any]:
    """``get_config``'s result with each of our seconds settings also in words (``value_text``,
    ``choices_text``): a photographer reads 1/800, not 0.0012, and the page sends the words back.
    A camera's choices are said as the speeds it marks (libgphoto2 gives 1/800 as 0.0012s)."""
    for info in (got.get("settings") or {}).values():
        said = [setting_text(c, info) for c in info.get("choices") or ()]
        if said and None not in said:
            info["choices_text"] = said
        value = setting_text(info.get("value"), info)
        if value is not None:
            info["value_text"] = value
    return got


class _ApiProblem(Exception):
    def __init__(self, status: int, code: str, message: str):
        super().__init__(message)
        self.status, self.code, self.message = status, code, message


# ---------------------------------------------------------------------- the output folder
def confined_file(out_dir: Path, name: str) -> Path:
    """``out_dir/name`` for a plain result file name; anything else is refused, saying why."""
    if not _FILE_NAME.match(name) or ".." in name:
        raise _ApiProblem(400, "bad_name", f"{name[:80]!r} is not a file name: downloads are names of results in the "
                          "output folder (letters, digits, '.', '_', '-'), never paths")
    suffix = Path(name).suffix.lower()
    if suffix not in _CONTENT_TYPES:
        raise _ApiProblem(400, "bad_name", f"only results are served ({', '.join(sorted(_CONTENT_TYPES))}), not {name!r}")
    root = out_dir.resolve()
    path = (root / name).resolve()
    if path.parent != root:
        raise _ApiProblem(403, "outside_output", f"{name!r} leads out of the output folder; only its own files are served")
    if not path.is_file():
        raise _ApiProblem(404, "no_such_result", f"no file {name!r} in the output folder {root}")
    return path


def list_results(out_dir: Path, limit: int = 200) -> list[ResultItem]:
    """Results in the output folder (a TIFF or FITS, with its preview and sidecar when present), newest first."""
    groups: dict[str, dict[str, Any]] = {}
    try:
        entries = list(os.scandir(out_dir))
    except OSError:
        return []
    for e in entries:
        if not _FILE_NAME.match(e.name):
            continue
        stem, suffix = os.path.splitext(e.name)
        key = _RESULT_KEYS.get(suffix.lower())
        if key is None:
            continue
        try:
            if not e.is_file(follow_symlinks=False):
                continue
            st = e.stat(follow_symlinks=False)
        except OSError:
            continue
        g = groups.setdefault(stem, {"files": {}, "mtime": 0.0, "size": 0})
        g["files"][key] = e.name
        g["mtime"] = max(g["mtime"], st.st_mtime)
        g["size"] += st.st_size
    items = []
    for stem, g in groups.items():
        if "tiff" not in g["files"] and "fits" not in g["files"]:
            continue
        items.append(ResultItem(name=stem, modified_unix_s=g["mtime"], size_bytes=g["size"],
                                partial=_sidecar_partial(out_dir / g["files"]["sidecar"]) if "sidecar" in g["files"]
                                else None, files=ResultFiles(**g["files"])))
    items.sort(key=lambda r: r.modified_unix_s, reverse=True)
    return items[:limit]


_PARTIAL = re.compile(rb'"partial"\s*:\s*(true|false)')


def _sidecar_partial(path: Path) -> bool | None:
    """``partial`` is the sidecar's first key: read its head, not the whole per-frame record."""
    try:
        with open(path, "rb") as f:
            m = _PARTIAL.search(f.read(256))
    except OSError:
        return None
    return None if m is None else m.group(1) == b"true"
