"""Python client for the daemon, and the ``sssi expose|status|abort|config`` verbs.

A DEALER socket with request ids, so a late reply to a timed-out request is
recognised and dropped instead of being taken for the next answer (no REQ lockstep).
"""
from __future__ import annotations

import json
import logging
import math
import os
import re
import sys
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Iterator

import zmq

from . import PROTOCOL_VERSION
from .paths import default_runtime_dir


log = logging.getLogger("sssi.client")


class DaemonError(RuntimeError):
    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class DaemonTimeout(DaemonError):
    pass


#: Where the system service (sssi-capture.service, RuntimeDirectory=sssi-capture) keeps its sockets.
SYSTEM_RUNTIME_DIR = Path("/run/sssi-capture")


def discover(connect: str | None = None, events: str | None = None) -> tuple[str, str]:
    """Endpoints: explicit, then SSSI_BIND/SSSI_EVENTS, then a running daemon's endpoints.json, then defaults.

    The endpoints.json looked at: the one in $SSSI_RUNTIME_DIR when that is set (and no other);
    else this user's (``default_runtime_dir()``, what ``sssi serve`` run by hand writes), skipped
    when the daemon that wrote it is gone, then the system service's in ``SYSTEM_RUNTIME_DIR``
    (readable by members of the service's group).
    """
    explicit = os.environ.get("SSSI_RUNTIME_DIR")
    rt = Path(explicit or default_runtime_dir())
    info: dict[str, Any] = {}
    for d in (rt,) if explicit else (rt, SYSTEM_RUNTIME_DIR):
        try:
            found = json.loads((d / "endpoints.json").read_text())
        except (OSError, ValueError):
            continue
        if not isinstance(found, dict):
            continue
        pid = found.get("pid")
        if d == rt and isinstance(pid, int) and pid > 0:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                continue  # left behind by a daemon that was killed
            except OSError:
                pass  # alive, another user's
        info = found
        break
    cmd = connect or os.environ.get("SSSI_BIND") or info.get("command") or f"ipc://{rt}/cmd.sock"
    ev = events or os.environ.get("SSSI_EVENTS") or info.get("events") or f"ipc://{rt}/events.sock"
    return cmd, ev


