"""``sssi serve``: the daemon beside the camera.

One thread owns the sockets and answers every command at once; a worker thread runs
the exposure (``sssi_capture.capture.Exposure``), or writes a result ``save`` asked for, and
sends its events (a save: its reply) through an inproc PUSH socket, which this thread
forwards. So ``abort`` and ``status`` are answered within a poll tick even while frames are
being stacked or a result written.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import shlex
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zmq

from .. import __version__, faults, notation
from ..calibrate import CalibrationError
from ..capture import Exposure, ExposureFailed, ExposureOutcome, ExposureRequest, settings_not_put_back
from ..unwritten import UnwrittenResult
from .unsaved import save_at_exit, save_unwritten, unsaved_hint, unsaved_name
from ..drivers import CameraError, list_cameras, open_driver
from ..drivers.base import UnsupportedSetting, names_hint
from pydantic import ValidationError
from ..frames import StageFailed, StopReason
from ..output import OutputError, check_writable, safe_output_base

from .claim import EndpointBusy, EndpointClaim
from .config import DaemonSettings, SettingsError, load_settings
from .protocol import CameraSettings, ProtocolError, _explain, event_message, parse_request, reply_error, reply_ok
from .web.launch import WebUnavailable

log = logging.getLogger("sssi.daemon")
_EVENTS_INPROC = "inproc://sssi-events"
_POLL_MS = 20
_RESULTS_KEPT = 100  # finished results ``result`` answers from memory; older ones are read from their sidecars
_REPLY_LINGER_MS = 500  # the command socket at exit: a reply already queued gets this long to go out
_REPLY_LATER = object()  # _dispatch's answer for ``save``: its worker replies once the result is written


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        d = {"ts": round(record.created, 3), "level": record.levelname.lower(), "msg": record.getMessage()}
        d.update(getattr(record, "fields", {}))
        return json.dumps(d, default=str)


def _setup_logging(level: str) -> None:
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(JsonFormatter())
    root = logging.getLogger("sssi")
    root.handlers[:] = [h]
    root.setLevel(level.upper())
    root.propagate = False


def make_driver(settings: DaemonSettings):
    if settings.camera == "fake":
        f = settings.fake
        return open_driver("fake", sim=f.sim, realtime=f.realtime, prerender=f.prerender, faults=f.faults)
    return open_driver(settings.camera)


class Daemon:
    def __init__(self, settings: DaemonSettings, driver=None):
        self.s = settings
        self.ctx = zmq.Context()
        self.state = "idle"
        self.started = time.time()
        self.last_error: dict[str, Any] | None = None
        self.progress: dict[str, Any] = {}
        self.current_id: str | None = None
        self.current_name: str | None = None
        self.results: dict[str, ExposureOutcome] = {}
        self.unsaved: dict[str, UnwrittenResult] = {}  # finished results a full disk refused: `save` writes them
        self.saving: dict[str, Any] | None = None  # the `save` being written (state "saving"): name, as_name, start
        self._save_reply_to: list[bytes] | None = None  # the envelope of the client that asked for it
        self.last_result: str | None = None
        self.driver = driver  # made (and its camera kind checked) before the daemon starts
        self.camera_settings: dict[str, Any] = {}
        self.native_settings: dict[str, Any] = {}
        self.worker: threading.Thread | None = None
        # The latest exposure's capture (not the exposure: its stacker and buffers are freed as it ends): its
        # thread may outlive the exposure (a long RAW download, a blocked read) and puts the settings back as it ends.
        self.capture: Any = None
        self._closing_camera = False  # the worker closes a lost camera after its result: nothing may use it
        self.abort_evt = threading.Event()
        self.stop_evt = threading.Event()  # "stop": the capture ends, the result is complete
        self.stopping = False
        self.event_seq = 0
        self.counters = {"requests": 0, "errors": 0, "events": 0}
        self._signalled = False
        self._stopped_by = "`sssi shutdown`"  # what stops the daemon, as the exposure it ends is told
        self.web = None  # the live-view page's process (service/web), with --http

    # ------------------------------------------------------------------ camera
    def _ensure_camera(self) -> None:
        """Open the camera, or re-open the same driver after a disconnect (it keeps its state)."""
        if self.driver is None:
            self.driver = make_driver(self.s)
        if not self.driver.is_open:
            faults.check("driver_open")
            self.driver.open()
            self.camera_settings = {k: v.to_dict() for k, v in self.driver.settings().items()}

    def _read_settings(self) -> None:
        """Ours and the camera's own, read from the camera (only while idle: a burst owns it)."""
        self.camera_settings = {k: v.to_dict() for k, v in self.driver.settings().items()}
        try:
            self.native_settings = {k: v.to_dict() for k, v in self.driver.native_settings().items()}
        except CameraError:
            self.native_settings = {}

    # ------------------------------------------------------------------ sockets
    def _bind(self) -> None:
        from . import systemd

        s = self.s
        # As the system service (systemd made RuntimeDirectory=, owned by the service's group) members
        # of that group may connect: folders 0750, ipc sockets 0660. Run by hand: this user only.
        self.shared = systemd.runtime_directory() is not None
        for ep in (s.bind, s.events):
            if ep.startswith("ipc://"):
                Path(ep[len("ipc://"):]).parent.mkdir(parents=True, exist_ok=True, mode=0o750 if self.shared else 0o700)
        self.cmd = self.ctx.socket(zmq.ROUTER)
        self.pub = self.ctx.socket(zmq.PUB)
        for sock in (self.cmd, self.pub):
            sock.setsockopt(zmq.LINGER, 0)
        # Bounded memory whatever a client sends: oversized messages drop the connection.
        self.cmd.setsockopt(zmq.MAXMSGSIZE, 1024 * 1024)  # bigger: the peer is dropped; up to it: "too_large"
        self.cmd.setsockopt(zmq.ROUTER_MANDATORY, 0)
        self.pub.setsockopt(zmq.SNDHWM, 10000)
        if s.curve is not None:
            self._setup_curve()
        # libzmq creates the ipc socket file in bind(2), on this thread, with the process umask.
        old_umask = os.umask(0o117 if self.shared else 0o177)  # sockets 0660 / 0600
        try:
            self.cmd.bind(s.bind)
            self.pub.bind(s.events)
        finally:
            os.umask(old_umask)
        self.pull = self.ctx.socket(zmq.PULL)
        self.pull.bind(_EVENTS_INPROC)

    def _setup_curve(self) -> None:
        import zmq.auth
        from zmq.auth.thread import ThreadAuthenticator

        c = self.s.curve
        if not c.server_secret_file.is_file() or not c.clients_dir.is_dir():
            raise SettingsError(f"CURVE: need {c.server_secret_file} (server secret certificate) and {c.clients_dir} "
                                "(folder of allowed client public certificates); zmq.auth.create_certificates makes them")
        self.auth = ThreadAuthenticator(self.ctx)
        self.auth.start()
        self.auth.configure_curve(domain="*", location=str(c.clients_dir))
        pub, sec = zmq.auth.load_certificate(str(c.server_secret_file))
        if sec is None:
            raise SettingsError(f"CURVE: {c.server_secret_file} holds no secret key")
        for sock in (self.cmd, self.pub):
            sock.curve_secretkey = sec
            sock.curve_publickey = pub
            sock.curve_server = True

    # ------------------------------------------------------------------ main loop
    def run(self) -> int:
        self._bind()
        if self.s.http:  # its own process, a client of the sockets just bound; fails here on a busy port
            from .web import WebSide

            try:
                self.web = WebSide(self.s)
                self.web.start()
            except BaseException:
                self._close()
                raise
        try:
            self._ensure_camera()
        except Exception as e:
            self.last_error = {"code": "camera_unavailable", "message": str(e)}
            log.warning("camera not available at start", extra={"fields": {"error": str(e)}})
        self._sweep_output()
        if self.s.pid_file:
            Path(self.s.pid_file).write_text(f"{os.getpid()}\n")
        ready = {"event": "ready", "pid": os.getpid(), "command": self.s.bind, "events": self.s.events,
                 "camera": self.s.camera, "version": __version__, "output_dir": str(self.s.output_dir.resolve())}
        if self.web is not None:
            ready["http"] = self.web.url  # with its ?token=; the log below gets it without
        self.s.runtime_dir.mkdir(parents=True, exist_ok=True, mode=0o750 if self.shared else 0o700)
        endpoints = self.s.runtime_dir / "endpoints.json"
        endpoints.write_text(json.dumps(ready))
        endpoints.chmod(0o640 if self.shared else 0o600)  # the service's group reads it to find the sockets
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)
        print(json.dumps(ready), flush=True)
        log.info("ready", extra={"fields": {**ready, **({"http": self.web.page_url} if self.web else {})}})
        if self.web is not None:
            self.web.announce()
        from . import systemd

        camera = (f"camera {self.s.camera} open" if self.driver is not None and self.driver.is_open
                  else f"camera {self.s.camera} unavailable: {(self.last_error or {}).get('message', '?')}")
        systemd.ready(f"{camera}; commands on {self.s.bind}")  # Type=notify: started once this arrives
        poller = zmq.Poller()
        poller.register(self.cmd, zmq.POLLIN)
        poller.register(self.pull, zmq.POLLIN)
        next_beat = time.monotonic()
        stop_deadline = None
        try:
            while True:
                socks = dict(poller.poll(_POLL_MS))
                if self.pull in socks:
                    self._forward_events()
                if self.cmd in socks:
                    self._serve_commands()
                now = time.monotonic()
                if now >= next_beat:
                    next_beat = now + self.s.heartbeat_s
                    self._publish("heartbeat", None, {"state": self.state, "uptime_s": round(time.time() - self.started, 1)})
                    if self.web is not None:
                        self.web.check()
                if self._signalled and not self.stopping:
                    log.info("signal received: stopping, saving any partial result")
                    self.stopping = True
                if self.stopping:
                    if stop_deadline is None:
                        stop_deadline = now + self.s.shutdown_grace_s
                        self.abort_evt.set()
                        self._forward_events()  # the latest progress: how many frames are stacked
                        if self.state not in ("idle", "saving"):  # its client would see "aborted" and no more
                            kept = ("what it stacked is written, partial" if self.progress.get("accepted")
                                    else "no frame was stacked yet, so nothing is written")
                            self._publish("error", self.current_id, {
                                "code": "daemon_stopping", "name": self.current_name,
                                "message": f"the daemon is stopping ({self._stopped_by}): exposure "
                                           f"{self.current_name} ends here; {kept}"})
                    # The capture thread too: the camera is closed once it has put the settings back.
                    if (self.worker is None or not self.worker.is_alive()) and self._capture_ended() \
                            or now > stop_deadline:
                        if self.worker is not None:
                            self.worker.join(timeout=0.1)
                        self._forward_events()
                        break
        finally:
            self._close()
        return 0

    def _sweep_output(self) -> None:
        """What a daemon killed while writing left in the output folder (``output.sweep_stale_parts``)."""
        from ..output import STALE_PART_S, sweep_stale_parts

        if not self.s.output_dir.is_dir():
            return
        gone = sweep_stale_parts(self.s.output_dir)
        if gone:
            log.warning("removed the temporary files of writes killed mid-way", extra={"fields": {
                "files": [p.name for p in gone], "older_than_s": STALE_PART_S, "folder": str(self.s.output_dir)}})

    def _on_signal(self, signum, frame) -> None:  # only sets a flag: the loop does the work
        self._signalled = True
        self._stopped_by = signal.Signals(signum).name

    def _close(self) -> None:
        from . import systemd

        systemd.stopping("stopping")
        if self.web is not None:
            self.web.stop()  # while the event socket is still open: pages get the last events
        stuck = self.worker is not None and self.worker.is_alive()
        if stuck and self.worker.name == "sssi-save":  # save_at_exit says the result it writes may be lost
            log.error("the save of %r still running at shutdown; leaving it", self.current_name,
                      extra={"fields": {"name": self.current_name}})
        elif stuck:  # past shutdown_grace_s: don't close the camera under it, and don't wait for its socket
            log.error("exposure still running at shutdown; leaving it", extra={"fields": {"name": self.current_name}})
        elif not self._capture_ended():  # closing a camera under a running read can crash (libgphoto2)
            log.error("the camera is still busy in its capture after shutdown_grace_s (%.0f s): left open, its "
                      "settings not put back; set them again with `sssi config set`", self.s.shutdown_grace_s,
                      extra={"fields": {"name": self.current_name}})
        else:
            self._drop_camera()
        save_at_exit(self)  # a result its disk refused: written now if it can be, else said lost
        try:
            (self.s.runtime_dir / "endpoints.json").unlink(missing_ok=True)
            if self.s.pid_file:
                Path(self.s.pid_file).unlink(missing_ok=True)
        except OSError:
            pass
        if getattr(self, "auth", None) is not None:
            self.auth.stop()
        # A reply queued just before (a save's, shutdown's own) still goes out, within a bound; the rest at once.
        self.cmd.close(_REPLY_LINGER_MS)
        for sock in (self.pub, self.pull):
            sock.close(0)
        if stuck:
            self.ctx.destroy(linger=0)  # term() would wait for the stuck worker's socket forever
        else:
            self.ctx.term()
        log.info("stopped")

    # ------------------------------------------------------------------ events
    def _publish(self, kind: str, msg_id: str | None, data: dict[str, Any], extra: bytes | None = None,
                 final: bool = False) -> None:
        self.event_seq += 1
        self.counters["events"] += 1
        frames = [kind.encode(), event_message(kind, msg_id, self.event_seq, time.time(), data, final)]
        if extra is not None:
            frames.append(extra)
        try:
            self.pub.send_multipart(frames, flags=zmq.NOBLOCK)
        except zmq.Again:
            pass  # a slow subscriber misses events; PUB never blocks the daemon

    def _forward_events(self) -> None:
        while True:
            try:
                frames = self.pull.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                return
            kind = frames[0].decode()
            body = json.loads(frames[1])
            data = body["data"]
            if body.get("final") and body["id"] == self.current_id:
                # The exposure's last word: idle *before* it is published, so a client that
                # starts the next exposure on seeing it is never told "busy".
                self.state = "idle"
            if kind == "_done":  # the worker ended (its last word may have been a crash); only this thread changes the state
                continue
            if kind == "_saved":  # the save worker's reply (frame 2), for the client that asked
                self._save_done(body["data"], frames[2])
                continue
            if kind == "progress":
                self.progress = data
            elif kind in ("closing", "writing"):
                self.state = kind
            elif kind == "error":  # kept with its exposure and time: a later exposure's status must not look failed
                self.last_error = {**data, "exposure": data.get("name") or self.current_name,
                                   "t_unix_s": round(time.time(), 3)}
            self._publish(kind, body["id"], data, frames[2] if len(frames) > 2 else None, bool(body.get("final")))

    # ------------------------------------------------------------------ commands
    def _serve_commands(self) -> None:
        for _ in range(100):  # bounded, so events keep flowing under a flood
            try:
                frames = self.cmd.recv_multipart(flags=zmq.NOBLOCK, copy=True)
            except zmq.Again:
                return
            self.counters["requests"] += 1
            ident, rest = frames[0], frames[1:]
            envelope = [ident]
            if len(rest) >= 2 and rest[0] == b"":  # REQ clients add an empty delimiter
                envelope.append(b"")
                rest = rest[1:]
            try:
                req, args = parse_request(rest)
                payload, extra = self._dispatch(req.cmd, req.id, args)
                if payload is _REPLY_LATER:  # `save` writes on its worker; its reply follows (_forward_events)
                    self._save_reply_to = envelope
                    continue
                out = [reply_ok(req.id, payload)] + ([extra] if extra is not None else [])
            except ProtocolError as e:
                self.counters["errors"] += 1
                out = [reply_error(e.msg_id, e.code, e.message)]
            except Exception as e:  # never let one request take the daemon down
                self.counters["errors"] += 1
                log.exception("internal error serving a request")
                out = [reply_error(None, "internal", f"{type(e).__name__}: {e}")]
            try:
                self.cmd.send_multipart(envelope + out, flags=zmq.NOBLOCK)
            except zmq.ZMQError:
                pass

    def _dispatch(self, cmd: str, msg_id: str, args) -> tuple[dict[str, Any], bytes | None]:
        if cmd == "ping":
            # A heartbeat at once too: a client that has just subscribed learns its subscription is
            # live without waiting for the next periodic one (Client.wait_subscribed).
            self._publish("heartbeat", None, {"state": self.state, "uptime_s": round(time.time() - self.started, 1)})
            return {"pong": True, "version": __version__}, None
        if cmd == "status":
            return self._status(), None
        if cmd == "list_cameras":
            return {"cameras": list_cameras()}, None
        if cmd == "get_config":
            if self.state == "idle" and self._capture_ended():  # else what was read last: a burst owns the camera
                try:
                    self._ensure_camera()
                    self._read_settings()
                except CameraError as e:
                    raise ProtocolError("camera_unavailable", str(e), msg_id) from None
            return {"camera": self.s.camera, "settings": self.camera_settings, "native": self.native_settings,
                    "native_kind": getattr(self.driver, "native_kind", None)}, None
        if cmd == "set_config":
            if self.state not in ("idle", "saving"):  # a save does not use the camera
                raise ProtocolError("busy", "settings can't change during an exposure; abort it or wait", msg_id)
            self._refuse_while_capture_reads(msg_id)
            values = args.values.given()
            if not values and not args.native:
                raise ProtocolError("bad_args", "set_config: give at least one setting in values or native", msg_id)
            try:
                self._ensure_camera()
                native = {}
                if args.native:
                    offered = self.driver.native_settings()
                    try:
                        more, native, unknown = notation.resolve(args.native, offered)
                    except notation.NotationError as e:
                        raise ProtocolError("bad_args", str(e), msg_id) from None
                    if unknown:
                        kind = getattr(self.driver, "native_kind", None)
                        own = f"; the camera's own ({kind}s): {names_hint(unknown[0], offered)}" if kind else ""
                        raise ProtocolError("unsupported", f"no setting {unknown[0]!r} on the {self.s.camera} camera: "
                                            f"ours are {', '.join(sorted(self.camera_settings))}{own}", msg_id)
                    both = sorted(set(more) & set(values))
                    if both:
                        raise ProtocolError("bad_args", f"{both[0]} is given twice (once by an everyday name such as "
                                            "shutterspeed or ISO); give it once", msg_id)
                    values = {**more, **values}
                ours = CameraSettings(**values).given()
                # Both checked before either is set: a value refused must leave every setting as it was.
                self.driver.check_settings(ours)
                check_native = getattr(self.driver, "check_native", None)
                if native and check_native is not None:
                    check_native(native)
                if ours:
                    self.driver.configure(**ours)
                if native:
                    self.driver.configure_native(native)
            except UnsupportedSetting as e:
                raise ProtocolError("unsupported", str(e), msg_id) from None
            except ValidationError as e:
                raise ProtocolError("bad_args", f"set_config: {_explain(e)}", msg_id) from None
            except CameraError as e:
                raise ProtocolError("camera_error", str(e), msg_id) from None
            self._read_settings()
            return {"settings": self.camera_settings, "native": self.native_settings}, None
        if cmd == "expose":
            return self._start_exposure(msg_id, args), None
        if cmd == "abort":
            if self.state in ("idle", "saving"):  # a save is not aborted: the result stays kept until written
                return {"aborting": False, "state": self.state}, None
            self.abort_evt.set()
            return {"aborting": True, "name": self.current_name}, None
        if cmd == "stop":
            if self.state in ("idle", "saving"):
                return {"ending": False, "state": self.state}, None
            self.stop_evt.set()
            return {"ending": True, "name": self.current_name}, None
        if cmd == "result":
            return self._result(msg_id, args)
        if cmd == "save":
            return self._start_save(msg_id, args), None
        if cmd == "shutdown":
            self.stopping = True
            return {"stopping": True}, None
        raise ProtocolError("unknown_command", f"unknown command {cmd!r}", msg_id)

    def _status(self) -> dict[str, Any]:
        return {"state": self.state, "camera": self.s.camera, "camera_open": self.driver is not None and
                bool(self.driver.is_open), "exposure": {"id": self.current_id, "name": self.current_name,
                **self.progress} if self.state not in ("idle", "saving") else None, "last_error": self.last_error,
                "last_result": self.last_result, "unsaved": list(self.unsaved),
                "saving": {"name": self.saving["name"], "as_name": self.saving["as_name"],
                           "elapsed_s": round(time.time() - self.saving["t_unix_s"], 3)} if self.saving else None,
                "uptime_s": round(time.time() - self.started, 3),
                "version": __version__, "pid": os.getpid(), "counters": dict(self.counters),
                "threads": sorted(t.name for t in threading.enumerate()),
                **({"settings_not_put_back": left} if (left := settings_not_put_back(self.driver)) else {}),
                **({"waiting_for": w} if (w := self._waiting_for()) else {})}

    def _waiting_for(self) -> dict[str, Any] | None:
        """What the running exposure's camera waits for (a line trigger), as its driver says."""
        ask = getattr(self.driver, "waiting_for", None) if self.state not in ("idle", "saving") else None
        try:
            return ask() if ask else None
        except Exception:  # status never fails for it
            return None

    def _start_exposure(self, msg_id: str, req: ExposureRequest) -> dict[str, Any]:
        if self.stopping:
            raise ProtocolError("stopping", "the daemon is shutting down", msg_id)
        # Idle is set by this thread on the worker's last event; an old worker may still be
        # returning freed memory to the OS, which does not touch the next exposure.
        if self.state != "idle":
            raise ProtocolError("busy", self._busy_with("expose"), msg_id)
        self._refuse_while_capture_reads(msg_id)
        if self.unsaved:  # the disk that refused it would refuse this one too: its result first
            raise ProtocolError("unsaved_result", unsaved_hint(next(reversed(self.unsaved)), "is not written yet "
                                "(its write failed)", "any") + ", then expose again", msg_id)
        name = req.name or f"sssi_{time.strftime('%Y%m%d_%H%M%S')}_{msg_id[:8]}"
        name = "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in name) if req.name is None else name
        try:
            self.s.output_dir.mkdir(parents=True, exist_ok=True)
            check_writable(self.s.output_dir)
            safe_output_base(self.s.output_dir, name, req.overwrite)
        except OutputError as e:
            raise ProtocolError("bad_name", str(e), msg_id) from None
        except OSError as e:
            raise ProtocolError("output_unavailable", f"output folder {self.s.output_dir} cannot be written "
                                f"({e.strerror or e}): make it writable for the daemon's user, or set output_dir "
                                "(sssi serve --output-dir) to another folder", msg_id) from None
        req = req.model_copy(update={"name": name})
        self.state = "exposing"
        self.current_id, self.current_name = msg_id, name
        self.progress = {}
        self.abort_evt = threading.Event()
        self.stop_evt = threading.Event()
        self.worker = threading.Thread(target=self._expose_worker, args=(msg_id, req, self.abort_evt),
                                       name="sssi-exposure", daemon=True)
        self.worker.start()
        return {"name": name, "accepted": True}

    def _expose_worker(self, msg_id: str, req: ExposureRequest, abort: threading.Event) -> None:
        push = self.ctx.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 2000)
        push.connect(_EVENTS_INPROC)

        def emit(kind: str, data: dict[str, Any], final: bool = False) -> None:
            extra = data.pop("jpeg", None) if kind == "preview" else None
            frames = [kind.encode(), json.dumps({"id": msg_id, "data": data, "final": final}, default=str).encode()]
            if extra is not None:
                frames.append(extra)
            push.send_multipart(frames)

        faults.watch(abort)
        try:
            try:
                self._ensure_camera()
            except CameraError as e:
                emit("error", {"code": "camera_unavailable", "message": str(e), "name": req.name}, final=True)
                return
            except Exception as e:  # a driver bug while opening: said, and the daemon goes on
                self._drop_camera()
                emit("error", {"code": "camera_unavailable", "message": str(StageFailed("driver_open", e)),
                               "stage": "driver_open", "name": req.name}, final=True)
                return
            try:
                exposure = Exposure(self.driver, req, self.s.output_dir, self.s.pipeline, emit, abort, self.stop_evt)
                self.capture = exposure.capture
                outcome = exposure.run()
                self._keep_result(outcome)
                lost = self._drop_camera_before_the_result(outcome.stop_reason.camera_lost)
                held = self._hold_unwritten(outcome.unwritten)
                emit("result_ready", {"name": outcome.name, "paths": outcome.paths, "partial": outcome.partial,
                                      "stop_reason": outcome.stop_reason.value, **held}, final=True)
                if lost:  # said first: the wait for a stuck read may take shutdown_grace_s
                    self._drop_camera()
            except ExposureFailed as e:
                lost = self._drop_camera_before_the_result(
                    StopReason(e.summary.get("stop_reason", "complete")).camera_lost)
                held = self._hold_unwritten(e.unwritten_segments)
                message, kept = str(e), {}
                if e.unwritten is not None:  # finished but not written: kept for `save`
                    self.unsaved[req.name] = e.unwritten
                    message = f"{message}; {unsaved_hint(req.name, 'is kept by the daemon', e.reason)}"
                    kept = {"unsaved": True}
                if held:  # a slew's segments its disk refused, kept too: said here, as result_ready says them
                    kept["unsaved_segments"] = held["unsaved"]
                    message += "; " + "; ".join(f"{n} is kept too: `sssi save {n}` writes it" for n in held["unsaved"])
                emit("error", {"code": e.reason, "message": message, "name": req.name, **kept,
                               **({"stage": e.stage} if e.stage else {})}, final=True)
                if lost:
                    self._drop_camera()
            except OutputError as e:
                emit("error", {"code": "bad_name", "message": str(e), "name": req.name}, final=True)
            except CalibrationError as e:  # masters that do not fit each other: said, and the daemon goes on
                emit("error", {"code": "bad_calibration", "message": str(e), "name": req.name}, final=True)
            except Exception as e:  # report, and keep serving
                log.exception("exposure failed")
                emit("error", {"code": "internal", "message": f"{type(e).__name__}: {e}", "name": req.name},
                     final=True)
        finally:
            self._closing_camera = False
            faults.unwatch(abort)
            emit("_done", {}, final=True)
            push.close()
            exposure = None  # its stacker and buffers, however it ended: freed before the heap is handed back
            _release_freed_memory()

    def _hold_unwritten(self, segments: list[UnwrittenResult]) -> dict[str, Any]:
        """Keep a slew's ``NAME_partN`` segments that could not be written, as a final result is kept,
        for ``save``; said in ``result_ready`` as ``unsaved`` (names), nothing when there are none."""
        for seg in segments:
            self.unsaved[seg.name] = seg
        return {"unsaved": [seg.name for seg in segments]} if segments else {}

    def _busy_with(self, verb: str) -> str:
        """Why ``verb`` (expose, save) must wait, naming what runs and what to do."""
        if self.state == "saving":
            return (f"the result of {self.current_name!r} is being saved to {self.s.output_dir}; wait until it is "
                    f"written (`sssi status` says idle), then {verb} again")
        return f"an exposure ({self.current_name}) is running; wait for result_ready or abort it"

    def _keep_result(self, outcome: ExposureOutcome) -> None:
        """Record a result now on disk (an exposure's, or one `save` wrote): ``result`` answers from
        here, the newest is ``last_result``; past ``_RESULTS_KEPT`` the oldest go (read back from disk)."""
        self.results.pop(outcome.name, None)  # a name written again is the newest, not evicted first
        # Without its unwritten segments' images: ``unsaved`` holds those until saved or discarded, no longer.
        self.results[outcome.name] = dataclasses.replace(outcome, unwritten=[]) if outcome.unwritten else outcome
        while len(self.results) > _RESULTS_KEPT:
            self.results.pop(next(iter(self.results)))
        self.last_result = outcome.name

    def _start_save(self, msg_id: str, args):
        """``save``: a discard at once; a write on a worker thread (seconds for 24 MP, longer on an SD
        card), while this thread goes on answering, as an exposure's write does."""
        if self.state != "idle":
            raise ProtocolError("busy", self._busy_with("save"), msg_id)
        name = unsaved_name(self, msg_id, args)
        if args.discard:  # nothing to write
            return save_unwritten(self, msg_id, args)
        if self.stopping:
            raise ProtocolError("stopping", "the daemon is shutting down; it writes each kept result once more on the "
                                "way out", msg_id)
        self.state = "saving"
        self.current_id, self.current_name = msg_id, name
        self.saving = {"name": name, "as_name": args.as_name, "t_unix_s": time.time()}
        # The shutdown path waits for self.worker (bounded by shutdown_grace_s) and sets abort_evt; a
        # save is not aborted by it: the event only releases a test's injected hang (faults.watch).
        self.abort_evt = threading.Event()
        self.worker = threading.Thread(target=self._save_worker, args=(msg_id, args.model_copy(update={"name": name}),
                                       self.abort_evt), name="sssi-save", daemon=True)
        self.worker.start()
        return _REPLY_LATER

    def _save_worker(self, msg_id: str, args, release: threading.Event) -> None:
        """Write the kept result (``save_unwritten``: on success it leaves ``unsaved`` and is the
        daemon's result) and hand the reply to the command thread."""
        push = self.ctx.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 2000)
        push.connect(_EVENTS_INPROC)
        faults.watch(release)
        ok, reply = False, reply_error(msg_id, "internal", f"the save of {args.name!r} ended without a word")
        try:
            res = save_unwritten(self, msg_id, args)
            ok, reply = True, reply_ok(msg_id, res)
            log.info("saved the result of %r: %s", args.name, res["paths"].get("tiff") or res["paths"].get("fits"),
                     extra={"fields": {"name": args.name, "paths": res["paths"]}})
        except ProtocolError as e:
            reply = reply_error(msg_id, e.code, e.message)
        except Exception as e:  # said; the result leaves ``unsaved`` only once written, so it is kept
            log.exception("save failed")
            kept = (unsaved_hint(args.name, "is still kept", "any") if args.name in self.unsaved
                    else f"the result of {args.name!r} was written (`sssi status` names the last result)")
            reply = reply_error(msg_id, "internal", f"{type(e).__name__}: {e}; {kept}")
        finally:
            faults.unwatch(release)
            try:
                push.send_multipart([b"_saved", json.dumps({"id": msg_id, "data": {"ok": ok}, "final": True}).encode(),
                                     reply])
            except zmq.ZMQError:
                pass  # the daemon stopped without waiting (past shutdown_grace_s): save_at_exit said so
            push.close()

    def _save_done(self, data: dict[str, Any], reply: bytes) -> None:
        """The save ended (the state is idle already: its word was final): reply to whoever asked."""
        self.saving = None
        if not data.get("ok"):
            self.counters["errors"] += 1
        if self._save_reply_to is not None:
            try:
                self.cmd.send_multipart(self._save_reply_to + [reply], flags=zmq.NOBLOCK)
            except zmq.ZMQError:
                pass  # the client went away; `status` and `result` say how it went
            self._save_reply_to = None

    def _capture_ended(self, wait_s: float = 0.0) -> bool:
        """The latest exposure's capture thread has ended (waiting up to ``wait_s``): its put-back is made."""
        return self.capture is None or self.capture.join(wait_s)

    def _refuse_while_capture_reads(self, msg_id: str) -> None:
        """The last exposure ended but its capture is still in the driver (a long download, a blocked read): a
        second burst or a setting on the camera under it would undo what it is about to put back."""
        if not self._capture_ended() or self._closing_camera:  # lost: closed once its capture ends
            name = self.last_result or "the last exposure"
            raise ProtocolError("busy", f"the camera is still busy with the capture of {name} (a long download, or a "
                                "read that has not returned); it puts the camera's settings back when it ends: try "
                                "again in a moment", msg_id)

    def _drop_camera_before_the_result(self, lost: bool) -> bool:
        """A lost camera whose capture has ended is closed now, before its result is said (a client starting
        again on result_ready finds it closed, not busy); True: its capture still reads (a stuck read), so the
        result goes first and the worker then waits to close it (``_drop_camera``), commands busy meanwhile."""
        if lost and self._capture_ended():
            self._drop_camera()
            return False
        self._closing_camera = lost  # before the word that makes the daemon idle
        return lost

    def _drop_camera(self) -> None:
        """After a disconnect the driver is closed; the next command re-opens it. Not under a capture still
        reading (it puts the settings back as it ends): waited for up to shutdown_grace_s, then left open."""
        if not self._capture_ended(self.s.shutdown_grace_s):
            log.error("the camera's capture did not end within shutdown_grace_s; not closing the camera under it")
            return
        if self.driver is not None:
            try:
                self.driver.close()
            except Exception:
                pass

    def _result(self, msg_id: str, args) -> tuple[dict[str, Any], bytes | None]:
        name = args.name or self.last_result
        if name is None:
            raise ProtocolError("no_result", "no exposure has finished yet", msg_id)
        if name in self.unsaved:  # finished, held in memory: not on disk yet
            raise ProtocolError("no_result", unsaved_hint(name, "is not written yet (its write failed)", "any"), msg_id)
        o = self.results.get(name) or self._result_on_disk(name, msg_id)
        res = {"name": o.name, "paths": o.paths, "partial": o.partial, "stop_reason": o.stop_reason,
               "summary": o.summary}
        extra = None
        if args.preview and "preview" in o.paths:
            try:
                extra = Path(o.paths["preview"]).read_bytes()
            except OSError:
                extra = None
        res["preview_attached"] = extra is not None
        return res, extra


    def _result_on_disk(self, name: str, msg_id: str) -> ExposureOutcome:
        """A result of an earlier run of the daemon (results are kept in memory): read back from its
        sidecar, written last, so its presence means the result is complete."""
        try:
            base = safe_output_base(self.s.output_dir, name, overwrite=True)
        except OutputError:
            raise ProtocolError("no_result", f"no result named {name!r}", msg_id) from None
        side = base.with_name(name + ".json")
        if name == self.current_name and self.state != "idle":  # its files (a kept burst) are being written
            raise ProtocolError("no_result", f"{name!r} is still being exposed; its result follows as result_ready",
                                msg_id)
        try:
            o = ExposureOutcome.from_sidecar(name, json.loads(side.read_text()))
        except FileNotFoundError:
            there = sorted(p.name for p in self.s.output_dir.glob(f"{name}.*") if p.suffix != ".json")
            if not there:
                raise ProtocolError("no_result", f"no result named {name!r} in {self.s.output_dir}", msg_id) from None
            burst = (f"; its kept burst can be stacked again: sssi stack {shlex.quote(f'{base}.burst')} -o "
                     f"{shlex.quote(f'{base}.tiff')} --overwrite"
                     if f"{name}.burst" in there else "")
            raise ProtocolError("no_result", f"result {name!r} was not finished (no sidecar {side.name}: its exposure "
                                f"failed, or the daemon stopped while writing it); in {self.s.output_dir}: "
                                f"{', '.join(there)}{burst}; expose again with overwrite to reuse the name",
                                msg_id) from None
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ProtocolError("no_result", f"result {name!r}: its sidecar {side} cannot be read ({e}); the image "
                                "files beside it are as written", msg_id) from None
        return o


