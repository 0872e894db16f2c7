"""One synthetic long exposure, end to end: driver -> ring buffer -> stacker -> blur fill -> output.

The driver runs in its own thread and only ever talks to the ring buffer, so a
slow stacker never stalls the camera (with ``block`` policy the producer waits,
with ``drop_oldest`` frames are dropped and counted). The calling thread stacks.
Whatever happens (abort, disconnect, stall, a full disk) the frames already
stacked are written out, marked partial, and nothing is dropped silently.
"""
from __future__ import annotations

import errno
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from . import __version__
from .blurfill import BlurConfig, make_blur_fill
from .drivers.base import CameraDisconnected, CameraError, Driver
from .frames import Frame
from .output import atomic_write_bytes, safe_output_base, write_json, write_result
from .ringbuffer import Closed, OverflowPolicy, RingBuffer
from .stacker import IncrementalStacker, StackConfig, TwoStage

Emit = Callable[[str, dict[str, Any]], None]


class ExposureRequest(BaseModel):
    """What a caller asks for: a burst by frame count or by total time."""

    model_config = ConfigDict(extra="forbid")

    n_frames: int | None = Field(None, ge=1, le=100_000)
    total_s: float | None = Field(None, gt=0, le=24 * 3600)
    exposure_s: float | None = Field(None, gt=0, le=60)
    interval_s: float | None = Field(None, gt=0, le=600)
    blur_fill: Literal["off", "paper", "auto"] = "auto"
    name: str | None = Field(None, min_length=1, max_length=128)
    keep_raw: bool = False
    overwrite: bool = False
    bits: Literal[16, 32] = 32

    @model_validator(mode="after")
    def _one_length(self) -> "ExposureRequest":
        if (self.n_frames is None) == (self.total_s is None):
            raise ValueError("give exactly one of n_frames or total_s")
        if self.exposure_s and self.interval_s and self.exposure_s > self.interval_s:
            raise ValueError("exposure_s must not exceed interval_s")
        return self


@dataclass
class ExposureOutcome:
    name: str
    paths: dict[str, str]
    partial: bool
    stop_reason: str  # "complete", "aborted", "disconnected", "stall", "camera_error", ...
    summary: dict[str, Any] = field(default_factory=dict)


class ExposureFailed(RuntimeError):
    """Nothing usable came out (no frame accepted, or the result could not be written)."""

    def __init__(self, message: str, reason: str, summary: dict[str, Any] | None = None):
        super().__init__(message)
        self.reason = reason
        self.summary = summary or {}


def default_name() -> str:
    return time.strftime("sssi_%Y%m%d_%H%M%S") + f"_{int(time.time() * 1000) % 1000:03d}"


class _RawKeeper:
    """Writes each captured frame to ``NAME.burst/`` so the burst can be replayed with ``sssi stack``."""

    def __init__(self, folder: Path, emit: Emit):
        self.folder = folder
        self.emit = emit
        self.failed: str | None = None
        self.meta: dict[str, Any] = {"t_start_s": [], "files": []}
        folder.mkdir(parents=True, exist_ok=False)

    def keep(self, fr: Frame) -> None:
        if self.failed or fr.metadata.get("corrupt"):
            return
        m = self.meta
        m.setdefault("exposure_s", fr.exposure_s)
        m.setdefault("encoding", fr.encoding.value)
        m.setdefault("bit_depth", fr.pixel_format.bit_depth)
        if fr.pixel_format.layout.is_bayer:
            m.setdefault("layout", fr.pixel_format.layout.value)
        pix = fr.pixels if fr.pixels.ndim == 2 else cv2.cvtColor(fr.pixels, cv2.COLOR_RGB2BGR)
        name = f"frame_{fr.seq:05d}.tiff"
        ok, buf = cv2.imencode(".tiff", pix)
        try:
            if not ok:
                raise OSError("TIFF encoding failed")
            atomic_write_bytes(self.folder / name, buf.tobytes())
            m["t_start_s"].append(fr.t_start_s)
            m["files"].append(name)
        except OSError as e:
            self.failed = "disk full" if e.errno == errno.ENOSPC else str(e)
            self.emit("error", {"code": "raw_not_kept", "disk_full": e.errno == errno.ENOSPC,
                                "message": f"keeping raw frames stopped: {self.failed}; stacking goes on"})

    def close(self) -> None:
        if self.meta["files"]:
            try:
                write_json(self.folder / "burst.json", self.meta)
            except OSError:
                pass