class Client:
    """Talks to a running ``sssi serve``.

    Parameters
    ----------
    endpoint, events : str, optional
        Command and event endpoints (default: see :func:`discover`).
    timeout_s : float
        How long a command waits for its reply.
    curve : dict, optional
        ``{"server_public": bytes, "public": bytes, "secret": bytes}`` for a CURVE daemon.
    """

    def __init__(self, endpoint: str | None = None, events: str | None = None, timeout_s: float = 5.0,
                 curve: dict[str, bytes] | None = None):
        self.endpoint, self.events_endpoint = discover(endpoint, events)
        self.timeout_s = timeout_s
        self.curve = curve
        self.ctx = zmq.Context.instance()
        self.sock = self._socket(zmq.DEALER)
        self.sock.connect(self.endpoint)
        self._sub = None

    def _socket(self, kind: int) -> zmq.Socket:
        s = self.ctx.socket(kind)
        s.setsockopt(zmq.LINGER, 0)
        if self.curve:
            s.curve_serverkey = self.curve["server_public"]
            s.curve_publickey = self.curve["public"]
            s.curve_secretkey = self.curve["secret"]
        return s

    def close(self) -> None:
        self.sock.close(0)
        if self._sub is not None:
            self._sub.close(0)

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def call_raw(self, cmd: str, args: dict[str, Any] | None = None, timeout_s: float | None = None
                 ) -> tuple[dict[str, Any], list[bytes]]:
        """Send one command; returns (reply, extra frames). Raises DaemonTimeout."""
        msg_id = uuid.uuid4().hex[:16]
        log.debug("-> %s %s (id %s)", cmd, json.dumps(args or {}), msg_id)
        self.sock.send(json.dumps({"v": PROTOCOL_VERSION, "id": msg_id, "cmd": cmd, "args": args or {}}).encode())
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self.sock.poll(max(1, int(left * 1000))):
                raise DaemonTimeout("timeout", f"no reply to {cmd!r} from {self.endpoint} within "
                                    f"{self.timeout_s if timeout_s is None else timeout_s} s; is `sssi serve` running?")
            frames = self.sock.recv_multipart()
            try:
                rep = json.loads(frames[0])
            except ValueError:
                continue
            if rep.get("id") == msg_id or (rep.get("id") is None and not rep.get("ok")):
                return rep, frames[1:]

    def call(self, cmd: str, timeout_s: float | None = None, **args: Any) -> dict[str, Any]:
        """Send one command and return its result; raises DaemonError on an error reply."""
        rep, _ = self.call_raw(cmd, args, timeout_s)
        if not rep.get("ok"):
            err = rep.get("error") or {}
            raise DaemonError(err.get("code", "error"), err.get("message", "?"))
        return rep["result"]

    def result(self, name: str | None = None, preview: bool = False) -> tuple[dict[str, Any], bytes | None]:
        rep, extra = self.call_raw("result", {"name": name, "preview": preview})
        if not rep.get("ok"):
            raise DaemonError(rep["error"]["code"], rep["error"]["message"])
        return rep["result"], (extra[0] if extra else None)

    # ------------------------------------------------------------------ events
    def subscribe(self, topics: tuple[str, ...] = ("",)) -> None:
        if self._sub is None:
            self._sub = self._socket(zmq.SUB)
            self._sub.setsockopt(zmq.RCVHWM, 100000)
            self._sub.connect(self.events_endpoint)
        for t in topics:
            self._sub.setsockopt(zmq.SUBSCRIBE, t.encode())

    def wait_subscribed(self, timeout_s: float = 3.0) -> bool:
        """PUB/SUB joins late: wait for the first heartbeat so no event of ours is missed."""
        self.subscribe()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:  # each ping makes the daemon publish a heartbeat: the first one seen means we are subscribed
                self.call("ping", timeout_s=max(0.05, min(1.0, deadline - time.monotonic())))
            except DaemonTimeout:
                continue
            for ev in self.events(timeout_s=0.05):
                return True
        return False

    def events(self, timeout_s: float = 1.0) -> Iterator[tuple[dict[str, Any], bytes | None]]:
        """Events received within ``timeout_s`` (stops early when none is waiting after the first)."""
        if self._sub is None:
            self.subscribe()
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self._sub.poll(max(1, int(left * 1000))):
                return
            frames = self._sub.recv_multipart()
            yield json.loads(frames[1]), (frames[2] if len(frames) > 2 else None)

    def _result_after(self, name: str, ready: dict[str, Any]) -> dict[str, Any]:
        """The result that ``ready`` (its result_ready event) announced. A daemon stopping (SIGTERM, shutdown)
        writes it and closes, maybe before it answers: then it is what the event and the result's sidecar say
        (when this machine can read it), for a result that is on disk."""
        try:
            return self.result(name)[0]
        except DaemonError:
            if not ready.get("paths"):
                raise
        summary: dict[str, Any] = {}
        try:
            summary = json.loads(Path(ready["paths"]["sidecar"]).read_text())
        except (KeyError, OSError, ValueError):
            log.warning("the daemon went away before it sent the summary of %s, and its sidecar is not readable "
                        "here", name)
        return {"name": name, "paths": ready["paths"], "partial": ready.get("partial", True),
                "stop_reason": ready.get("stop_reason", "complete"), "summary": summary, "preview_attached": False}

    def expose(self, on_event: Callable[[dict[str, Any]], None] | None = None, wait: bool = True,
               timeout_s: float | None = None, **args: Any) -> dict[str, Any]:
        """Start an exposure and (with ``wait``) follow its events to the end; returns the result."""
        self.wait_subscribed()
        rep, _ = self.call_raw("expose", args)
        if not rep.get("ok"):
            raise DaemonError(rep["error"]["code"], rep["error"]["message"])
        if not wait:
            return rep["result"]
        my_id = rep["id"]
        name = rep["result"]["name"]
        # A live session runs until stopped: no time limit of its own.
        limit = timeout_s or (math.inf if args.get("until_stopped") else (args.get("total_s") or 0) + 600.0)
        deadline = time.monotonic() + limit
        last_status = time.monotonic()
        while time.monotonic() < deadline:
            for ev, _blob in self.events(timeout_s=0.5):
                if ev.get("id") != my_id:
                    continue
                log.debug("event %s %s", ev["type"], json.dumps(ev.get("data"))[:200])
                if on_event:
                    on_event(ev)
                if ev["type"] == "result_ready":
                    return self._result_after(name, ev["data"])
                if ev["type"] == "error" and ev.get("final"):  # other errors are reports; the exposure goes on
                    raise DaemonError(ev["data"].get("code", "error"), ev["data"].get("message", "?"))
            if time.monotonic() - last_status > 2.0:  # missed events: status still tells the truth
                last_status = time.monotonic()
                st = self.call("status")
                if st["state"] == "idle":
                    try:
                        return self.result(name)[0]
                    except DaemonError:
                        err = st.get("last_error") or {}
                        if err.get("exposure") not in (None, name):  # an earlier exposure's, not this one's
                            err = {}
                        raise DaemonError(err.get("code", "failed"), err.get("message", "exposure ended without a result"))
        raise DaemonTimeout("timeout", f"exposure {name} did not finish within {limit:.0f} s")


