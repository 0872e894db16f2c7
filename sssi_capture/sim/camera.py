"""The simulated camera: a hand-held camera looking at a simulated scene, with injectable faults.

It behaves like a real driver (settings with ranges, bursts as iterators of frames through
the drivers' shared burst loop, dropped-frame counters, ``interrupt()``), so the daemon's
error paths are tested through the real pipeline.
"""
from __future__ import annotations

import copy
import logging
import math
import queue
import threading
import time
from typing import Any, Iterator

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..drivers.base import Burst, CameraDisconnected, DriverBase, SettingInfo
from ..frames import Frame
from .scene import Scene, SimConfig

log = logging.getLogger("sssi.sim")


class FaultPlan(BaseModel):
    """Faults the simulated camera injects, by frame index within a burst."""

    model_config = ConfigDict(extra="forbid")

    disconnect_at: int | None = Field(None, ge=0, description="raise CameraDisconnected before this frame")
    reconnect_after_s: float = Field(0.0, ge=0, description="camera is unavailable this long after a disconnect")
    corrupt_at: list[int] = Field(default_factory=list, description="frames delivered truncated/garbled")
    blank_at: list[int] = Field(default_factory=list, description="frames delivered black (lens cap)")
    stall_at: int | None = Field(None, ge=0, description="hang before this frame (interrupt() ends it)")
    stall_s: float = Field(0.0, ge=0)
    misalign_at: list[int] = Field(default_factory=list, description="frames replaced by an unrelated scene")
    bursts: int = Field(1, ge=0, description="faults apply to this many bursts after start, then the camera is healthy")
    close_s: float = Field(0.0, ge=0, description="closing the camera takes this long, as a USB camera's does")


_FORMATS = {"mono8": (False, 8), "mono12": (False, 12), "mono16": (False, 16), "rgb8": (True, 8), "rgb16": (True, 16)}