def run_exposure(driver: Driver, req: ExposureRequest, out_dir: Path, *, stack_config: StackConfig | None = None,
                 blur_config: BlurConfig | None = None, emit: Emit | None = None,
                 abort: threading.Event | None = None, ring_capacity: int = 32,
                 policy: OverflowPolicy = OverflowPolicy.BLOCK, frame_timeout_s: float = 10.0,
                 preview_every_s: float = 0.0) -> ExposureOutcome:
    """Take (or replay) one burst through ``driver`` and write the synthetic long exposure.

    ``emit(event_type, payload)`` receives: exposure_started, frame_captured, frame_aligned,
    progress, preview (payload has ``jpeg`` bytes), closing, error. ``result_ready`` is the
    caller's to send once it has the returned outcome (the daemon stores it first, so that a
    client reacting to the event finds the result).
    The driver must already be open.
    """
    emit = emit or (lambda _t, _p: None)
    abort = abort or threading.Event()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    name = req.name or default_name()
    base = safe_output_base(out_dir, name, req.overwrite)
    t_wall0 = time.monotonic()
    ring: RingBuffer[Frame] = RingBuffer(ring_capacity, policy)
    blur = make_blur_fill(req.blur_fill, blur_config)
    stacker = IncrementalStacker(stack_config, observer=blur)
    keeper = _RawKeeper(Path(f"{base}.burst"), emit) if req.keep_raw else None
    capture_error: list[tuple[str, str]] = []
    expected = req.n_frames
    interval = req.interval_s
    if interval is None:  # for the progress ETA: the camera's frame period, if it says
        try:
            interval = getattr(driver.settings().get("interval_s"), "value", None)
        except Exception:
            interval = None
    if expected is None and interval:
        expected = max(1, int(round(req.total_s / interval)))

    def capture() -> None:
        try:
            for fr in driver.frames(n_frames=req.n_frames, total_s=req.total_s, exposure_s=req.exposure_s,
                                    interval_s=req.interval_s):
                while not abort.is_set():
                    try:
                        ring.put(fr, timeout_s=0.2)  # drops (drop_oldest) are reported by the stacking thread
                        break
                    except TimeoutError:
                        continue
                if abort.is_set():
                    break
        except CameraDisconnected as e:
            capture_error.append(("disconnected", str(e)))
        except CameraError as e:
            capture_error.append(("camera_error", str(e)))
        except Closed:
            pass
        except Exception as e:  # a driver bug must still end the burst cleanly
            capture_error.append(("camera_error", f"{type(e).__name__}: {e}"))
        finally:
            ring.close()

    emit("exposure_started", {"name": name, "n_frames": req.n_frames, "total_s": req.total_s,
                              "exposure_s": req.exposure_s, "interval_s": req.interval_s, "blur_fill": req.blur_fill})
    th = threading.Thread(target=capture, name="sssi-capture", daemon=True)
    th.start()
    stop_reason = "complete"
    n_seen = 0
    integrated = 0.0
    last_preview = float("-inf")  # the first accepted frame gives a preview at once
    stack_ms: list[float] = []

    reported_drops = 0

    def report_drops() -> None:
        # Events leave from this thread only (a ZeroMQ socket is not thread-safe).
        nonlocal reported_drops
        seqs = ring.stats.dropped_seqs
        while reported_drops < len(seqs):
            emit("error", {"code": "frame_dropped", "seq": seqs[reported_drops],
                           "message": "the stacker fell behind; the oldest waiting frame was dropped"})
            reported_drops += 1

    def captured(fr: Frame) -> None:
        nonlocal n_seen
        report_drops()
        n_seen += 1
        emit("frame_captured", {"seq": fr.seq, "t_start_s": fr.t_start_s, "exposure_s": fr.exposure_s,
                                "dropped": ring.stats.dropped + driver.stats.dropped})
        if keeper:
            keeper.keep(fr)
        stages.submit(fr)

    def committed(rep) -> None:
        nonlocal integrated, last_preview
        if "total" in rep.timings_ms:
            stack_ms.append(rep.timings_ms["total"])
        if rep.accepted:
            integrated += rep.exposure_s
        emit("frame_aligned", {"seq": rep.seq, "accepted": rep.accepted, "reason": rep.reason,
                               "detail": rep.detail, "shift_px": rep.shift_px, "rotation_deg": rep.rotation_deg,
                               "correlation": rep.correlation})
        done = len(stacker.reports)
        eta = max(0.0, (expected - done) * interval) if expected and interval else None
        emit("progress", {"frames": done, "accepted": stacker.accepted, "expected": expected,
                          "integrated_s": round(integrated, 6), "eta_s": eta})
        if preview_every_s and stacker.accepted and time.monotonic() - last_preview >= preview_every_s:
            last_preview = time.monotonic()
            emit("preview", {"seq": rep.seq, "jpeg": stacker_preview(stacker)})

    # Registration of frame k+1 overlaps the warp and sum of frame k; events stay on this thread.
    stages = TwoStage(stacker)
    pending = 0
    try:
        while True:
            try:
                fr = ring.get(timeout_s=0 if pending else frame_timeout_s)
            except Closed:
                break
            except TimeoutError:
                if pending:
                    committed(stages.next_result())
                    pending -= 1
                    continue
                stop_reason = "stall"
                capture_error.append(("stall", f"no frame for {frame_timeout_s:.1f} s; the camera stopped delivering"))
                abort.set()
                break
            captured(fr)
            pending += 1
            if pending >= 2:
                committed(stages.next_result())
                pending -= 1
            if abort.is_set():
                break
        if abort.is_set() and stop_reason == "complete":
            stop_reason = "aborted"
    finally:
        abort.set()  # ends the capture thread if we left early
        th.join(timeout=5.0)
        # Frames already captured when an abort came are stacked and reported, not lost.
        while True:
            try:
                fr = ring.get(timeout_s=0)
            except (Closed, TimeoutError):
                break
            captured(fr)
            pending += 1
        stages.close()
        while pending:
            committed(stages.next_result())
            pending -= 1
    report_drops()
    if keeper:
        keeper.close()
    if capture_error and stop_reason in ("complete", "aborted"):
        stop_reason = capture_error[0][0]
    partial = stop_reason != "complete"
    if expected and n_seen < expected and stop_reason == "complete":
        partial = True
    emit("closing", {"frames": n_seen, "accepted": stacker.accepted, "blur_fill": req.blur_fill})
    summary = _summary(stacker, ring, driver, n_seen, stop_reason, partial, capture_error, stack_ms)
    if stacker.accepted == 0:
        sidecar = {**summary, "error": "no frame was accepted", "frames": [r.to_dict() for r in stacker.reports]}
        try:
            write_json(Path(f"{base}.json"), sidecar)
        except OSError:
            pass
        raise ExposureFailed("no frame was accepted, so there is nothing to write: "
                             + _rejection_hint(stacker, capture_error), "no_frames", summary)
    t_close = time.monotonic()
    plain = stacker.finish()
    stacker.release()  # 24 MP: the accumulator and scratch frames are ~600 MB we no longer need
    image, blur_stats = (plain.image, {"mode": "off"}) if blur is None else blur.finish(plain)
    summary["blur_fill"] = blur_stats
    summary["timings_s"] = {"capture_and_stack": round(t_close - t_wall0, 4),
                            "close": round(time.monotonic() - t_close, 4)}
    sidecar = {
        **summary,
        "version": __version__,
        "request": req.model_dump(),
        "stack_config": stacker.config.model_dump(),
        "output": {"scale": "gain x mean of accepted frames, in one input frame's linear scale (1.0 = full scale)",
                   "viewpoint": f"reference frame seq {plain.reference_seq}", "bits": req.bits,
                   "shape": list(image.shape)},
        "frames": [r.to_dict() for r in stacker.reports],
    }
    if keeper:
        sidecar["raw_burst"] = str(keeper.folder) if keeper.meta["files"] else None
    try:
        paths = write_result(base, image, sidecar, bits=req.bits)
    except OSError as e:
        code = "disk_full" if e.errno == errno.ENOSPC else "write_failed"
        raise ExposureFailed(f"could not write the result to {out_dir}: {e.strerror or e}; free space or choose "
                             "another output folder", code, summary) from e
    summary["timings_s"]["total"] = round(time.monotonic() - t_wall0, 4)
    return ExposureOutcome(name=name, paths=paths, partial=partial, stop_reason=stop_reason, summary=summary)