# ---------------------------------------------------------------------- CLI verbs
def add_client_parsers(sub, func) -> None:
    from ..flags import positive_float, positive_int, seconds_arg

    def common(p, json_flag: bool = False):
        p.add_argument("--connect", default=None, help="command endpoint (default: the local daemon)")
        p.add_argument("--events", default=None, help="event endpoint")
        p.add_argument("--timeout-s", type=positive_float, default=5.0)
        if json_flag:
            p.add_argument("--json", action="store_true", help="machine-readable output on stdout")
        p.set_defaults(func=func)

    p = sub.add_parser("expose", help="ask the daemon for one synthetic long exposure")
    p.add_argument("--seconds", type=positive_float, default=None, help="total exposure time")
    p.add_argument("--frames", type=positive_int, default=None, help="number of frames (instead of --seconds)")
    p.add_argument("--live", action="store_true", help="a live session: frames until Ctrl-C or `sssi stop` "
                   "(the result is complete), a preview after every frame")
    p.add_argument("--exposure-s", type=seconds_arg, default=None, help="1/100, 0.01, 10ms or 2\"")
    p.add_argument("--interval-s", type=seconds_arg, default=None)
    p.add_argument("--blur-fill", choices=["off", "paper", "auto"], default="auto")
    p.add_argument("--denoise", choices=["off", "auto"], default="off",
                   help="auto: a final filter set by the noise the burst measured (low light)")
    p.add_argument("--name", default=None)
    p.add_argument("--keep-raw", action="store_true")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--bits", type=int, choices=[16, 32], default=32)
    p.add_argument("--align-to", default=None, metavar="background|subject|subject:X,Y,W,H",
                   help="register to the background or to a moving subject (default: the daemon's [stack] align_to)")
    common(p, json_flag=True)
    p.set_defaults(client_cmd="expose")
    q = sub.add_parser("status", help="daemon state and exposure progress")
    common(q, json_flag=True)
    q.set_defaults(client_cmd="status")
    for verb, helptext in (("abort", "stop the running exposure"),
                           ("stop", "end a live session now: what was stacked is the complete result (a burst "
                                    "stopped early is marked partial: fewer frames than asked)"),
                           ("shutdown", "stop the daemon (a running exposure is saved as a partial result)")):
        q = sub.add_parser(verb, help=helptext)
        common(q, json_flag=True)
        q.set_defaults(client_cmd=verb)
    q = sub.add_parser("save", help="write a result the daemon kept because its write failed (a full disk)")
    q.add_argument("name", nargs="?", default=None, help="which (default: the latest unsaved)")
    q.add_argument("--as", dest="as_name", default=None, metavar="OTHER", help="write it under this name")
    q.add_argument("--discard", action="store_true", help="drop it instead of writing it")
    q.add_argument("--overwrite", action="store_true", help="replace a result of that name on disk")
    common(q, json_flag=True)
    q.set_defaults(client_cmd="save")
    q = sub.add_parser("cameras", help="the cameras the drivers find (model, port or device id, driver)")
    q.add_argument("--local", action="store_true",
                   help="look from this process instead of asking the daemon (also when no daemon answers)")
    common(q, json_flag=True)
    q.set_defaults(client_cmd="cameras")
    q = sub.add_parser("config", help="camera settings: list, get [NAME ...], or set KEY=VALUE ...",
                       description="list: every setting with its value, type and choices, ours and the camera's "
                                   "own; get: all as JSON, or get NAME ...: those; set KEY=VALUE ...: ours in photographers' notation (exposure_s=1/100, "
                                   "iso=800 or iso=Auto, aperture=f/8), the camera's own names passed through "
                                   "(gphoto2: shutterspeed=1/100, f-number=f/8; GenICam: ExposureTime=10000, "
                                   "PixelFormat=Mono16)")
    q.add_argument("action", choices=["list", "get", "set"])
    q.add_argument("pairs", nargs="*", help="set: KEY=VALUE, e.g. exposure_s=1/100 iso=800 shutterspeed=1/250; "
                   "get: NAME, e.g. exposure_s iso")
    common(q, json_flag=True)
    q.set_defaults(client_cmd="config")


