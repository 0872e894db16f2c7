"""One synthetic long exposure, end to end: driver -> ring buffer -> stacker -> blur fill -> output.

Threads: the driver runs on a capture thread that only talks to the ring buffer, so a
slow stacker never stalls the camera (``block`` policy: the producer waits; ``drop_oldest``:
frames are dropped and counted). Registration runs on the stacker's helper thread
(``TwoStage``), the blur fill on its own worker. The calling thread takes frames off the
ring, commits them, and sends every event (a ZeroMQ socket is not thread-safe).

One way to stop: the exposure's ``abort`` event. An abort, a stall, a failing stage, a
broken event channel or Ctrl-C all set it; every thread then ends within a bound, frames
already captured are stacked for at most ``drain_budget_s`` (the rest are reported as
dropped), and the frames stacked so far are written out, marked partial.
"""
from __future__ import annotations

import datetime
import errno
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from . import __version__, faults
from .faults import STAGE_NAMES
from .blurfill import BlurConfig, make_blur_fill
from .denoise import DenoiseConfig, Denoiser
from .drivers.base import BadInput, CameraDisconnected, CameraError, Driver, UnsupportedSetting, no_frame_limit_s
from .frames import Frame, FrameReport, InputRefused, StackResult, StageFailed, StopReason
from .notation import parse_align_to
from .output import OutputError, atomic_write_bytes, encode_preview, safe_output_base, write_json, write_result
from .unwritten import UnwrittenResult, write_error_code
from .ringbuffer import Closed, OverflowPolicy, RingBuffer
from .stacker import IncrementalStacker, StackConfig, TwoStage
from .subject import KeepSubject
from .calibrate import CalibrationConfig, calibration_for

Emit = Callable[[str, dict[str, Any]], None]
log = logging.getLogger("sssi.exposure")


class _Observers:
    """Hands each aligned frame to several observers (the blur fill, the denoiser's noise meter)."""

    def __init__(self, *observers):
        self.observers = [o for o in observers if o is not None]

    def observe(self, frame) -> None:
        for o in self.observers:
            o.observe(frame)


#: A live session's frame budget: the driver is asked for this many and the session ends on ``stop``.
LIVE_MAX_FRAMES = 100_000


class ExposureRequest(BaseModel):
    """What a caller asks for: a burst by frame count or by total time, or a live session
    (``until_stopped``) that runs until it is stopped."""

    model_config = ConfigDict(extra="forbid")

    n_frames: int | None = Field(None, ge=1, le=100_000)
    total_s: float | None = Field(None, gt=0, le=24 * 3600)
    exposure_s: float | None = Field(None, gt=0, le=60)
    interval_s: float | None = Field(None, gt=0, le=600)
    blur_fill: Literal["off", "paper", "auto"] = "auto"
    denoise: Literal["off", "auto"] = "off"
    name: str | None = Field(None, min_length=1, max_length=128)
    keep_raw: bool = False
    overwrite: bool = False
    bits: Literal[16, 32] = 32
    align_to: str | None = Field(None, max_length=80, description="this exposure registers to: background, subject "
                                 "or subject:X,Y,W,H (default: the daemon's [stack] align_to)")

    @field_validator("align_to")
    @classmethod
    def _align_to(cls, v: str | None) -> str | None:
        if v is not None:
            parse_align_to(v)  # raises naming what is allowed
        return v
    until_stopped: bool = Field(False, description="a live session: frames until stopped (stop ends it as "
                                "complete), a preview after every frame")

    @model_validator(mode="after")
    def _one_length(self) -> "ExposureRequest":
        if self.until_stopped:
            if self.n_frames is not None or self.total_s is not None:
                raise ValueError("until_stopped runs until stopped: give no n_frames or total_s with it")
        elif (self.n_frames is None) == (self.total_s is None):
            raise ValueError("give exactly one of n_frames or total_s (or until_stopped for a live session)")
        if self.exposure_s and self.interval_s and self.exposure_s > self.interval_s:
            raise ValueError("exposure_s must not exceed interval_s")
        return self


class PipelineConfig(BaseModel):
    """How the pipeline runs an exposure (what is asked for is the ``ExposureRequest``)."""

    model_config = ConfigDict(extra="forbid")

    stack: StackConfig = Field(default_factory=StackConfig)
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)
    blur: BlurConfig = Field(default_factory=BlurConfig)
    denoise: DenoiseConfig = Field(default_factory=DenoiseConfig)
    ring_capacity: int = Field(32, ge=1, le=4096, description="frames the ring buffer holds")
    ring_policy: OverflowPolicy = OverflowPolicy.BLOCK
    frame_timeout_s: float = Field(10.0, gt=0, le=3600, description="no frame for this long: the camera stalled")
    preview_every_s: float = Field(0.0, ge=0, description="live preview events at most this often; 0: none")
    drain_budget_s: float = Field(0.25, ge=0, le=60, description="after an abort, frames already captured are "
                                  "stacked for at most this long; the rest are reported as dropped")
    output_format: Literal["tiff", "fits"] = Field("tiff", description="the result's file: linear TIFF (ICC + EXIF) "
                                                   "or FITS (float32, EXPTIME, DATE-OBS, per-frame table)")
    output_suffix: str | None = Field(None, pattern=r"(?i)^\.(tiff?|fits?|fts)$",
                                      description="the result file's suffix as asked, its case too (default "
                                                  ".tiff / .fits)")


@dataclass
class ExposureOutcome:
    name: str
    paths: dict[str, str]
    partial: bool
    stop_reason: StopReason
    summary: dict[str, Any] = field(default_factory=dict)
    unwritten: list[UnwrittenResult] = field(default_factory=list)  # NAME_partN segments not written: write again

    @classmethod
    def from_sidecar(cls, name: str, sidecar: dict[str, Any], paths: dict[str, str] | None = None) -> ExposureOutcome:
        """The outcome a result's sidecar records (one read back from disk, or a kept result's once
        written to ``paths``); its summary is the sidecar less :data:`SIDECAR_RECORD_KEYS`.

        Raises
        ------
        KeyError, ValueError, TypeError
            A sidecar without ``paths`` (when not given), ``partial`` or a known ``stop_reason``.
        """
        if "segment" in sidecar and "partial" not in sidecar:  # a slew's NAME_partN written before it said so: whole
            sidecar = {**sidecar, "partial": False, "stop_reason": StopReason.COMPLETE.value}
        return cls(name=name, paths=dict(sidecar["paths"] if paths is None else paths),
                   partial=bool(sidecar["partial"]), stop_reason=StopReason(sidecar["stop_reason"]),
                   summary={k: v for k, v in sidecar.items() if k not in SIDECAR_RECORD_KEYS})


