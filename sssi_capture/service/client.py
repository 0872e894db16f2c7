"""Python client for the daemon, and the ``sssi expose|status|abort|config`` verbs.

A DEALER socket with request ids, so a late reply to a timed-out request is
recognised and dropped instead of being taken for the next answer (no REQ lockstep).
"""
from __future__ import annotations

import json
import os
import sys
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Iterator

import zmq

from .config import default_runtime_dir
from .protocol import PROTOCOL_VERSION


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
            for ev in self.events(timeout_s=0.2):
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
        limit = timeout_s or (args.get("total_s") or 0) + 600.0
        deadline = time.monotonic() + limit
        last_status = time.monotonic()
        while time.monotonic() < deadline:
            for ev, _blob in self.events(timeout_s=0.5):
                if ev.get("id") != my_id:
                    continue
                if on_event:
                    on_event(ev)
                if ev["type"] == "result_ready":
                    return self.result(name)[0]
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
                        raise DaemonError(err.get("code", "failed"), err.get("message", "exposure ended without a result"))
        raise DaemonTimeout("timeout", f"exposure {name} did not finish within {limit:.0f} s")


# ---------------------------------------------------------------------- CLI verbs
def add_client_parsers(sub, func) -> None:
    from ..cli import positive_float, positive_int

    def common(p):
        p.add_argument("--connect", default=None, help="command endpoint (default: the local daemon)")
        p.add_argument("--events", default=None, help="event endpoint")
        p.add_argument("--timeout-s", type=positive_float, default=5.0)
        p.set_defaults(func=func)

    p = sub.add_parser("expose", help="ask the daemon for one synthetic long exposure")
    p.add_argument("--seconds", type=positive_float, default=None, help="total exposure time")
    p.add_argument("--frames", type=positive_int, default=None, help="number of frames (instead of --seconds)")
    p.add_argument("--exposure-s", type=positive_float, default=None)
    p.add_argument("--interval-s", type=positive_float, default=None)
    p.add_argument("--blur-fill", choices=["off", "paper", "auto"], default="auto")
    p.add_argument("--name", default=None)
    p.add_argument("--keep-raw", action="store_true")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--bits", type=int, choices=[16, 32], default=32)
    common(p)
    p.set_defaults(client_cmd="expose")
    for verb, helptext in (("status", "daemon state and exposure progress"), ("abort", "stop the running exposure"),
                           ("shutdown", "stop the daemon (a running exposure is saved as a partial result)")):
        q = sub.add_parser(verb, help=helptext)
        common(q)
        q.set_defaults(client_cmd=verb)
    q = sub.add_parser("config", help="camera settings: get, or set KEY=VALUE ...")
    q.add_argument("action", choices=["get", "set"])
    q.add_argument("pairs", nargs="*", help="KEY=VALUE, e.g. exposure_s=0.02 iso=800")
    common(q)
    q.set_defaults(client_cmd="config")


def _parse_value(v: str) -> Any:
    try:
        return json.loads(v)
    except ValueError:
        return v


def cli_main(a) -> int:
    try:
        with Client(a.connect, a.events, timeout_s=a.timeout_s) as c:
            if a.client_cmd == "status":
                print(json.dumps(c.call("status"), indent=2))
            elif a.client_cmd in ("abort", "shutdown"):
                print(json.dumps(c.call(a.client_cmd)))
            elif a.client_cmd == "config":
                if a.action == "get":
                    print(json.dumps(c.call("get_config"), indent=2))
                else:
                    vals = {}
                    for pair in a.pairs:
                        k, sep, v = pair.partition("=")
                        if not sep:
                            print(f"sssi config set: {pair!r} is not KEY=VALUE", file=sys.stderr)
                            return 2
                        vals[k] = _parse_value(v)
                    print(json.dumps(c.call("set_config", values=vals), indent=2))
            else:
                return _expose(c, a)
    except DaemonError as e:
        print(f"sssi {a.client_cmd}: error: {e.message} ({e.code})", file=sys.stderr)
        return 1
    return 0


def _expose(c: Client, a) -> int:
    args = {k: v for k, v in {"total_s": a.seconds, "n_frames": a.frames, "exposure_s": a.exposure_s,
                              "interval_s": a.interval_s, "blur_fill": a.blur_fill, "name": a.name,
                              "keep_raw": a.keep_raw, "overwrite": a.overwrite, "bits": a.bits}.items()
            if v is not None}
    if "total_s" not in args and "n_frames" not in args:
        args["total_s"] = 1.0
    from pydantic import ValidationError

    from ..capture import ExposureRequest
    from ..cli import explain

    try:  # checked here too, so that errors name the flags, not the protocol's fields
        ExposureRequest(**args)
    except ValidationError as e:
        print(f"sssi expose: error: {explain(e)}", file=sys.stderr)
        return 2
    tty = sys.stderr.isatty()

    def show(ev):
        d = ev["data"]
        if ev["type"] == "progress":
            exp = d.get("expected") or 0
            done = d["frames"]
            bar = f"[{'#' * int(30 * done / exp)}{'.' * (30 - int(30 * done / exp))}] " if exp else ""
            line = f"{bar}{done}/{exp or '?'} frames, {d['integrated_s']:.3f} s integrated, eta {d.get('eta_s') or 0:.1f} s"
            sys.stderr.write(("\r" + line) if tty else line + "\n")
        elif ev["type"] == "frame_aligned" and not d["accepted"]:
            sys.stderr.write(f"\nframe {d['seq']} rejected: {d['reason']}: {d['detail']}\n")
        elif ev["type"] == "closing":
            sys.stderr.write("\nclosing: blur fill and writing\n")
        sys.stderr.flush()

    res = c.expose(on_event=show, **args)
    s = res["summary"]
    print(f"{s['frames_accepted']} of {s['frames_seen']} frames stacked"
          + (" (partial: " + res["stop_reason"] + ")" if res["partial"] else ""), file=sys.stderr)
    print(res["paths"].get("tiff") or res["paths"].get("fits"))  # the daemon's `format` setting says which
    return 0