def _release_freed_memory() -> None:
    """Hand freed heap back to the OS after an exposure: each one allocates and frees several
    full-size images on worker threads, and glibc keeps per-thread arenas otherwise."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass  # not glibc


def main(args) -> int:
    """Entry point for ``sssi serve`` (args from the CLI parser)."""
    try:
        settings = load_settings(args.config, camera=args.camera, bind=args.bind, events=args.events,
                                 output_dir=args.output_dir, pid_file=args.pid_file, http=getattr(args, "http", None),
                                 log_level="debug" if getattr(args, "verbose", 0) else None)
    except SettingsError as e:
        print(f"sssi serve: error: {e}", file=sys.stderr)
        return 2
    _setup_logging(settings.log_level)
    if "camera" not in settings.model_fields_set:  # the default is the simulator: never silently
        log.warning("no camera chosen (--camera, camera = in the config, or SSSI_CAMERA): serving the simulated "
                    "camera, whose results are synthetic; give --camera gphoto, aravis or v4l2 for a real one")
    try:  # an unknown camera kind or a missing optional package fails now, not at the first expose
        driver = make_driver(settings)
    except (CameraError, ImportError) as e:
        print(f"sssi serve: error: --camera {settings.camera}: {e}", file=sys.stderr)
        return 2
    try:  # every result is written through it: without it each exposure's frames would be lost at the end
        from .. import metadata

        metadata.require()
        if str(settings.camera).startswith("gphoto"):  # a DSLR's RAW frames: else lost once downloaded
            from ..decode import require_rawpy

            require_rawpy()
        if settings.format == "fits":  # each result is written by astropy: else lost at its write
            from ..metadata import require_fits

            require_fits()
    except ImportError as e:
        print(f"sssi serve: error: {e}", file=sys.stderr)
        return 2
    try:
        claim = EndpointClaim([settings.bind, settings.events])
    except EndpointBusy as e:
        print(f"sssi serve: error: {e}", file=sys.stderr)
        return 1
    try:
        return Daemon(settings, driver).run()
    except zmq.ZMQError as e:
        print(f"sssi serve: error: cannot bind {settings.bind} / {settings.events}: {e}; is another daemon running?",
              file=sys.stderr)
        return 1
    except (SettingsError, WebUnavailable) as e:
        print(f"sssi serve: error: {e}", file=sys.stderr)
        return 2
    finally:
        claim.release()