#: The sidecar's keys that are the exposure's record beside its summary (``ExposureOutcome.summary``),
#: here and as ``write_result`` adds them: a result read back from its sidecar is told apart by them.
SIDECAR_RECORD_KEYS = ("version", "request", "stack_config", "calibration_config", "output", "frames",
                       "segments", "segment", "input", "raw_burst", "paths", "format", "tiff_writer")


class ExposureFailed(RuntimeError):
    """Nothing usable came out (no frame accepted, or the result could not be written)."""

    def __init__(self, message: str, reason: str, summary: dict[str, Any] | None = None, stage: str | None = None):
        super().__init__(message)
        self.reason = reason
        self.summary = summary or {}
        self.stage = stage  # the pipeline stage that failed, when one did
        self.unwritten: UnwrittenResult | None = None  # a finished result its write lost: write it again
        self.unwritten_segments: list[UnwrittenResult] = []  # NAME_partN segments (slews) not written: the same


def default_name() -> str:
    return time.strftime("sssi_%Y%m%d_%H%M%S") + f"_{int(time.time() * 1000) % 1000:03d}"


def _aside_name(folder: Path) -> Path:
    """``NAME.burst.replaced-YYYYmmddTHHMMSS`` beside ``folder`` (``-2``, ``-3``... if taken): where an
    overwrite puts the earlier run's kept frames."""
    return _unused(folder.with_name(f"{folder.name}.replaced-{time.strftime('%Y%m%dT%H%M%S')}"))


def _unused(path: Path) -> Path:
    """``path``, or ``path-2``, ``path-3``... if taken (a killed run's frames are never written into)."""
    cand, n = path, 1
    while cand.exists():
        n += 1
        cand = path.with_name(f"{path.name}-{n}")
    return cand


class _RawKeeper:
    """Keeps a burst in ``NAME.burst/`` with ``burst.json`` so that ``sssi stack NAME.burst`` replays it.

    A camera that makes files (gphoto) writes its own bytes there, fsynced before it deletes them
    from the camera (``Driver.keep_originals``); the keeper then only records them. Frames that
    are buffers (machine vision, the simulated camera) are written losslessly as 16-bit or 8-bit TIFF.
    With overwrite, an earlier run's ``NAME.burst`` is moved aside only once this run keeps a frame.
    """

    CHECKPOINT_S = 1.0  # burst.json is rewritten at most this often while frames are kept

    def __init__(self, folder: Path, emit: Emit, driver: Driver | None = None, overwrite: bool = False,
                 burst_values: dict[str, Any] | None = None):
        self.folder = folder
        self.emit = emit
        self.failed: str | None = None
        self.meta: dict[str, Any] = {"t_start_s": [], "exposures_s": [], "files": []}
        self._saved_at = time.monotonic()
        self.moved_aside: Path | None = None
        # An earlier run's kept frames (overwrite): never overwritten (a DSLR's originals are gone from its
        # card) nor left beside this run's (burst.json would list only these): moved aside whole, and said,
        # once this run keeps a frame (_take_folder), so that a refused or failed start leaves them be.
        self._replace = overwrite and folder.is_dir() and any(folder.iterdir())
        self.driver = driver
        self.originals = callable(getattr(driver, "keep_originals", None))
        # When NAME.burst is an earlier run's, this run's frames go into NAME.burst.new/, which takes its
        # place once it holds one: at the first frame kept, or (a camera writing its own files, each
        # before we see its frame) at close.
        self.write_dir = _unused(folder.with_name(folder.name + ".new")) if self._replace else folder
        if self.originals or not self._replace:  # (buffers: made at the first frame)
            self.write_dir.mkdir(parents=True, exist_ok=overwrite)  # burst.json lists this burst's files only
        if self.originals:
            driver.keep_originals(self.write_dir)
        if driver is not None:
            self.meta["camera"] = getattr(driver, "name", "?")
            try:  # buffers kept as TIFF carry no make or model: the replay's result takes them from here
                ident = driver.identity()
            except Exception:
                ident = {}
            if ident:
                self.meta["identity"] = dict(ident)
            # A driver that records what its burst is shot at (burst_settings) has it taken at the first
            # frame (_record): reading its whole configuration now too is a slow read, on a DSLR, for nothing.
            if not hasattr(driver, "burst_settings"):
                try:
                    self.meta["camera_settings"] = {k: v.value for k, v in driver.settings().items()}
                except Exception:
                    pass
                else:  # a burst's own exposure and interval are what it is shot at, not the camera's own
                    self.meta["camera_settings"].update(
                        {k: v for k, v in (burst_values or {}).items()
                         if v is not None and k in self.meta["camera_settings"]})

    def keep(self, fr: Frame) -> None:
        md = fr.metadata
        if md.get("kept_error") and not self.failed:
            self.failed = md["kept_error"]
            self.emit("error", {"code": "raw_not_kept", "disk_full": "disk is full" in md["kept_error"],
                                "message": md["kept_error"] + "; stacking goes on"})
        if self.originals and md.get("kept_file"):
            self._record(fr, md["kept_file"])  # the camera's own file, already on disk
            return
        if self.failed or md.get("corrupt") or self.originals:
            return
        pix = fr.pixels if fr.pixels.ndim == 2 else cv2.cvtColor(fr.pixels, cv2.COLOR_RGB2BGR)
        name = f"frame_{fr.seq:05d}.tiff"
        ok, buf = cv2.imencode(".tiff", pix)
        try:
            if not ok:
                raise OSError("TIFF encoding failed")
            if self.write_dir != self.folder:
                self.write_dir.mkdir(exist_ok=True)
            atomic_write_bytes(self.write_dir / name, buf.tobytes())
            self._take_folder()  # one frame of this run is kept: NAME.burst is this run's
            self._record(fr, name)
        except OSError as e:
            self.failed = "disk full" if e.errno == errno.ENOSPC else str(e)
            self.emit("error", {"code": "raw_not_kept", "disk_full": e.errno == errno.ENOSPC,
                                "message": f"keeping raw frames stopped: {self.failed}; stacking goes on"})

    def _record(self, fr: Frame, name: str) -> None:
        m = self.meta
        if not m["files"]:  # the settings as the burst set them (a driver that says), not as they were before
            shot_at = getattr(self.driver, "burst_settings", None)
            if shot_at:
                m["camera_settings"] = dict(shot_at)
        m.setdefault("exposure_s", fr.exposure_s)
        if not self.originals:  # decoded buffers: how to read them back
            m.setdefault("encoding", fr.encoding.value)
            m.setdefault("bit_depth", fr.pixel_format.bit_depth)
            if fr.pixel_format.layout.is_bayer:
                m.setdefault("layout", fr.pixel_format.layout.value)
        m["t_start_s"].append(fr.t_start_s)
        m["exposures_s"].append(fr.exposure_s)
        m["files"].append(name)
        now = time.monotonic()
        if now - self._saved_at >= self.CHECKPOINT_S:  # a killed daemon leaves the frames' timing too
            self._saved_at = now
            self._save()

    def _take_folder(self) -> None:
        """This run's ``NAME.burst.new`` takes the name ``NAME.burst``; the earlier run's is moved
        aside first (said). Raises ``OSError`` (nothing of either run's is lost then)."""
        if self.write_dir == self.folder:
            return
        if self.folder.exists():
            aside = _aside_name(self.folder)
            self.folder.rename(aside)
            self.moved_aside = aside
            self.emit("error", {"code": "raw_burst_moved", "path": str(aside),
                                "message": f"the earlier kept frames of {self.folder.name} were moved to {aside} "
                                           "(overwrite replaces the result, not the camera's frames); delete "
                                           "that folder if you do not need them"})
        self.write_dir.rename(self.folder)
        self.write_dir = self.folder

    def _save(self) -> None:
        try:
            write_json(self.write_dir / "burst.json", self.meta)
        except OSError:
            pass

    def close(self, driver: Driver | None = None) -> None:
        if self.originals and driver is not None:
            driver.keep_originals(None)
            left = getattr(driver, "kept_on_camera", 0)
            if left:
                self.meta["left_on_camera"] = left
        if self.write_dir != self.folder:  # this run's NAME.burst.new/ has not taken NAME.burst's place
            if not self.write_dir.is_dir() or not any(self.write_dir.iterdir()):
                if self.write_dir.is_dir():
                    self.write_dir.rmdir()
                return  # no frame kept: the earlier NAME.burst is as it was
            try:
                self._take_folder()
            except OSError as e:  # they stay where they are, and the sidecar says so
                self.emit("error", {"code": "raw_burst_moved", "path": str(self.write_dir),
                                    "message": f"this run's kept frames could not be renamed {self.folder} "
                                               f"({e.strerror or e}): they are in {self.write_dir}"
                                               + (f" (the earlier ones in {self.moved_aside})" if self.moved_aside
                                                  else "")})
                self.folder = self.write_dir
        if self.meta["files"]:
            self._save()
        elif not self._replace:
            try:  # nothing kept: an empty NAME.burst would only make the name refused next time
                self.folder.rmdir()
            except OSError:
                pass  # not empty (a camera's file that no frame recorded): left as it is