class SyntheticCamera(DriverBase):
    """A hand-held camera looking at a simulated scene.

    Parameters
    ----------
    sim : SimConfig or dict, optional
        Scene, shake, noise and timing.
    realtime : bool
        Deliver frames at the camera's pace (each at its exposure's end) rather than as fast as
        rendered. Frames are then rendered ahead on a worker thread by the fast renderer
        (:meth:`Scene.fast_frame`, ~10-20 ms at 1080p colour); one not ready by its read-out is
        dropped and counted (``render_behind``, or ``host_behind`` when the frames before it
        were not taken in time), never delivered late.
    prerender : int
        Render this many distinct frames up front and cycle through them; lets the fake
        camera run at hundreds of fps for throughput tests.
    faults : FaultPlan or dict, optional
    """

    name = "fake"

    def __init__(self, sim: SimConfig | dict | None = None, realtime: bool = False, prerender: int = 0,
                 faults: FaultPlan | dict | None = None):
        super().__init__()
        self.sim = sim if isinstance(sim, SimConfig) else SimConfig(**(sim or {}))
        self.realtime = realtime
        self.prerender = prerender
        self.faults = faults if isinstance(faults, FaultPlan) else FaultPlan(**(faults or {}))
        self._unavailable_until = 0.0
        self._bursts_started = 0
        self._gain_db, self._iso = 0.0, 100
        self.scene: Scene | None = None

    def open(self) -> None:
        if time.monotonic() < self._unavailable_until:
            raise CameraDisconnected("fake camera is disconnected; it comes back shortly, then open it again")
        super().open()
        if self.realtime and not self.prerender:
            self._realtime_scene(self.sim)  # a warm camera: the first burst starts at once

    def close(self) -> None:
        if self.faults.close_s:  # even after a disconnect: releasing a vanished USB device is slow too
            time.sleep(self.faults.close_s)
        super().close()

    def identity(self) -> dict[str, str]:
        return {"make": "sssi-capture", "model": "simulated camera"}  # so that no result passes for a real one's

    def settings(self) -> dict[str, SettingInfo]:
        s = self.sim
        fmt = ("rgb" if s.color else "mono") + str(s.bit_depth)
        return {
            "exposure_s": SettingInfo("exposure_s", "float", s.exposure_s, 1e-5, 10.0),
            "interval_s": SettingInfo("interval_s", "float", s.interval_s, 1e-4, 60.0),
            "gain_db": SettingInfo("gain_db", "float", self._gain_db, 0.0, 24.0),
            "iso": SettingInfo("iso", "choice", self._iso, choices=[100, 200, 400, 800, 1600, 3200, 6400]),
            "pixel_format": SettingInfo("pixel_format", "choice", fmt, choices=list(_FORMATS)),
            "width": SettingInfo("width", "int", s.width, 64, 8192),
            "height": SettingInfo("height", "int", s.height, 64, 8192),
        }

    def configure(self, **values: Any) -> None:
        self.check_settings(values)
        upd: dict[str, Any] = {}
        for k, v in values.items():
            if k == "pixel_format":
                upd["color"], upd["bit_depth"] = _FORMATS[v]
            elif k in ("gain_db", "iso"):
                self._gain_db = float(values.get("gain_db", self._gain_db))
                self._iso = int(values.get("iso", self._iso))
                gain = 10 ** (self._gain_db / 20) * self._iso / 100
                upd["photons_full"] = 4000.0 / gain  # more gain: fewer photons fill the scale
            else:
                upd[k] = v
        if "exposure_s" in upd and "interval_s" not in upd and upd["exposure_s"] > self.sim.interval_s:
            upd["interval_s"] = upd["exposure_s"]
        self.sim = SimConfig(**{**self.sim.model_dump(), **upd})

    def _pool(self, cfg: SimConfig, n: int) -> list[Frame]:
        """Pre-rendered frames, kept while the settings stay the same (a warm camera). Filled as
        the first burst asks for them (see ``_pooled``), so that rendering never holds up an
        interrupt for more than one frame."""
        key = cfg.model_copy(update={"n_frames": 0}).model_dump_json()
        if getattr(self, "_pool_key", None) != key:
            self._scene = Scene(cfg.model_copy(update={"n_frames": max(n, self.prerender)}))
            self._pool_frames = []
            self._pool_key = key
        return self._pool_frames

    def _pooled(self, pool: list[Frame], k: int) -> Frame:
        while len(pool) <= min(k, self.prerender - 1):  # in order, also past frames a real-time burst skipped
            j = len(pool)
            pool.append(self._scene.fast_frame(j) if self.realtime else self._scene.frame(j))
        return pool[k % self.prerender] if k >= self.prerender else pool[k]

    # ------------------------------------------------------------------ the burst (DriverBase.frames runs it)
    def _configure_burst(self, exposure_s: float | None, interval_s: float | None) -> None:
        """A burst's exposure and interval are for that burst only; the camera's settings stay. They
        are held to the camera's ranges as ``configure`` holds them (a real camera refuses too)."""
        self.check_settings({k: v for k, v in (("exposure_s", exposure_s), ("interval_s", interval_s)) if v is not None})
        upd: dict[str, Any] = {}
        if exposure_s is not None:
            upd["exposure_s"] = exposure_s
        if interval_s is not None:
            upd["interval_s"] = interval_s
        elif exposure_s is not None and exposure_s > self.sim.interval_s:
            upd["interval_s"] = exposure_s
        self._burst_cfg = SimConfig(**{**self.sim.model_dump(), **upd})

    def _begin_burst(self) -> float:
        return self._burst_cfg.interval_s

    def _raw_frames(self, burst: Burst) -> Iterator[Frame]:
        n = burst.n_frames
        cfg = SimConfig(**{**self._burst_cfg.model_dump(), "n_frames": n})
        pool = self._pool(cfg, n) if self.prerender else None
        self.scene = scene = self._scene if pool is not None else self._realtime_scene(cfg) if self.realtime \
            else Scene(cfg)
        self._bursts_started += 1
        f = self.faults if self._bursts_started <= self.faults.bursts else FaultPlan()
        if pool is not None:
            def render(k: int) -> Frame:
                return self._pooled(pool, k).replace(t_start_s=k * cfg.interval_s)  # the base numbers it
        else:
            render = scene.fast_frame if self.realtime else scene.frame
        if not self.realtime:
            for k in range(n):
                if not self._fault_before(f, k):
                    return
                yield self._faulted(f, k, render(k), cfg)
            return
        yield from self._paced(f, n, cfg, render)

    def _realtime_scene(self, cfg: SimConfig) -> Scene:
        """The burst's scene, sharing the world and the fast renderer's layers with the burst
        before while the settings stay the same (building them takes ~0.8 s at 1080p colour).
        Times (n_frames, exposure_s, interval_s) don't change what is built."""
        key = cfg.model_copy(update={"n_frames": 1, "exposure_s": 1.0, "interval_s": 1.0}).model_dump_json()
        if getattr(self, "_rt_key", None) != key:
            self._rt_scene = Scene(cfg)
            self._rt_scene._fast_layers()
            self._rt_key = key
        sc = copy.copy(self._rt_scene)
        sc.cfg = cfg  # this burst's length, for its truths
        return sc

    def _fault_before(self, f: FaultPlan, k: int) -> bool:
        """The faults that come before frame k (a disconnect raises); False if interrupted in a stall."""
        if f.disconnect_at is not None and k == f.disconnect_at:
            self._unavailable_until = time.monotonic() + f.reconnect_after_s
            self._is_open = False
            raise CameraDisconnected(f"fake camera disconnected before frame {k} (injected fault)")
        if f.stall_at is not None and k == f.stall_at and not self._sleep(f.stall_s):
            return False  # interrupted while hanging
        return True

    def _faulted(self, f: FaultPlan, k: int, fr: Frame, cfg: SimConfig) -> Frame:
        if k in f.misalign_at:
            other = Scene(cfg.model_copy(update={"seed": cfg.seed + 1000 + k, "shake_px": 0}))
            fr = fr.replace(pixels=other.encode(other.expose(0)))
        if k in f.blank_at:
            fr = fr.replace(pixels=np.zeros_like(fr.pixels))
        if k in f.corrupt_at:
            # A truncated transfer: the bottom part of the frame never arrived.
            pix = fr.pixels.copy()
            pix[pix.shape[0] // 3:] = 0
            fr = fr.replace(pixels=pix, metadata={**fr.metadata, "corrupt": "truncated"})
        return fr

    def _paced(self, f: FaultPlan, n: int, cfg: SimConfig, render) -> Iterator[Frame]:
        """Frames at the camera's pace: frame k is read out at ``t0 + k * interval_s + exposure_s``.

        A worker thread renders ahead into a small bounded queue, so rendering overlaps the wait
        for the next read-out. A frame whose read-out passed before it could be made is lost, as a
        real camera's would be, counted in ``stats.dropped_reasons`` and logged once per burst:
        ``render_behind`` when rendering was too slow for the rate, ``host_behind`` when the queue
        was full because nobody had taken the frames before (a real camera with all its buffers in
        use). Its time slot stays empty (the frames after it keep their own times), so a slow host
        shows as dropped frames, never as a camera that silently runs slower.
        """
        ahead: queue.Queue = queue.Queue(maxsize=3)
        stop = threading.Event()
        clock: dict[str, float] = {}  # t0: the burst's start on the host clock, set by the first frame
        behind = {"render_behind": 0, "host_behind": 0}
        full = [False]  # the worker's last hand-over found the queue full: the taker is behind

        def work() -> None:
            try:
                k = 0
                while k < n and not stop.is_set():
                    if "t0" in clock:
                        # The first frame that can still be read out on time (plus a render's worth).
                        late = time.monotonic() - clock["t0"] - cfg.exposure_s
                        first_on_time = math.ceil(late / cfg.interval_s) if late > 0 else 0
                        if first_on_time > k:
                            skip = min(first_on_time, n) - k
                            behind["host_behind" if full[0] else "render_behind"] += skip
                            k += skip
                            if k >= n:
                                break
                    fr = render(k)
                    if "t0" not in clock:
                        clock["t0"] = time.monotonic()  # the camera is ready: frame 0 starts exposing now
                    full[0] = ahead.full()
                    if not _put(ahead, (k, fr), stop):
                        return
                    k += 1
                _put(ahead, None, stop)
            except BaseException as e:  # noqa: BLE001 - handed to the burst, which raises it
                _put(ahead, e, stop)

        worker = threading.Thread(target=work, name="sssi-sim-render", daemon=True)
        worker.start()
        reported = {"render_behind": 0, "host_behind": 0}
        why = {"render_behind": "rendering is too slow for this rate and frame size; ask for a lower rate or "
                                "a smaller frame",
               "host_behind": "frames were not taken in time (the pipeline fell behind)"}

        def count() -> None:
            for reason, n_dropped in behind.items():
                if n_dropped > reported[reason]:
                    self.stats.drop(reason, n_dropped - reported[reason])
                    if not reported[reason]:
                        log.warning("simulated camera at %.0f fps, %dx%d: %d frame(s) dropped so far (%s): %s",
                                    1 / cfg.interval_s, cfg.width, cfg.height, n_dropped, reason, why[reason])
                    reported[reason] = n_dropped

        try:
            done = 0
            while True:
                try:
                    item = ahead.get(timeout=self.wait_slice_s)
                except queue.Empty:
                    if self.interrupted:
                        return
                    continue
                if item is None:
                    return
                if isinstance(item, BaseException):
                    raise item
                k, fr = item
                for j in range(done, k + 1):  # faults of frames skipped too: a disconnect still comes
                    hung_from = time.monotonic()
                    if not self._fault_before(f, j):
                        return
                    if j == f.stall_at:
                        clock["t0"] += time.monotonic() - hung_from  # the camera's clock restarts after a hang
                done = k + 1
                if not self._sleep(clock["t0"] + k * cfg.interval_s + cfg.exposure_s - time.monotonic()):
                    return  # interrupted while the frame was exposing
                count()
                yield self._faulted(f, k, fr, cfg)
        finally:
            stop.set()
            while True:  # unblock a worker waiting to put
                try:
                    ahead.get_nowait()
                except queue.Empty:
                    break
            worker.join()
            count()


def _put(q: queue.Queue, item, stop: threading.Event) -> bool:
    """Put into a bounded queue, giving up (False) once ``stop`` is set."""
    while not stop.is_set():
        try:
            q.put(item, timeout=0.05)
            return True
        except queue.Full:
            continue
    return False
