"""The web process's link to the daemon, and the live state it fans out to browsers.

``DaemonLink`` is a client of the daemon's protocol (DEALER for commands, SUB for events) on
asyncio. ``Hub`` turns the daemon's events into page messages (``models.Page*``), keeps what a
newly opened page needs (the exposure so far, the last preview, the last result) and hands each
message, serialised once, to every browser's own queue. A browser's queue is drained by its own
task; one that falls behind (its queue too long, or one send taking longer than
``stall_timeout_s``) is dropped, and no other browser, nor the daemon, waits for it.
"""
from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import time
import uuid
from pathlib import Path
from typing import Any, Callable

import zmq
import zmq.asyncio
from pydantic import ValidationError

from .models import (DaemonEvent, DaemonReply, DaemonRequest, PageClosing, PageError, PageExposure, PageFrame, PageHello,
                     PagePreview, PageProgress, PageResult, PageState, PageWriting, ResultFiles, WebConfig)

log = logging.getLogger("sssi.web")

_FRAMES_KEPT = 20000  # per exposure, for the trajectory plot of a page opened late
_FRAMES_IN_HELLO = 3000
_INTAKE_S = 0.02  # the daemon's events are read in batches at most this often (a 1080p frame takes ~5 ms)
_BATCH_S = 0.1  # a page gets at most ten batches of reports a second (and each preview as it comes)


class DaemonCallError(Exception):
    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code, self.message = code, message


class DaemonLink:
    def __init__(self, cfg: WebConfig):
        self.cfg = cfg
        self.ctx = zmq.asyncio.Context()
        self.dealer = self.ctx.socket(zmq.DEALER)
        self.dealer.setsockopt(zmq.LINGER, 0)
        self.dealer.connect(cfg.command)
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt(zmq.RCVHWM, 100000)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.connect(cfg.events)
        self._sub_now = zmq.Socket.shadow(self.sub.underlying)  # the same socket, for reads that never wait
        self._pending: dict[str, asyncio.Future] = {}
        self._reader: asyncio.Task | None = None

    def start(self) -> None:
        self._reader = asyncio.get_running_loop().create_task(self._read_replies(), name="daemon-replies")

    async def _read_replies(self) -> None:
        while True:
            frames = await self.dealer.recv_multipart()
            try:
                rep = DaemonReply.model_validate_json(frames[0])
            except ValidationError as e:
                log.warning("unreadable reply from the daemon", extra={"fields": {"error": str(e)[:300]}})
                continue
            fut = self._pending.pop(rep.id, None) if rep.id is not None else None
            if fut is not None and not fut.done():
                fut.set_result((rep, frames[1:]))

    async def call(self, cmd: str, args: dict[str, Any] | None = None, timeout_s: float | None = None
                   ) -> tuple[dict[str, Any], list[bytes]]:
        """One command; its result and any extra frames. Raises DaemonCallError (code, message)."""
        msg_id = "web-" + uuid.uuid4().hex[:12]
        fut = asyncio.get_running_loop().create_future()
        self._pending[msg_id] = fut
        body = DaemonRequest(v=1, id=msg_id, cmd=cmd, args=args or {}).model_dump_json().encode()
        await self.dealer.send(body)
        timeout = self.cfg.command_timeout_s if timeout_s is None else timeout_s
        try:
            rep, extra = await asyncio.wait_for(fut, timeout)
        except asyncio.TimeoutError:
            raise DaemonCallError("daemon_timeout", f"the daemon did not answer {cmd!r} within {timeout:g} s; is "
                                  "`sssi serve` still running? (see its log)") from None
        finally:
            self._pending.pop(msg_id, None)
        if not rep.ok:
            err = rep.error
            raise DaemonCallError(err.code if err else "error", err.message if err else "?")
        return rep.result or {}, extra

    async def next_events(self) -> list[tuple[DaemonEvent, bytes | None]]:
        """The events waiting (at least one): woken once, then read without the event loop's round trips."""
        await self.sub.poll(flags=zmq.POLLIN)
        got = []
        for _ in range(1000):
            try:
                frames = self._sub_now.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                break
            try:
                got.append((DaemonEvent.model_validate_json(frames[1]), frames[2] if len(frames) > 2 else None))
            except (ValidationError, IndexError) as e:
                log.warning("unreadable event from the daemon", extra={"fields": {"error": str(e)[:300]}})
        return got

    def close(self) -> None:
        if self._reader is not None:
            self._reader.cancel()
        self.dealer.close(0)
        self.sub.close(0)
        self.ctx.term()