#: Error codes that mean the request was wrong (exit 2), not that something failed (exit 1).
USAGE_ERRORS = {"bad_args", "bad_name", "unsupported", "bad_request"}


def cli_main(a) -> int:
    try:
        if a.client_cmd == "cameras" and a.local:
            return _cameras(None, a)
        with Client(a.connect, a.events, timeout_s=a.timeout_s) as c:
            log.info("daemon at %s (events %s)", c.endpoint, c.events_endpoint)
            if a.client_cmd == "status":
                st = c.call("status")
                print(json.dumps(st, indent=2) if a.json else _status_text(st))
            elif a.client_cmd in ("abort", "shutdown", "stop"):
                res = c.call(a.client_cmd)
                print(json.dumps(res) if a.json else _control_text(a.client_cmd, res))
            elif a.client_cmd == "save":
                res = _save(c, a)
                print(json.dumps(res) if a.json else f"discarded the result of {res['name']}" if res.get("discarded")
                      else res["paths"].get("tiff") or res["paths"].get("fits"))
            elif a.client_cmd == "cameras":
                return _cameras(c, a)
            elif a.client_cmd == "config":
                return _config(c, a)
            else:
                return _expose(c, a)
    except DaemonError as e:
        print(f"sssi {a.client_cmd}: error: {e.message} ({e.code})", file=sys.stderr)
        return 2 if e.code in USAGE_ERRORS else 1
    return 0


def _save(c: "Client", a) -> dict[str, Any]:
    """``sssi save``: the daemon replies once the result is written (a 24 MP result takes seconds,
    longer on an SD card). A reply late past the wait, while the daemon still writes, says so."""
    wait_s = max(a.timeout_s, 60.0)
    try:
        return c.call("save", timeout_s=wait_s, name=a.name, as_name=a.as_name, discard=a.discard,
                      overwrite=a.overwrite)
    except DaemonTimeout:
        try:
            sv = c.call("status", timeout_s=2.0).get("saving")
        except DaemonError:
            sv = None
        if not sv:
            raise
        raise DaemonTimeout("timeout", f"no reply within {wait_s:g} s: the daemon is still writing the result of "
                            f"{sv['name']} ({sv.get('elapsed_s', 0):.0f} s so far); `sssi status` says idle once it is "
                            f"written, with last result {sv.get('as_name') or sv['name']} (its files are in the "
                            "daemon's output folder; --timeout-s waits longer)") from None