class _Capture:
    """The capture thread: driver -> ring buffer. Ends on the burst's end, a driver error or the abort."""

    def __init__(self, driver: Driver, req: ExposureRequest, ring: RingBuffer[Frame], abort: threading.Event):
        self.driver, self.req, self.ring, self.abort = driver, req, ring, abort
        self.error: tuple[StopReason, str, str | None] | None = None  # (reason, message, stage)
        self.refused = False  # the camera refused the request's settings (bad usage, not a failure); error says it
        self.bad_input = False  # an offline input that is not one burst: nothing is written (error says why)
        # Frames the driver still hands over once the exposure is stopping: captured (a camera's file
        # downloaded, its original kept); the exposure stacks them (Exposure._handed_over) or counts
        # them as not stacked, and keeps them either way.
        self.leftover: list[Frame] = []
        self._stopping = False
        self._halt = threading.Event()  # ends this thread without aborting the exposure
        self._thread = threading.Thread(target=self._run, name="sssi-capture", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        r = self.req
        try:
            frames = self.driver.frames(n_frames=LIVE_MAX_FRAMES if r.until_stopped else r.n_frames,
                                        total_s=r.total_s, exposure_s=r.exposure_s, interval_s=r.interval_s)
            if self._halt.is_set():
                # stop() came before frames(), which clears a previous burst's interrupt: say it again,
                # or the burst would run until its first frame (a long exposure's whole length).
                self._interrupt_driver()
            try:
                for fr in frames:
                    faults.check("driver_frames")
                    if self._stopping:
                        self.leftover.append(fr)
                    elif not self._put(fr):
                        if self.error is not None:  # the ring failed: nothing more
                            break
                        # Stopping: the driver, interrupted now, ends after handing over what it already has.
                        self._stopping = True
                        self._interrupt_driver()
                        self.leftover.append(fr)
            finally:
                frames.close()  # the driver re-queues its buffers and restores its settings
        except CameraDisconnected as e:
            self.error = (StopReason.DISCONNECTED, str(e), None)
        except UnsupportedSetting as e:  # the request's settings, not a lost camera: keep it open
            self.error = (StopReason.FAILED, str(e), None)
            self.refused = True
        except BadInput as e:
            self.error = (StopReason.FAILED, str(e), None)
            self.refused = self.bad_input = True
        except CameraError as e:
            self.error = (StopReason.CAMERA_ERROR, str(e), None)
        except Closed:
            pass
        except Exception as e:  # a driver bug (or an injected fault) must still end the burst cleanly
            self.error = (StopReason.CAMERA_ERROR, str(StageFailed("driver_frames", e)), "driver_frames")
        finally:
            self.ring.close()

    def _put(self, fr: Frame) -> bool:
        """Into the ring; False once the exposure is stopping. Drops (drop_oldest) are reported by the stacking thread."""
        while not (self.abort.is_set() or self._halt.is_set()):
            try:
                faults.check("ring_put")
            except Exception as e:
                self.error = (StopReason.FAILED, str(StageFailed("ring_put", e)), "ring_put")
                return False
            try:
                self.ring.put(fr, timeout_s=0.1)
                return True
            except TimeoutError:
                continue
            except Closed:  # stop() closed the ring while this frame waited for room: handed over as stopping
                return False
        return False

    def _interrupt_driver(self) -> None:
        interrupt = getattr(self.driver, "interrupt", None)
        if interrupt is not None:
            interrupt()

    def stop(self, timeout_s: float = 2.0) -> bool:
        """End the thread: interrupt a driver waiting on its camera, close the ring. True once ended."""
        self._halt.set()
        self._interrupt_driver()
        self.ring.close()
        return self.join(timeout_s)

    def join(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the thread to end (its driver's settings put back); True once ended."""
        if self._thread.ident is not None:
            self._thread.join(timeout_s)
        return not self._thread.is_alive()


class Exposure:
    """One burst taken (or replayed) through ``driver`` and written as a synthetic long exposure.

    ``emit(event_type, payload)`` receives, on the thread that calls :meth:`run`:
    exposure_started, frame_captured, frame_aligned, progress, preview (payload has ``jpeg``
    bytes), closing (the blur fill starts), writing (the result is being written), error. ``result_ready`` is the caller's to send once it has the outcome
    (the daemon stores it first, so that a client reacting to the event finds the result).
    The driver must already be open.
    """

    def __init__(self, driver: Driver, request: ExposureRequest, out_dir: Path, config: PipelineConfig | None = None,
                 emit: Emit | None = None, abort: threading.Event | None = None, stop: threading.Event | None = None):
        self.driver, self.req = driver, request
        # ``stop`` ends the capture but not the exposure: what was captured is stacked and the
        # result is complete (a live session's normal end; an abort saves a partial result).
        self.stop = stop or threading.Event()
        self._stopped_live = False
        self.segments_written: list[dict[str, Any]] = []  # stacks ended by a slew (star fields)
        self.unwritten_segments: list[UnwrittenResult] = []  # those whose write failed, kept to be written again
        self.cfg = config or PipelineConfig()
        self.abort = abort or threading.Event()
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.name = request.name or default_name()
        # A replay of NAME.burst (its kept frames) may write NAME's result: the driver's source says so.
        self.base = safe_output_base(self.out_dir, self.name, request.overwrite, source=getattr(driver, "path", None))
        self._emit_fn = emit or (lambda _t, _p: None)
        self._emit_broken = False
        self.stop_reason = StopReason.COMPLETE
        self.errors: list[dict[str, Any]] = []
        self.input_refused: str | None = None  # what was asked cannot be done on these frames: nothing is written
        self.ring: RingBuffer[Frame] = RingBuffer(self.cfg.ring_capacity, self.cfg.ring_policy)
        self.blur = make_blur_fill(request.blur_fill, self.cfg.blur, stop=self.abort)
        stack_cfg = self.cfg.stack if request.align_to is None else \
            self.cfg.stack.model_copy(update={"align_to": request.align_to.strip()})
        self.denoiser = Denoiser(self.cfg.denoise) if request.denoise == "auto" else None
        observer = self.blur if self.denoiser is None else _Observers(self.blur, self.denoiser.meter)
        self.stacker = IncrementalStacker(stack_cfg, observer=observer,
                                          calibration=calibration_for(self.cfg.calibration))
        if hasattr(driver, "raw_half_size"):  # cameras that deliver RAW files decode them as [stack] raw says
            driver.raw_half_size = self.cfg.stack.raw == "half"
        self.keeper = (_RawKeeper(Path(f"{self.base}.burst"), self.emit, driver, request.overwrite,
                                  {"exposure_s": request.exposure_s, "interval_s": request.interval_s})
                       if request.keep_raw else None)
        self.capture = _Capture(driver, request, self.ring, self.abort)
        self.stages = TwoStage(self.stacker, self.abort)
        self.frames_seen = 0
        self.not_stacked: list[int] = []  # seqs captured but given up on while stopping
        self._reported_drops = 0
        self._last_preview = float("-inf")  # the first accepted frame gives a preview at once
        self._stack_ms: list[float] = []
        self._t0 = time.monotonic()
        self.expected, self.interval_s, self._exposure_s = self._expected_frames()
        self.threads_left: list[str] = []
        # A recording's frames were not taken now: without their own capture time the result has none
        # (a PNG burst's FITS said DATE-OBS = when it was stacked).
        self._started_at = datetime.datetime.now(datetime.timezone.utc) if driver.live else None
        self._camera_meta: dict[str, Any] | None = None  # the first frame's camera, lens and capture time
        self._first_frame_meta: dict[str, Any] = {}
        self._said_waiting = False  # a waiting event sent for the camera's present wait (_say_waiting)
        self._ccd_temps_c: dict[int, float] = {}  # seq -> the sensor's temperature its frame's file states (CCD-TEMP)

    # ------------------------------------------------------------------ the run
    def run(self) -> ExposureOutcome:
        """Capture, stack, finish and write; returns the outcome or raises :class:`ExposureFailed`."""
        faults.watch(self.abort)
        try:
            r = self.req
            self.emit("exposure_started", {"name": self.name, "n_frames": r.n_frames, "total_s": r.total_s,
                                           "exposure_s": r.exposure_s, "interval_s": r.interval_s,
                                           "blur_fill": r.blur_fill})
            self.capture.start()
            try:
                for rep in self.stages.stream(self._frames()):
                    self._report(rep)
            except StageFailed as e:
                if isinstance(e.cause, InputRefused):  # bad usage found on the first frame, not a failed stage
                    self.input_refused = str(e)
                self._stop(StopReason.FAILED, str(e), e.stage)
            except KeyboardInterrupt:
                self._stop(StopReason.INTERRUPTED, "interrupted (Ctrl-C)")
            finally:
                self._end_threads()
            try:
                outcome = self._finish()
            except ExposureFailed as e:
                e.unwritten_segments = list(self.unwritten_segments)
                raise
            outcome.unwritten = list(self.unwritten_segments)
            return outcome
        finally:
            if self.keeper is not None and self.keeper.originals:
                self.driver.keep_originals(None)  # however the exposure ended, the next one keeps nothing unasked
            if self.blur is not None and self.blur.close() is False:
                self.threads_left.append("sssi-blurfill")
            faults.unwatch(self.abort)

    def _stop(self, reason: StopReason, message: str | None = None, stage: str | None = None) -> None:
        """The one way to stop: the first reason given wins; every thread sees the abort event."""
        if self.stop_reason == StopReason.COMPLETE:
            self.stop_reason = reason
        if message is not None:
            err = {"code": "stage_failed" if stage else reason.value, "message": message}
            if stage:
                err["stage"] = stage
            self.errors.append(err)
            if stage:
                self.emit("error", dict(err))
        self.abort.set()

    def _frames(self) -> Iterator[Frame | None]:
        """Frames off the ring for the stacker; None when none is waiting (see ``TwoStage.stream``).
        After an abort, what is already in the ring is stacked for at most ``drain_budget_s``."""
        last = time.monotonic()
        drain_until = None
        stall_s = no_frame_limit_s(self.cfg.frame_timeout_s, self.interval_s, self._exposure_s)  # the camera's own too
        while True:
            if self.stop.is_set() and not self._stopped_live:
                self._stopped_live = True
                self.capture.stop()  # the camera stops; the frames already in the ring are still stacked
            if self.abort.is_set() and drain_until is None:
                if self.stop_reason == StopReason.COMPLETE:
                    self.stop_reason = StopReason.ABORTED
                if self.stop_reason in (StopReason.FAILED, StopReason.STALL):
                    return  # a broken stage or camera: stack nothing more
                drain_until = time.monotonic() + self.cfg.drain_budget_s
            if drain_until is not None and time.monotonic() > drain_until:
                return
            try:
                faults.check("ring_get")
            except Exception as e:
                self._stop(StopReason.FAILED, str(StageFailed("ring_get", e)), "ring_get")
                return
            try:
                fr = self.ring.get(timeout_s=0)
            except Closed:
                yield from self._handed_over(drain_until)
                return
            except TimeoutError:
                if drain_until is not None and self.ring.closed:
                    yield from self._handed_over(drain_until)
                    return
                yield None  # let the frame in flight through before waiting
                try:
                    fr = self.ring.get(timeout_s=0.1)
                except Closed:
                    yield from self._handed_over(drain_until)
                    return
                except TimeoutError:
                    self._say_waiting()
                    if drain_until is None and time.monotonic() - last > self._stall_limit_s(stall_s):
                        self._stop(StopReason.STALL, f"no frame for {stall_s:.1f} s; the camera stopped delivering")
                    continue
            last = time.monotonic()
            self._captured(fr)
            if self.abort.is_set() and self.stop_reason in (StopReason.FAILED, StopReason.STALL):
                self.not_stacked.append(fr.seq)
                return
            yield fr

    def _handed_over(self, drain_until: float | None) -> Iterator[Frame]:
        """The frames the driver handed over as the capture stopped were captured like those in the
        ring (gphoto: downloaded, their originals kept): after ``stop`` they are stacked, after an
        abort within the drain budget (the rest are counted as not stacked)."""
        if self.abort.is_set():
            if drain_until is None or self.stop_reason in (StopReason.FAILED, StopReason.STALL):
                return
        elif not self._stopped_live:
            return
        while self.capture.leftover and (drain_until is None or time.monotonic() <= drain_until):
            fr = self.capture.leftover.pop(0)
            self._captured(fr)
            yield fr

    def _end_threads(self) -> None:
        """End the capture and registration threads, and count what was captured but never stacked."""
        if self.abort.is_set() and self.stop_reason == StopReason.COMPLETE:
            self.stop_reason = StopReason.ABORTED  # the ring may have closed before the loop saw the abort
        if not self.capture.stop():
            self.threads_left.append("sssi-capture")
        if not self.stages.close():
            self.threads_left.append("sssi-align")
        while True:
            try:
                fr = self.ring.get(timeout_s=0)
            except (Closed, TimeoutError):
                break
            self.frames_seen += 1
            self.not_stacked.append(fr.seq)
            if self.keeper:
                self.keeper.keep(fr)  # not stacked, but not lost: the kept burst has it
        for fr in list(self.capture.leftover):  # captured once stopping: the same
            self.frames_seen += 1
            self.not_stacked.append(fr.seq)
            if self.keeper:
                self.keeper.keep(fr)
        if self.capture.error is not None:
            reason, message, stage = self.capture.error
            if self.stop_reason in (StopReason.COMPLETE, StopReason.ABORTED):
                self.stop_reason = reason
            err = {"code": "stage_failed" if stage else reason.value, "message": message}
            if stage:
                err["stage"] = stage
            self.errors.insert(0, err)
            if stage:
                self.emit("error", dict(err))
        if self.not_stacked and not self.input_refused:  # (refused: none was to be stacked)
            self.emit("error", {"code": "frames_not_stacked", "seqs": self.not_stacked,
                                "message": f"{len(self.not_stacked)} captured frame(s) were not stacked because "
                                           f"the exposure stopped ({self.stop_reason.value})"})
        self._report_drops()

    # ------------------------------------------------------------------ per frame
    def emit(self, kind: str, payload: dict[str, Any]) -> None:
        """Send an event; a failing event channel stops the exposure (once) instead of crashing it."""
        if self._emit_broken:
            return
        try:
            faults.check("event_emit")
            self._emit_fn(kind, payload)
        except Exception as e:
            self._emit_broken = True
            log.error("event channel failed: %s", e)
            self._stop(StopReason.FAILED, str(StageFailed("event_emit", e)), "event_emit")

    def _report_drops(self) -> None:
        seqs = self.ring.stats.dropped_seqs
        while self._reported_drops < len(seqs):
            self.emit("error", {"code": "frame_dropped", "seq": seqs[self._reported_drops],
                                "message": "the stacker fell behind; the oldest waiting frame was dropped"})
            self._reported_drops += 1

    def _say_waiting(self) -> None:
        """A ``waiting`` event, once a wait, while the camera waits for a trigger (the driver's ``waiting_for``):
        `sssi expose` says so, or a wait of minutes looks like a hang."""
        ask = getattr(self.driver, "waiting_for", None)  # a Driver need not derive from DriverBase
        w = ask() if ask else None
        if w and not self._said_waiting:
            self.emit("waiting", dict(w))
        self._said_waiting = bool(w)

    def _stall_limit_s(self, stall_s: float) -> float:
        """The exposure's no-frame limit ``stall_s``, or the driver's longer one while it waits for a trigger."""
        wait = getattr(self.driver, "frame_wait_s", None)  # a Driver need not derive from DriverBase
        return stall_s if wait is None else wait(stall_s)

    def _captured(self, fr: Frame) -> None:
        self._report_drops()
        self.frames_seen += 1
        if self._camera_meta is None and not fr.metadata.get("corrupt"):
            self._camera_meta = dict(fr.metadata.get("camera_meta") or {})
            self._first_frame_meta = {k: fr.metadata[k] for k in ("fits_row_order",) if k in fr.metadata}
            self._first_frame_meta["bayer"] = fr.pixel_format.layout.is_bayer  # with [stack] bayer = half: binned 2x2
        temp = (fr.metadata.get("camera_meta") or {}).get("ccd_temp_c")
        if temp is not None:  # the frame file's own FITS CCD-TEMP (metadata.py), or a GenICam camera's (aravis.py)
            self._ccd_temps_c[fr.seq] = float(temp)
        self.emit("frame_captured", {"seq": fr.seq, "t_start_s": fr.t_start_s, "exposure_s": fr.exposure_s,
                                     "dropped": self.ring.stats.dropped + self.driver.stats.dropped})
        if self.keeper:
            self.keeper.keep(fr)

    def _report(self, rep: FrameReport) -> None:
        st = self.stacker
        if "total" in rep.timings_ms:
            self._stack_ms.append(rep.timings_ms["total"])
        quality = {k: getattr(rep, k) for k in ("stars", "fwhm_px", "background", "star_matches", "registered_by")
                   if getattr(rep, k) is not None}  # star fields only
        self.emit("frame_aligned", {"seq": rep.seq, "accepted": rep.accepted, "reason": rep.reason,
                                    "detail": rep.detail, "shift_px": rep.shift_px, "shift_xy_px": rep.shift_xy_px,
                                    "rotation_deg": rep.rotation_deg,
                                    "correlation": rep.correlation, **quality,
                                    **({"file": rep.file} if rep.file else {})})
        if len(st.segments) > len(self.segments_written):
            self._write_segment(st.segments[-1], rep.seq)
        done = len(st.reports)
        if self.req.total_s is not None:  # timed: the seconds asked end it (a DSLR says no interval to count by)
            eta = max(0.0, self.req.total_s - (time.monotonic() - self._t0))
        else:
            eta = max(0.0, (self.expected - done) * self.interval_s) if self.expected and self.interval_s else None
        self.emit("progress", {"frames": done, "accepted": st.accepted, "expected": self.expected,
                               "integrated_s": round(st.integrated_exposure_s, 6), "eta_s": eta})
        every = self.cfg.preview_every_s
        live = self.req.until_stopped and rep.accepted  # a live session: a preview after every stacked frame
        if st.accepted and (live or (every and time.monotonic() - self._last_preview >= every)):
            self._last_preview = time.monotonic()
            self.emit("preview", {"seq": rep.seq, "jpeg": encode_preview(st.running_mean(), ".jpg", 480)})

    def _write_segment(self, seg: StackResult, seq: int) -> None:
        """A slew ended the stack: write it now (plain aligned mean, its own sidecar) as
        ``NAME_partN``; the exposure goes on with a new stack. A failed write is reported, not raised,
        and the segment kept (``unwritten_segments``) to be written again."""
        n = len(self.segments_written) + 1
        # Its own stack is whole (a slew ended it, not a fault): as a result's sidecar says so, for `result`/`save`.
        sidecar = {**seg.summary(), "partial": False, "stop_reason": StopReason.COMPLETE.value,
                   "version": __version__, "segment": n, "ended_by": "slew",
                   "request": self.req.model_dump(), "stack_config": self.stacker.config.model_dump(),
                   "output": {"viewpoint": f"reference frame seq {seg.reference_seq}", "bits": self.req.bits},
                   "frames": [r.to_dict() for r in seg.reports]}
        entry: dict[str, Any] = {"segment": n, "frames_accepted": seg.accepted, "ended_at_seq": seq}
        kept = self._unwritten(f"{self.base.name}_part{n}", seg, sidecar)
        try:  # an earlier run's NAME_partN is kept unless the request says overwrite, as NAME is
            entry["paths"] = kept.write(self.out_dir)
        except Exception as e:  # kept, as the final result is, to be written again (`sssi save`)
            code = write_error_code(e) if isinstance(e, OSError) else "bad_name" if isinstance(e, OutputError) \
                else "write_failed"
            why = kept.why_not_written(self.out_dir, e) if isinstance(e, OSError) else str(e)
            entry.update(error=f"could not write segment {n}: {why}", code=code, unwritten=True)
            self.errors.append({"code": code, "message": entry["error"]})
            self.unwritten_segments.append(kept)
        seg.image = seg.count = None  # written: a long live session must not hold every segment's pixels
        self.segments_written.append(entry)
        self.emit("stack_restarted", {"reason": "slew", "seq": seq, **entry,
                                      "message": f"the field changed completely at frame {seq} (a slew): stack "
                                                 f"{n} ({seg.accepted} frames) "
                                                 + ("written" if "paths" in entry else f"not written ({entry['error']})")
                                                 + ", a new stack started"})

    def _unwritten(self, name: str, stack: StackResult, sidecar: dict[str, Any], image: np.ndarray | None = None,
                   source: Path | None = None) -> UnwrittenResult:
        """One stack's result (the final one, or a slew's segment) with the ``write_result`` options
        both are written with: its files are then alike, however and whenever they are written."""
        return UnwrittenResult(name, stack.image if image is None else image, sidecar,
                               {"bits": self.req.bits, "fmt": self.cfg.output_format,
                                "camera": self._result_camera(stack.reports), "start": self._started_at,
                                "suffix": self.cfg.output_suffix,
                                "row_order": self._first_frame_meta.get("fits_row_order")},
                               self.req.overwrite, source)

    def _camera(self) -> dict[str, Any]:
        """The result's camera metadata: the first frame's own (EXIF, FITS), over what the driver
        knows of its camera (a machine-vision camera's frames carry no make or model)."""
        return {**self.driver.identity(), **(self._camera_meta or {})}

    def _result_camera(self, reports: list[FrameReport]) -> dict[str, Any]:
        """:meth:`_camera` for one stack's result: the stacked frames' sensor temperatures
        (``ccd_temps_c``, where they state one), and the frames' binning times 2 where
        the stacker binned them (``[stack] bayer = "half"`` on Bayer frames bins each 2x2 quad)."""
        cam = self._camera()
        cam.pop("ccd_temp_c", None)  # the first frame's alone: the result's is the stacked frames' mean
        temps = [self._ccd_temps_c[r.seq] for r in reports if r.accepted and r.seq in self._ccd_temps_c]
        if temps:
            cam["ccd_temps_c"] = temps
        if self.stacker.config.bayer == "half" and self._first_frame_meta.get("bayer"):
            # The stacker binned each 2x2 quad (color.bayer_half): the result's pixel is 2 of the frames' a side.
            cam["stack_binning"] = 2
            b = cam.get("binning")
            if b:
                cam["binning"] = (b[0] * 2, b[1] * 2)
        return cam

    def _expected_frames(self) -> tuple[int | None, float | None, float | None]:
        """Frames expected, the frame period and the exposure, for the progress ETA and the stall
        limit: the request's, else the camera's own settings where it says (read once: a DSLR's
        whole configuration is slow to read; a DSLR says no interval, its shutter speed it does)."""
        interval, exposure = self.req.interval_s, self.req.exposure_s
        if interval is None or exposure is None:
            try:
                now = self.driver.settings()
            except Exception:
                now = {}
            if interval is None:
                interval = getattr(now.get("interval_s"), "value", None)
            if exposure is None:
                exposure = getattr(now.get("exposure_s"), "value", None)
                exposure = float(exposure) if isinstance(exposure, (int, float)) else None
        expected = self.req.n_frames
        if self.req.until_stopped:
            return None, interval, exposure
        if expected is None and interval:
            expected = max(1, int(round(self.req.total_s / interval)))
        return expected, interval, exposure

    # ------------------------------------------------------------------ shutter close
    def _finish(self) -> ExposureOutcome:
        if self.keeper:
            self.keeper.close(self.driver)
        partial = self.stop_reason != StopReason.COMPLETE or bool(self.expected and self.req.n_frames
                                                                     and self.frames_seen < self.expected
                                                                     and not self.driver.stats.source_ended)
        if self.capture.bad_input or self.input_refused:  # before anything is closed or written: an earlier
            summary = self._summary(self.stacker.finish(), True)  # result of this name stays as it was
            raise ExposureFailed(self.input_refused or self.capture.error[1], "unsupported", summary)
        if self.stacker.accepted:  # the blur fill's stage, announced only when there is something to close
            closing = {"frames": self.frames_seen, "accepted": self.stacker.accepted, "blur_fill": self.req.blur_fill}
            why = (self._fill_skipped() or self.blur.nothing_to_fill()) if self.blur is not None else None
            if why is not None:
                closing["blur_fill_skipped"] = why  # so that no one says the fill runs
            self.emit("closing", closing)
        result = self.stacker.finish()
        summary = self._summary(result, partial)
        if result.accepted == 0 and self.frames_seen == 0 and self.capture.error is not None:
            # No frame came: the camera's error is the whole story (a setting it does not offer, its
            # range or choices named: the request's fault; a lost camera; a failing driver).
            reason, message, stage = self.capture.error
            code = "unsupported" if self.capture.refused else "stage_failed" if stage else reason.value
            raise ExposureFailed(message, code, summary, stage)
        if result.accepted == 0:
            # Nothing is written: a result file would make a rerun under the same name refuse.
            stage = next((e["stage"] for e in self.errors if "stage" in e), None)
            raise ExposureFailed("no frame was accepted, so there is nothing to write: " + self._rejection_hint(result),
                                 "stage_failed" if self.stop_reason == StopReason.FAILED else "no_frames", summary,
                                 stage)
        self.stacker.release()  # 24 MP: the accumulator and scratch frames are ~600 MB we no longer need
        if self.capture.error is not None and self.capture.error[2] is None:
            # The camera's account of a burst it ended (a pulled cable), with what to check: a report for
            # `expose` and the daemon's last error. A failing stage's was reported as it failed.
            reason, message, _stage = self.capture.error
            self.emit("error", {"code": "unsupported" if self.capture.refused else reason.value, "message": message})
        t_close = time.monotonic()
        image, summary["blur_fill"] = self._blur_fill(result)
        self._explain_fill(summary["blur_fill"])
        image, summary["denoise"] = self._denoise(image, result)
        summary["stop_reason"] = self.stop_reason.value  # Ctrl-C during the fill
        summary["partial"] = summary["partial"] or self.stop_reason != StopReason.COMPLETE
        summary["errors"] = list(self.errors)  # and what the fill reported
        summary["timings_s"] = {"capture_and_stack": round(t_close - self._t0, 4),
                                "close": round(time.monotonic() - t_close, 4)}
        sidecar = {
            **summary,
            "version": __version__,
            "request": self.req.model_dump(),
            "stack_config": self.stacker.config.model_dump(),
            "calibration_config": self.cfg.calibration.model_dump(mode="json"),
            "output": {"scale": "gain x mean of accepted frames, in one input frame's linear scale (1.0 = full scale)",
                       "viewpoint": f"reference frame seq {result.reference_seq}", "bits": self.req.bits,
                       "shape": list(image.shape)},
            "frames": [r.to_dict() for r in result.reports],
        }
        if self.segments_written:
            sidecar["segments"] = self.segments_written  # the stacks before this one, ended by slews
            sidecar["segment"] = len(self.segments_written) + 1
        source = getattr(self.driver, "source_info", None)
        if callable(source):
            sidecar["input"] = source()
        if self.keeper:
            sidecar["raw_burst"] = str(self.keeper.folder) if self.keeper.meta["files"] else None
            if self.keeper.moved_aside:
                sidecar["raw_burst_replaced"] = summary["raw_burst_replaced"] = str(self.keeper.moved_aside)
        self.emit("writing", {"name": self.name, "bits": self.req.bits})
        unwritten = self._unwritten(self.base.name, result, sidecar, image, self.keeper.folder if self.keeper else None)
        try:
            faults.check("output_write")
            paths = write_result(self.base, image, sidecar, **unwritten.options)
        except OSError as e:
            failed = ExposureFailed(unwritten.why_not_written(self.out_dir, e), write_error_code(e), summary,
                                    "output_write")
            failed.unwritten = unwritten  # the stack is finished: the caller may write it again
            raise failed from e
        except Exception as e:
            raise ExposureFailed(str(StageFailed("output_write", e)), "write_failed", summary, "output_write") from e
        summary["timings_s"]["total"] = round(time.monotonic() - self._t0, 4)
        return ExposureOutcome(name=self.name, paths=paths, partial=summary["partial"], stop_reason=self.stop_reason,
                               summary=summary)

    def _fill_skipped(self) -> str | None:
        """Why the blur fill is not run on this stack (None: it is, if asked for)."""
        if self.stacker.star_field:  # a trail would be taken for motion and stars smeared along the drift
            return "a star field: the stars move only with the mount, registered away"
        if self.stacker.segments:
            return "the field changed (a slew): the fill followed the first stack only"
        if self.stop_reason == StopReason.INTERRUPTED:
            return "interrupted; plain sum written"
        return None

    def _blur_fill(self, result: StackResult) -> tuple[np.ndarray, dict[str, Any]]:
        """The gap fill on the plain mean; on any failure (or Ctrl-C) the plain mean, said so."""
        if self.blur is None:
            return result.image, {"mode": "off"}
        why = self._fill_skipped()
        if why is not None:
            return result.image, {"mode": self.req.blur_fill, "applied": False, "why": why}
        try:
            faults.check("blurfill_finish")
            region = self.stacker.subject_region()  # align_to subject: the fill leaves the subject alone
            keep = KeepSubject(result.image, region) if region is not None else None
            image, stats = self.blur.finish(result)
            if keep is not None and stats.get("applied"):
                image = keep.apply(image)
                stats["subject_kept_px"] = int(np.count_nonzero(keep.alpha > 0.5))
        except KeyboardInterrupt:
            self.stop_reason = StopReason.INTERRUPTED
            self.abort.set()  # the worker, if it is what holds things up, is let go
            return result.image, {"mode": self.req.blur_fill, "applied": False, "why": "interrupted; plain sum written"}
        except Exception as e:
            msg = str(StageFailed("blurfill_finish", e))
            self.errors.append({"code": "stage_failed", "stage": "blurfill_finish", "message": msg})
            self.emit("error", {"code": "stage_failed", "stage": "blurfill_finish",
                                "message": msg + "; the plain aligned sum is written"})
            return result.image, {"mode": self.req.blur_fill, "applied": False, "error": msg,
                                  "why": "blur fill failed; the plain aligned sum was written"}
        if stats.get("error"):  # the worker failed on a gap; the fill said so and gave the plain sum
            msg = f"{STAGE_NAMES['blurfill_worker']} failed: {stats['error']}; the plain aligned sum is written"
            self.errors.append({"code": "stage_failed", "stage": "blurfill_worker", "message": msg})
            self.emit("error", {"code": "stage_failed", "stage": "blurfill_worker", "message": msg})
        return image, stats

    def _denoise(self, image: np.ndarray, result: StackResult) -> tuple[np.ndarray, dict[str, Any]]:
        """The final noise-aware filter (``denoise = auto``); on failure the image as it was, said so."""
        if self.denoiser is None:
            return image, {"mode": "off"}
        if self.stop_reason == StopReason.INTERRUPTED:
            return image, {"mode": "auto", "applied": False, "why": "interrupted; not filtered"}
        try:
            return self.denoiser.apply(image, result.count, result.gain)
        except Exception as e:
            msg = f"denoise failed: {type(e).__name__}: {e}; the unfiltered image is written"
            self.errors.append({"code": "stage_failed", "stage": "denoise", "message": msg})
            self.emit("error", {"code": "stage_failed", "stage": "denoise", "message": msg})
            return image, {"mode": "auto", "applied": False, "error": msg, "why": "denoise failed"}

    def _explain_fill(self, fill: dict[str, Any]) -> None:
        """Make the fill's "not applied" precise: no gaps because the timing was unknown (the
        replay fell back to its default), or because the frames really had none."""
        from .blurfill import NO_GAPS

        if fill.get("why") != NO_GAPS:
            return
        source = getattr(self.driver, "source_info", None)
        timing = source().get("timing", {}) if callable(source) else {}
        if timing.get("times") == "default" and timing.get("exposure") == "default":
            fill["why"] = ("timing unknown (no --fps/--exposure-s, burst.json or capture times in the files): "
                           "30 fps assumed with exposure = frame period, so no gaps; give --fps and --exposure-s")
        elif timing.get("exposure") == "default":
            fill["why"] = ("frames have no gaps (exposure = frame period: the files say no exposure time); "
                           "give --exposure-s if they were shorter")

    def _rejection_hint(self, result: StackResult) -> str:
        if self.errors:
            return self.errors[0]["message"]
        by_reason = result.summary()["rejected_by_reason"]
        if not by_reason:
            return "the camera delivered no frames"
        # The commonest reason's own words name the fix (a lens cap, frames too small to register).
        top = max(by_reason, key=by_reason.get)
        detail = next((r.detail for r in result.reports if r.reason == top and r.detail), None)
        return ("all frames were rejected (" + ", ".join(f"{k}: {v}" for k, v in by_reason.items()) + ")"
                + (f"; {top}: {detail}" if detail else ""))

    def _summary(self, result: StackResult, partial: bool) -> dict[str, Any]:
        d = self.driver.stats
        return {
            "partial": partial,
            "stop_reason": self.stop_reason.value,
            "errors": list(self.errors),
            "frames_seen": self.frames_seen,
            **result.summary(),
            "dropped": {"ring": self.ring.stats.dropped, "ring_seqs": self.ring.stats.dropped_seqs,
                        "camera": d.dropped, "camera_reasons": dict(d.dropped_reasons),
                        "not_stacked": len(self.not_stacked), "not_stacked_seqs": self.not_stacked},
            "ring_high_water": self.ring.stats.high_water,
            "frame_latency_ms_median": round(float(np.median(self._stack_ms)), 3) if self._stack_ms else None,
            "camera": getattr(self.driver, "name", "?"),
            "threads_left": self.threads_left,
            # The camera left at this burst's settings (its put-back failed): the values to set again.
            **({"settings_not_put_back": left} if (left := settings_not_put_back(self.driver)) else {}),
            **({"interval_not_kept": slow} if (slow := _interval_not_kept(self.req.interval_s, result.reports)) else {}),
            # A slew's earlier stacks (the sidecar's ``segments``, a record): their frames, for the words.
            **({"frames_in_segments": {f"{self.base.name}_part{e['segment']}": e["frames_accepted"]
                                       for e in self.segments_written}} if self.segments_written else {}),
        }


def _interval_not_kept(asked_s: float | None, reports) -> dict[str, float] | None:
    """The camera slower than the interval asked (its median start-to-start period over 1.5x it): said, since the
    burst, and its synthetic shutter with it, then spans longer than asked."""
    ts = sorted(r.t_start_s for r in reports)
    if not asked_s or len(ts) < 2:
        return None
    median_s = float(np.median(np.diff(ts)))
    return {"asked_s": asked_s, "median_s": round(median_s, 4)} if median_s > 1.5 * asked_s else None


def settings_not_put_back(driver: Driver) -> dict[str, Any]:
    """The driver's settings a put-back missed (``DriverBase.not_put_back``; none for drivers without it)."""
    missed = getattr(driver, "not_put_back", None)
    return missed() if callable(missed) else {}


def run_exposure(driver: Driver, req: ExposureRequest, out_dir: Path, config: PipelineConfig | None = None,
                 emit: Emit | None = None, abort: threading.Event | None = None,
                 stop: threading.Event | None = None) -> ExposureOutcome:
    """``Exposure(...).run()`` in one call."""
    return Exposure(driver, req, out_dir, config, emit, abort, stop).run()