class Browser:
    """One page's WebSocket: a queue of serialised messages and the latest preview, sent by its own task."""

    def __init__(self, hub: "Hub", send_text: Callable, send_bytes: Callable, close: Callable, peer: str):
        self.hub, self._send_text, self._send_bytes, self._close = hub, send_text, send_bytes, close
        self.peer = peer
        self.items: list[str] = []
        self.preview: tuple[str, bytes] | None = None
        self.wake = asyncio.Event()
        self._got_preview = asyncio.Event()
        self.dropped: str | None = None
        self.task: asyncio.Task | None = None

    def push(self, text: str) -> None:
        if self.dropped:
            return
        self.items.append(text)
        if len(self.items) > self.hub.cfg.max_queued_messages:
            self.hub.drop(self, f"fell {len(self.items)} messages behind")
            return
        self.wake.set()

    def push_preview(self, meta: str, jpeg: bytes) -> None:
        if not self.dropped:
            self.preview = (meta, jpeg)  # a slow page skips previews, never piles them up
            self.wake.set()
            self._got_preview.set()

    async def _preview_arrives(self) -> None:
        self._got_preview.clear()
        if self.preview is None:
            await self._got_preview.wait()

    async def run(self) -> None:
        timeout = self.hub.cfg.stall_timeout_s
        loop = asyncio.get_running_loop()
        last = 0.0
        try:
            while True:
                await self.wake.wait()
                # Reports are sent at most every _BATCH_S, together; a preview goes at once (with them).
                hold = last + _BATCH_S - loop.time()
                if hold > 0 and self.preview is None:
                    with contextlib.suppress(asyncio.TimeoutError):
                        await asyncio.wait_for(self._preview_arrives(), hold)
                self.wake.clear()
                last = loop.time()
                items, self.items = self.items, []
                preview, self.preview = self.preview, None
                if preview is not None:
                    items.append(preview[0])
                if items:
                    await asyncio.wait_for(self._send_text("[" + ",".join(items) + "]"), timeout)
                if preview is not None:
                    await asyncio.wait_for(self._send_bytes(preview[1]), timeout)
        except asyncio.TimeoutError:
            self.hub.drop(self, f"took longer than {timeout:g} s to take a message (stalled)")
        except asyncio.CancelledError:
            raise
        except Exception as e:  # the socket went away under us
            self.hub.drop(self, f"gone ({type(e).__name__})")