def _control_text(cmd: str, res: dict[str, Any]) -> str:
    """What ``abort``, ``stop`` and ``shutdown`` did, in words (``--json``: the reply as it came)."""
    if cmd == "shutdown":
        return "the daemon is shutting down; a running exposure is aborted and what it stacked is written (partial)"
    if not res.get("aborting", res.get("ending")):
        return f"nothing to {cmd}: the daemon is {res.get('state', 'idle')}"
    if cmd == "abort":
        return f"aborting exposure {res.get('name')}: what it stacked is written, marked partial"
    return f"ending exposure {res.get('name')}: its capture ends now, and what it stacked is the result"


def _status_text(st: dict[str, Any]) -> str:
    lines = [f"{st['state']}; camera {st['camera']} ({'open' if st.get('camera_open') else 'not open'}); "
             f"up {st.get('uptime_s', 0):.0f} s; pid {st.get('pid')}"]
    ex = st.get("exposure")
    if ex:
        exp = ex.get("expected")
        lines.append(f"exposure {ex.get('name')}: {ex.get('frames', 0)}/{exp or '?'} frames, "
                     f"{ex.get('integrated_s', 0):.3f} s integrated" +
                     (f", eta {ex['eta_s']:.1f} s" if ex.get("eta_s") is not None else ""))
    wf = st.get("waiting_for")
    if wf and wf.get("trigger_source"):
        from ..progress import trigger_wait_words  # the standard library only

        lines.append(f"{trigger_wait_words(wf)}: {wf.get('waited_s', 0):.0f} s so far")
    sv = st.get("saving")
    if sv:
        lines.append(f"saving the result of {sv['name']}" + (f" as {sv['as_name']}" if sv.get("as_name") else "") +
                     f": {sv.get('elapsed_s', 0):.1f} s so far")
    if st.get("unsaved"):
        lines.append(f"unsaved (its write failed; `sssi save NAME` writes it): {', '.join(st['unsaved'])}")
    if st.get("last_result"):
        lines.append(f"last result: {st['last_result']}")
    if st.get("settings_not_put_back"):
        lines.append(_not_put_back_text(st["settings_not_put_back"]))
    if st.get("last_error"):
        err = st["last_error"]
        when = [f"exposure {err['exposure']}"] if err.get("exposure") else []
        if err.get("t_unix_s"):
            when.append(time.strftime("%H:%M:%S", time.localtime(err["t_unix_s"])))
        lines.append(f"last error ({', '.join(when)}): " if when else "last error: ")
        lines[-1] += f"{err.get('code')}: {err.get('message')}"
    return "\n".join(lines)


def _not_put_back_text(values: dict[str, Any]) -> str:
    from ..notation import config_set_command  # the standard library only

    return (f"the camera's own {', '.join(values)} could not be put back after an exposure (it is left at the "
            f"exposure's); to set it again: {config_set_command(values)}")


def _cameras(c: "Client | None", a) -> int:
    cams = None
    if c is not None:
        try:
            cams = c.call("list_cameras", timeout_s=min(a.timeout_s, 10.0))["cameras"]
        except DaemonTimeout:
            print("sssi cameras: no daemon answered; looking from this process", file=sys.stderr)
    if cams is None:
        from ..drivers import list_cameras

        cams = list_cameras()
    if a.json:
        print(json.dumps({"cameras": cams}, indent=2))
        return 0
    rows = [(cam["id"], cam.get("model") or cam.get("vendor") or "", cam.get("port") or cam.get("address") or "",
             cam["driver"]) for cam in cams if cam.get("available", True)]
    w = [max([len(h)] + [len(str(r[i])) for r in rows]) for i, h in enumerate(("CAMERA", "MODEL", "PORT", "DRIVER"))]
    print("  ".join(h.ljust(w[i]) for i, h in enumerate(("CAMERA", "MODEL", "PORT", "DRIVER"))).rstrip())
    for r in rows:
        print("  ".join(str(v).ljust(w[i]) for i, v in enumerate(r)).rstrip())
    for cam in cams:
        if not cam.get("available", True):
            print(f"({cam['driver']}: not available: {cam.get('why', '?')})", file=sys.stderr)
    return 0