def stacker_preview(stacker: IncrementalStacker, max_side: int = 480) -> bytes:
    from .output import encode_preview

    img = stacker.running_mean()
    return encode_preview(img, ".jpg", max_side)


def _rejection_hint(stacker: IncrementalStacker, capture_error: list[tuple[str, str]]) -> str:
    if capture_error:
        return capture_error[0][1]
    reasons: dict[str, int] = {}
    for r in stacker.reports:
        reasons[r.reason or "?"] = reasons.get(r.reason or "?", 0) + 1
    if not reasons:
        return "the camera delivered no frames"
    return "all frames were rejected (" + ", ".join(f"{k}: {v}" for k, v in reasons.items()) + ")"


def _summary(stacker, ring, driver, n_seen, stop_reason, partial, capture_error, stack_ms) -> dict[str, Any]:
    rejected: dict[str, int] = {}
    for r in stacker.reports:
        if not r.accepted:
            rejected[r.reason] = rejected.get(r.reason, 0) + 1
    return {
        "partial": partial,
        "stop_reason": stop_reason,
        "errors": [{"code": c, "message": m} for c, m in capture_error],
        "frames_seen": n_seen,
        "frames_accepted": stacker.accepted,
        "frames_rejected": sum(rejected.values()),
        "rejected_by_reason": rejected,
        "dropped": {"ring": ring.stats.dropped, "ring_seqs": ring.stats.dropped_seqs, "camera": driver.stats.dropped,
                    "camera_reasons": dict(driver.stats.dropped_reasons)},
        "ring_high_water": ring.stats.high_water,
        "integrated_exposure_s": round(sum(r.exposure_s for r in stacker.reports if r.accepted), 6),
        "frame_latency_ms_median": round(float(np.median(stack_ms)), 3) if stack_ms else None,
        "camera": getattr(driver, "name", "?"),
    }