class Hub:
    def __init__(self, cfg: WebConfig):
        self.cfg = cfg
        self.link = DaemonLink(cfg)
        self.output_dir = Path(cfg.output_dir)
        self.browsers: set[Browser] = set()
        self.state = "unknown"
        self.uptime_s: float | None = None
        self.exposure: PageExposure | None = None
        self.progress: PageProgress | None = None
        self.frames: collections.deque[PageFrame] = collections.deque(maxlen=_FRAMES_KEPT)
        self.frames_total = 0
        self._captured: dict[int, tuple[float, int]] = {}
        self.preview: tuple[PagePreview, bytes] | None = None
        self.result: PageResult | None = None
        self.errors: collections.deque[PageError] = collections.deque(maxlen=20)
        self.reachable = False
        self._tasks: list[asyncio.Task] = []
        self.counters = {"events": 0, "browsers_dropped": 0}

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        self.link.start()
        loop = asyncio.get_running_loop()
        self._tasks.append(loop.create_task(self._events(), name="daemon-events"))
        self._tasks.append(loop.create_task(self._refresh_loop(), name="daemon-status"))

    async def stop(self) -> None:
        for b in list(self.browsers):
            self.drop(b, "the daemon is stopping", code=1001)
        for t in self._tasks:
            t.cancel()
        self.link.close()

    async def _refresh_loop(self) -> None:
        """Status now and then: right after start (events before it were missed) and while exposing,
        in case the SUB socket dropped an event."""
        first = True
        while True:
            try:
                await self.refresh(with_result=first)
                first = False
            except DaemonCallError as e:
                if self.reachable:
                    log.warning("daemon not answering", extra={"fields": {"error": e.message}})
                self.reachable = False
            await asyncio.sleep(0.5 if first else 2.0)

    async def refresh(self, with_result: bool = False) -> None:
        st, _ = await self.link.call("status")
        self.reachable = True
        state = st.get("state", "unknown")
        exp = st.get("exposure")
        if state != "idle" and exp and (self.exposure is None or self.exposure.id != exp.get("id")):
            self.exposure = PageExposure(id=exp.get("id"), name=exp.get("name") or "?")
        if exp and exp.get("frames") is not None and self.progress is None:
            self.progress = PageProgress(frames=exp["frames"], accepted=exp.get("accepted", 0),
                                         expected=exp.get("expected"), integrated_s=exp.get("integrated_s", 0.0),
                                         eta_s=exp.get("eta_s"), t_unix_s=time.time())
        self._set_state(state, st.get("uptime_s"))
        if with_result and st.get("last_result") and self.result is None:
            await self._fetch_result(st["last_result"], announce=False)

    # ------------------------------------------------------------------ browsers
    def add(self, b: Browser) -> None:
        """Registers a browser and queues its hello (and the last preview) in one step, so that it
        sees every event after the snapshot and none twice."""
        self.browsers.add(b)
        b.push(self.hello().model_dump_json())
        if self.preview is not None:
            meta, jpeg = self.preview
            b.push_preview(meta.model_dump_json(), jpeg)
        b.task = asyncio.get_running_loop().create_task(b.run(), name=f"browser-{b.peer}")
        log.info("browser connected", extra={"fields": {"peer": b.peer, "browsers": len(self.browsers)}})

    def drop(self, b: Browser, why: str, code: int = 1008) -> None:
        if b.dropped:
            return
        b.dropped = why
        self.browsers.discard(b)
        if why != "closed":
            self.counters["browsers_dropped"] += 1
            log.warning("browser dropped", extra={"fields": {"peer": b.peer, "why": why, "browsers": len(self.browsers)}})
        else:
            log.info("browser closed", extra={"fields": {"peer": b.peer, "browsers": len(self.browsers)}})
        if b.task is not None and b.task is not asyncio.current_task():
            b.task.cancel()
        asyncio.get_running_loop().create_task(self._close_quietly(b, code, why))

    @staticmethod
    async def _close_quietly(b: Browser, code: int, why: str) -> None:
        try:
            await asyncio.wait_for(b._close(code, why[:120]), 2.0)
        except Exception:
            pass

    def hello(self) -> PageHello:
        frames = list(self.frames)[-_FRAMES_IN_HELLO:]
        return PageHello(version=self.cfg.version, state=self.state, browsers=len(self.browsers),
                         exposure=self.exposure, progress=self.progress, frames=frames, frames_total=self.frames_total,
                         preview_seq=self.preview[0].seq if self.preview else None, result=self.result,
                         errors=list(self.errors), output_dir=str(self.output_dir), daemon_reachable=self.reachable)

    def _broadcast(self, msg) -> None:
        text = msg.model_dump_json()
        for b in list(self.browsers):
            b.push(text)

    def _set_state(self, state: str, uptime_s: float | None = None) -> None:
        self.state = state
        self.uptime_s = uptime_s
        self._broadcast(PageState(state=state, uptime_s=uptime_s, browsers=len(self.browsers)))

    # ------------------------------------------------------------------ daemon events -> pages
    async def _events(self) -> None:
        while True:
            for ev, blob in await self.link.next_events():
                try:
                    self._on_event(ev, blob)
                except (ValidationError, KeyError, TypeError, ValueError) as e:  # a new field or a bug: said, not fatal
                    log.warning("event not shown", extra={"fields": {"type": ev.type, "error": str(e)[:300]}})
            await asyncio.sleep(_INTAKE_S)  # let the next events gather: one wake-up for many

    def _on_event(self, ev: DaemonEvent, blob: bytes | None) -> None:
        self.counters["events"] += 1
        d = ev.data
        kind = ev.type
        if kind == "heartbeat":
            self.reachable = True
            self._set_state(d.get("state", self.state), d.get("uptime_s"))
        elif kind == "exposure_started":
            self.exposure = PageExposure(id=ev.id, name=d["name"], n_frames=d.get("n_frames"), total_s=d.get("total_s"),
                                         exposure_s=d.get("exposure_s"), interval_s=d.get("interval_s"),
                                         blur_fill=d.get("blur_fill"))
            self.progress = None
            self.frames.clear()
            self.frames_total = 0
            self._captured.clear()
            self.preview = None
            self.errors.clear()
            self._broadcast(self.exposure)
            self._set_state("exposing")
        elif kind == "frame_captured":
            self._captured[d["seq"]] = (d.get("t_start_s"), d.get("dropped"))
            if len(self._captured) > 4096:  # frames never aligned (dropped): forget the oldest
                self._captured.pop(next(iter(self._captured)))
        elif kind == "frame_aligned":
            t_start, dropped = self._captured.pop(d["seq"], (None, None))
            fr = PageFrame(seq=d["seq"], t_start_s=t_start, accepted=d["accepted"], reason=d.get("reason"),
                           detail=d.get("detail"), shift_px=d.get("shift_px"), shift_xy_px=d.get("shift_xy_px"),
                           rotation_deg=d.get("rotation_deg"), correlation=d.get("correlation"), dropped=dropped,
                           stars=d.get("stars"), fwhm_px=d.get("fwhm_px"))
            self.frames.append(fr)
            self.frames_total += 1
            self._broadcast(fr)
        elif kind == "progress":
            self.progress = PageProgress(frames=d["frames"], accepted=d["accepted"], expected=d.get("expected"),
                                         integrated_s=d["integrated_s"], eta_s=d.get("eta_s"), t_unix_s=ev.t)
            self._broadcast(self.progress)
        elif kind == "preview" and blob is not None:
            meta = PagePreview(seq=d["seq"], bytes=len(blob), t_unix_s=ev.t)
            self.preview = (meta, blob)
            text = meta.model_dump_json()
            for b in list(self.browsers):
                b.push_preview(text, blob)
        elif kind == "closing":
            self._broadcast(PageClosing(frames=d.get("frames"), accepted=d.get("accepted"), blur_fill=d.get("blur_fill")))
            self._set_state("closing")
        elif kind == "writing":
            self._broadcast(PageWriting(name=d.get("name")))
            self._set_state("writing")
        elif kind == "error":
            err = PageError(code=d.get("code", "error"), message=d.get("message", "?"), final=ev.final,
                            name=d.get("name"), stage=d.get("stage"))
            self.errors.append(err)
            self._broadcast(err)
            if ev.final:
                self._set_state("idle")
        elif kind == "result_ready":
            self._set_state("idle")
            asyncio.get_running_loop().create_task(self._fetch_result(d["name"], announce=True, ready=d))

    async def _fetch_result(self, name: str, announce: bool, ready: dict[str, Any] | None = None) -> None:
        try:
            res, _ = await self.link.call("result", {"name": name})
        except DaemonCallError as e:
            if ready is None:
                return
            log.warning("result not fetched", extra={"fields": {"name": name, "error": e.message}})
            res = {"name": name, "paths": ready.get("paths", {}), "partial": ready.get("partial", False),
                   "stop_reason": ready.get("stop_reason", "?"), "summary": {}}
        self.result = PageResult(name=res["name"], partial=bool(res.get("partial")),
                                 stop_reason=str(res.get("stop_reason")), files=self.files_of(res.get("paths") or {}),
                                 summary=_brief_summary(res.get("summary") or {}))
        if announce:
            self._broadcast(self.result)

    def files_of(self, paths: dict[str, str]) -> ResultFiles:
        """The daemon's result paths as names in the output folder (anything elsewhere is left out)."""
        out = {}
        for key, p in paths.items():
            path = Path(p)
            if key in ResultFiles.model_fields and path.parent.resolve() == self.output_dir.resolve():
                out[key] = path.name
        return ResultFiles(**out)


def _brief_summary(s: dict[str, Any]) -> dict[str, Any]:
    keep = ("frames_seen", "frames_accepted", "frames_rejected", "rejected_by_reason", "integrated_exposure_s",
            "blur_fill", "timings_s", "stop_reason", "partial", "errors", "dropped")
    return {k: s[k] for k in keep if k in s}