def _show_value(v: Any, info: dict[str, Any] | None = None) -> str:
    """A value as said to a user; one of our seconds settings (``info``'s name ends in ``_s``) as a
    camera's screen says it (1/800, 2"5), its choices as the speeds the camera marks."""
    from ..notation import setting_text  # the standard library only

    said = setting_text(v, info) if info is not None else None
    if said is not None:
        return said
    return f"{v:g}" if isinstance(v, float) else str(v)


def _setting_rows(settings: dict[str, dict[str, Any]]) -> list[tuple[str, str, str, str]]:
    rows = []
    for name, info in settings.items():
        if info.get("choices") is not None:
            allowed = ", ".join(_show_value(c, info) for c in info["choices"])
        elif info.get("min") is not None or info.get("max") is not None:
            allowed = f"{_show_value(info.get('min', '?'), info)} .. {_show_value(info.get('max', '?'), info)}"
        else:
            allowed = ""
        rows.append((name, _show_value(info.get("value", ""), info), info.get("kind", "") +
                     (" (read-only)" if info.get("readonly") else ""), allowed))
    return rows


def _config(c: Client, a) -> int:
    from .. import notation

    if a.action in ("get", "list"):
        if any("=" in p for p in a.pairs):
            print(f"sssi config {a.action}: takes no KEY=VALUE (that is `sssi config set`)", file=sys.stderr)
            return 2
        if a.pairs and a.action == "list":
            print(f"sssi config list: takes no names (`sssi config get {' '.join(a.pairs)}` shows those)",
                  file=sys.stderr)
            return 2
        got = c.call("get_config")
        if a.pairs:  # get NAME ...: those settings, found as `config set` finds them
            return _config_get(got, a)
        if a.action == "get" or a.json:
            print(json.dumps(got, indent=2))
            return 0
        sections = [(f"our settings ({got['camera']} camera)", got["settings"])]
        if got.get("native"):
            sections.append((f"the camera's own ({got.get('native_kind') or 'native'}s)", got["native"]))
        for title, settings in sections:
            rows = _setting_rows(settings)
            w = [max([len(h)] + [len(r[i]) for r in rows]) for i, h in enumerate(("NAME", "VALUE", "TYPE"))]
            print(title + ":")
            print("  " + "  ".join(h.ljust(w[i]) for i, h in enumerate(("NAME", "VALUE", "TYPE"))) + "  CHOICES/RANGE")
            for r in rows:
                print("  " + "  ".join(v.ljust(w[i]) for i, v in enumerate(r[:3])) + "  " + r[3])
        return 0
    if not a.pairs:
        print("sssi config set: give KEY=VALUE ..., e.g. exposure_s=1/100 iso=800", file=sys.stderr)
        return 2
    try:
        ours, other = notation.split_pairs(a.pairs)
    except notation.NotationError as e:
        print(f"sssi config set: error: {e}", file=sys.stderr)
        return 2
    res = c.call("set_config", values=ours, native=other)
    if a.json:
        print(json.dumps(res, indent=2))
        return 0
    for pair in a.pairs:
        key = pair.partition("=")[0].strip()
        info = res["settings"].get(key) or res.get("native", {}).get(key) or res.get("native", {}).get(key + "Abs") \
            or res["settings"].get(notation.ALIASES.get(key.lower(), ""))
        print(f"{info['name'] if info else key} = {_show_value(info['value'], info) if info else '(set)'}")
    return 0


def _setting_named(got: dict[str, Any], key: str) -> dict[str, Any] | None:
    """A setting by our name, the camera's own (GenICam's ``...Abs`` twin too) or an everyday name."""
    from .. import notation

    native = got.get("native") or {}
    return (got["settings"].get(key) or native.get(key) or native.get(key + "Abs")
            or got["settings"].get(notation.ALIASES.get(key.lower(), "")))


def _config_get(got: dict[str, Any], a) -> int:
    found = {key: _setting_named(got, key) for key in a.pairs}
    missing = [key for key, info in found.items() if info is None]
    if missing:
        print(f"sssi config get: no setting {missing[0]!r}; ours are {', '.join(sorted(got['settings']))} "
              "(`sssi config list` shows the camera's own too)", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps({info["name"]: info for info in found.values()}, indent=2))
        return 0
    for info in found.values():
        print(f"{info['name']} = {_show_value(info['value'], info)}")
    return 0


def _expose(c: Client, a) -> int:
    from ..flags import FLAG_NAMES
    from ..progress import Progress

    args = {k: v for k, v in {"total_s": a.seconds, "n_frames": a.frames, "exposure_s": a.exposure_s,
                              "interval_s": a.interval_s, "blur_fill": a.blur_fill,
                              "denoise": getattr(a, "denoise", "off"), "name": a.name,
                              "keep_raw": a.keep_raw, "overwrite": a.overwrite, "bits": a.bits,
                              "align_to": a.align_to}.items()
            if v is not None}
    live = getattr(a, "live", False)
    if live and (a.seconds is not None or a.frames is not None):
        print("sssi expose: error: --live runs until stopped: give no --frames or --seconds with it", file=sys.stderr)
        return 2
    if live:
        args["until_stopped"] = True
    elif "total_s" not in args and "n_frames" not in args:
        args["total_s"] = 1.0
    # The two checks across flags, here so they need no daemon (ExposureRequest, which the daemon
    # checks every request against, is the rule; importing it would cost this command 0.4 s of
    # numpy and OpenCV). Anything else the daemon refuses comes back as bad_args, in flags' words below.
    if a.seconds is not None and a.frames is not None:
        print("sssi expose: error: give exactly one of --frames or --seconds", file=sys.stderr)
        return 2
    if a.exposure_s and a.interval_s and a.exposure_s > a.interval_s:
        print("sssi expose: error: --exposure-s must not exceed --interval-s", file=sys.stderr)
        return 2
    if a.align_to is not None:
        from ..notation import parse_align_to  # the standard library only

        try:
            parse_align_to(a.align_to)
        except ValueError as e:
            print(f"sssi expose: error: --align-to: {e}", file=sys.stderr)
            return 2
    quiet = getattr(a, "quiet", False)
    prog = Progress(a.frames, quiet=quiet)
    started: dict[str, Any] = {}

    def show(ev):
        d, kind = ev["data"], ev["type"]
        if kind == "exposure_started":
            started["name"] = d.get("name")
        elif kind == "progress":
            prog.update(d["frames"], total=d.get("expected"), extra=f"{d['integrated_s']:.3f} s integrated")
        else:
            if kind == "result_ready":
                started["unsaved"] = d.get("unsaved") or []
            prog.on_event(kind, d, bool(ev.get("final")))

    try:
        with prog:
            res = c.expose(on_event=show, **args)
    except DaemonError as e:
        msg = e.message
        if e.code in ("bad_args", "unsupported"):  # the request's own fault: say it in the flags' words
            msg = msg.removeprefix("expose: ").replace("message: ", "").replace("Value error, ", "")
            for field, flag in FLAG_NAMES.items():  # "exposure_s=0.333333 is not near": "--exposure-s 0.333333"
                msg = re.sub(rf"\b{field}\b=?", lambda m, flag=flag: flag + (" " if m[0].endswith("=") else ""), msg)
        print(f"sssi expose: error: {msg}" + ("" if e.code == "bad_args" else f" ({e.code})"), file=sys.stderr)
        return 2 if e.code in USAGE_ERRORS else 1
    except KeyboardInterrupt:
        if live:
            return _live_stopped(c, started.get("name"), a)
        return _interrupted(c, started.get("name"))
    s = res["summary"]
    print(_stacked_line(res) if s else "sssi: the daemon went away before it sent the result's summary: its sidecar "
          f"(.json) beside the result has it" + (" (partial)" if res["partial"] else ""), file=sys.stderr)
    if s.get("interval_not_kept"):
        k = s["interval_not_kept"]
        # A timed burst still ends at its seconds (no trigger after them): fewer frames, not a longer span.
        then = (f"the {a.seconds:g} s held fewer frames than the {round(a.seconds / k['asked_s'])} asked"
                if a.seconds else "the burst spans that much longer")
        print(f"sssi: warning: the camera took a frame every {k['median_s']:g} s, not every {k['asked_s']:g} s as "
              f"asked (--interval-s): it cannot keep up; {then}", file=sys.stderr)
    for seg in started.get("unsaved", []):  # said even with -q: a stack held only in the daemon's memory
        print(f"sssi: warning: {seg} could not be written and is kept by the daemon: `sssi save {seg}` writes it "
              f"(`--as OTHER` under another name); new exposures wait until then", file=sys.stderr)
    if s.get("settings_not_put_back"):  # said even with -q: the camera is not as the photographer left it
        print(f"sssi: warning: {_not_put_back_text(s['settings_not_put_back'])}", file=sys.stderr)
    print(json.dumps(res) if a.json else res["paths"].get("tiff") or res["paths"].get("fits"))  # the daemon's `format` setting says which
    return 0 if res["stop_reason"] == "complete" else 1


def _stacked_line(res: dict[str, Any]) -> str:
    """``sssi: 114 of 114 frames stacked``, with why it is partial, or the frames lost on the way when it
    is not (a live session or a timed burst ends complete with fewer frames: the count alone hides them)."""
    from ..slew_words import segments_note

    s = res["summary"]
    dropped = s.get("dropped") or {}
    ring = int(dropped.get("ring") or 0)  # frames that came but that the stacker never saw
    line = f"sssi: {s['frames_accepted']} of {s['frames_seen'] + ring} frames stacked{segments_note(s)}"
    if res["partial"]:
        return f"{line} (partial: {_why_partial(res['stop_reason'], dropped)})"
    lost = _dropped_words(dropped)
    return f"{line} ({lost})" if lost else line


def _dropped_words(dropped: dict[str, Any]) -> str:
    """Where frames that never reached the stack went, in words ("" when none did)."""
    why = []
    if dropped.get("ring"):
        why.append(f"{dropped['ring']} dropped: the stacker fell behind (ring_policy = \"block\" waits instead)")
    if dropped.get("camera"):
        reasons = ", ".join(f"{k}: {v}" for k, v in (dropped.get("camera_reasons") or {}).items())
        why.append(f"{dropped['camera']} lost by the camera or its link" + (f" ({reasons})" if reasons else ""))
    return "; ".join(why)


def _why_partial(stop_reason: str, dropped: dict[str, Any]) -> str:
    """Why a result is partial, in words: how it stopped, else where the missing frames went."""
    if stop_reason != "complete":
        return stop_reason
    return _dropped_words(dropped) or "fewer frames came than were asked for"


def _end_and_fetch(c: Client, verb: str, name: str | None, wait_s: float) -> dict | None:
    """Send ``stop`` or ``abort``, wait (at most ``wait_s``) for the daemon to go idle, and fetch the
    exposure's result (None if there is none). Raises DaemonError, or KeyboardInterrupt on a second Ctrl-C."""
    c.call(verb, timeout_s=2.0)
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline and c.call("status", timeout_s=2.0)["state"] != "idle":
        time.sleep(0.1)
    return c.result(name)[0] if name else None


def _live_stopped(c: Client, name: str | None, a) -> int:
    """Ctrl-C ends a live session as it should end: ``stop``, and the complete result is named (exit 0)."""
    print("\nsssi expose: stopping the live session; the daemon writes what it has stacked", file=sys.stderr)
    try:
        res = _end_and_fetch(c, "stop", name, 60.0)
    except (DaemonError, KeyboardInterrupt):
        return 130
    if not res:
        return 1
    print(json.dumps(res) if a.json else res["paths"].get("tiff") or res["paths"].get("fits"))
    return 0 if res["stop_reason"] == "complete" else 1


def _interrupted(c: Client, name: str | None) -> int:
    """Ctrl-C during ``sssi expose``: the exposure is aborted, and its partial result (if any) named."""
    print("\nsssi expose: interrupted: aborting the exposure; the daemon saves what it has stacked", file=sys.stderr)
    try:
        res = _end_and_fetch(c, "abort", name, 30.0)
        if res:
            print(res["paths"].get("tiff") or res["paths"].get("fits"))
    except (DaemonError, KeyboardInterrupt):
        pass
    return 130
