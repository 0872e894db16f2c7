"""Synthetic motion blur in the time gaps between exposures (paper section 3.3).

Two implementations behind one small interface (``observe`` each aligned frame,
``finish`` with the plain aligned mean):

``paper``  The paper, faithfully: dense coarse-to-fine flow (Farneback) between
           neighbouring aligned frames, a background template from pixels moving
           < 2 px (earliest frame wins), S = the largest motion, S in-between
           frames per gap rendered by bilinear splatting along the motion vectors,
           holes filled from the template, everything summed. Holds every frame:
           it is the reference that ``auto`` is measured against.
``auto``   Ours. Works in a background thread as frames arrive, and only where
           things move: motion is detected on the stacker's small grey copies,
           and each moving region is interpolated at full resolution with flow
           projected to the in-between time (foreground wins collisions, so
           occlusions are not smeared), visibility tested both ways, and a
           forward-backward consistency check that falls back, softly, to the
           plain sum where the flow cannot be trusted (water, fast non-rigid
           motion). In-betweens are spaced by at most ``step_px`` of motion per
           gap and weighted by the true gap time. Memory: two full frames (the
           affine fill reads them as stored, into one buffer per band) and one
           correction image, whatever the burst length.
"""
from __future__ import annotations

import functools
import math
import queue
import threading
from concurrent.futures import ThreadPoolExecutor
import time
from typing import Any, Protocol

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from . import faults, rigid, trajectory
from .flow import dis_flow
from .frames import AlignedFrame, StackResult


class BlurConfig(BaseModel):
    """Tuning of the blur fill; defaults follow the paper where it gives a number."""

    model_config = ConfigDict(extra="forbid")

    background_px: float = Field(2.0, gt=0, description="motion below this is background (paper: 2 px)")
    max_inbetweens: int = Field(48, ge=1, le=512, description="cap on in-betweens per gap")
    step_px: float = Field(1.0, gt=0, description="auto: most motion between consecutive in-betweens")
    min_gap_fraction: float = Field(0.01, ge=0, lt=1, description="skip the fill when gaps are shorter than this "
                                    "(timestamp jitter); shorter gaps with motion across them are filled")
    min_gap_motion_px: float = Field(0.5, ge=0, description="... and where moving things cross less than this "
                                     "during the gap (full-resolution px), there is nothing to fill")
    fb_tolerance_px: float = Field(1.5, gt=0, description="auto: forward-backward disagreement still trusted")
    flow_short_side: int = Field(540, ge=64, description="auto: flow resolution (short side of the image)")
    max_tile_px: int = Field(1536, ge=32, description="auto: moving regions larger than this are done in tiles")
    trajectory: str = Field("auto", pattern="^(linear|auto)$",
                            description="auto: in-betweens along arcs where a region turns (a fitted rotation, "
                            "see trajectory.py), straight lines elsewhere; linear: straight lines everywhere")
    min_turn_deg: float = Field(5.0, gt=0, description="auto trajectory: a smaller turn per gap stays straight "
                                "(the chord is then within cos(turn/2) of the arc)")
    rigid: bool = Field(True, description="auto: large regions that move as one by whole-region affine warps "
                        "(rigid.py); false: every region by the general renderer")
    rigid_min_fraction: float = Field(0.25, gt=0, le=1, description="auto: a moving region covering at least this "
                                      "share of the frame that moves as one (the background of a subject-tracked "
                                      "pan) is rendered by whole-region affine warps (see rigid.py)")
    rigid_min_share: float = Field(0.8, gt=0, le=1, description="... when one affine map explains at least this "
                                   "share of its trusted moving flow")
    rigid_flow_short_side: int = Field(270, ge=64, description="auto: grey copies' resolution at which a region "
                                       "that moved as one in the last gap is checked and fitted again (its flow "
                                       "at the usual flow's detail, see AutoBlurFill._pan_goes_on)")


class BlurFill(Protocol):
    """``observe`` each aligned frame as it is stacked, then ``finish`` at shutter close with the
    plain aligned mean; ``close`` always (after finish, or instead of it on an error path)."""

    def observe(self, frame: AlignedFrame) -> None: ...

    def finish(self, plain: StackResult) -> tuple[np.ndarray, dict[str, Any]]: ...

    def nothing_to_fill(self) -> str | None:
        """Why ``finish`` will fill nothing, known before it runs (None: it may fill)."""

    def close(self) -> None: ...


def make_blur_fill(mode: str, config: BlurConfig | None = None,
                   stop: threading.Event | None = None) -> BlurFill | None:
    """``off`` gives None (plain aligned sum); ``paper`` and ``auto`` as described above.

    ``stop`` (the exposure's abort event) keeps ``observe`` from waiting on a worker that is
    not taking frames once the exposure is being stopped.
    """
    cfg = config or BlurConfig()
    if mode == "off":
        return None
    if mode == "paper":
        return PaperBlurFill(cfg, stop)
    if mode == "auto":
        return AutoBlurFill(cfg, stop)
    raise ValueError(f"blur fill mode {mode!r} unknown; use off, paper or auto")


def _tiles(box, tile: int, halo: int, shape) -> list[tuple[tuple[int, int, int, int], tuple[int, int, int, int]]]:
    """Split a (y0, y1, x0, x1) box into cores of at most ``tile`` px, each with the box it must
    read (core grown by ``halo``, clipped to the image)."""
    y0, y1, x0, x1 = box
    H, W = shape
    out = []
    for ty in range(y0, y1, tile):
        for tx in range(x0, x1, tile):
            core = (ty, min(y1, ty + tile), tx, min(x1, tx + tile))
            read = (max(0, core[0] - halo), min(H, core[1] + halo), max(0, core[2] - halo), min(W, core[3] + halo))
            out.append((core, read))
    return out


def _sample_region(field: np.ndarray, box, core, ff: int) -> np.ndarray:
    """A flow-scale field of region ``box`` sampled at the full-resolution pixels of ``core``."""
    y0, y1, x0, x1 = box
    c0, c1, c2, c3 = core
    hs, ws = field.shape[:2]
    sy = hs / (y1 - y0)
    sx = ws / (x1 - x0)
    mx = ((np.arange(c2, c3) - x0 + 0.5) * sx - 0.5).astype(np.float32)[None, :].repeat(c1 - c0, 0)
    my = ((np.arange(c0, c1) - y0 + 0.5) * sy - 0.5).astype(np.float32)[:, None].repeat(c3 - c2, 1)
    if field.shape[2] <= 4:
        return cv2.remap(field, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    raise ValueError("at most 4 channels")


def _field_rows(field: np.ndarray, box, r0: int, r1: int) -> np.ndarray:
    """A region's flow-scale field at the full-resolution pixels of its rows [r0, r1) (its whole
    width), bilinear with pixel centres as ``_sample_region`` takes them: one resize for the whole
    region, else the rows interpolated first and then one resize along them."""
    y0, y1, x0, x1 = box
    size = (x1 - x0, r1 - r0)
    if (r0, r1) == (y0, y1):
        return cv2.resize(field, size, interpolation=cv2.INTER_LINEAR)
    i0, i1, frac = rigid.bilinear_taps(r0, r1, y0, y1 - y0, field.shape[0])
    frac = frac.reshape(-1, *([1] * (field.ndim - 1)))
    lo = field[i0]
    # the same number of rows: cv2.resize then interpolates along each row only
    return cv2.resize(lo + (field[i1] - lo) * frac, size, interpolation=cv2.INTER_LINEAR)


@functools.lru_cache(maxsize=4)
def _pixel_grid(h: int, w: int) -> np.ndarray:
    """(h, w, 2) float32 x, y of every pixel; shared, so read-only (a pan's region keeps its size)."""
    grid = np.dstack(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)))
    grid.setflags(write=False)
    return grid


def _sq(d: np.ndarray) -> np.ndarray:
    """Squared length of a 2-vector field (faster than summing over the last axis)."""
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]


def _merge_boxes(boxes: list[list[int]]) -> list[list[int]]:
    """Merge overlapping [x0, y0, x1, y1] boxes until none overlap."""
    boxes = [list(b) for b in boxes]
    merged = True
    while merged:
        merged = False
        out: list[list[int]] = []
        for b in boxes:
            for o in out:
                if b[0] < o[2] and o[0] < b[2] and b[1] < o[3] and o[1] < b[3]:
                    o[0], o[1], o[2], o[3] = min(o[0], b[0]), min(o[1], b[1]), max(o[2], b[2]), max(o[3], b[3])
                    merged = True
                    break
            else:
                out.append(b)
        boxes = out
    return boxes


def _grey_u8(img: np.ndarray, unit: float) -> np.ndarray:
    """Perceptual (square-root) 8-bit grey of a linear image, for flow estimation."""
    if img.dtype == np.uint16:
        # Through a table: for mono the curve's values, 3x faster at 1080p. Colour first takes
        # OpenCV's integer grey, rounded to the uint16 step, which moves 0.1 % of the 8-bit codes
        # by one: 2x faster at 1080p than the float grey (7.9 -> 3.9 ms).
        return np.take(_grey_table(float(unit)), img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
    g = img if img.ndim == 2 else cv2.cvtColor(img.astype(np.float32, copy=False), cv2.COLOR_RGB2GRAY)
    return _grey_curve(g.astype(np.float32), unit)


def _grey_curve(g: np.ndarray, unit: float) -> np.ndarray:
    return np.clip(np.sqrt(np.maximum(g / unit, 0)) * 255.0, 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=4)
def _grey_table(unit: float) -> np.ndarray:
    return _grey_curve(np.arange(65536, dtype=np.float32), unit)


# --------------------------------------------------------------------------- paper
def splat_bilinear(img: np.ndarray, flow: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Forward-splat ``img`` by ``tau * flow`` with bilinear weights; returns (sum, weight)."""
    h, w = img.shape[:2]
    ch = 1 if img.ndim == 2 else img.shape[2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    xs = xx + tau * flow[..., 0]
    ys = yy + tau * flow[..., 1]
    x0 = np.floor(xs)
    y0 = np.floor(ys)
    fx, fy = xs - x0, ys - y0
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    flat = img.reshape(h * w, ch)
    acc = np.zeros((h * w, ch), np.float64)
    wsum = np.zeros(h * w, np.float64)
    for dx, dy, wt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        ok = ((xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)).ravel()
        idx = (yi * w + xi).ravel()[ok]
        wk = wt.ravel()[ok]
        wsum += np.bincount(idx, wk, minlength=h * w)
        for c in range(ch):
            acc[:, c] += np.bincount(idx, wk * flat[ok, c], minlength=h * w)
    shape = img.shape
    return acc.reshape(shape).astype(np.float32), wsum.reshape(h, w).astype(np.float32)


class PaperBlurFill:
    """The paper's method, kept as the reference (holds all frames in float32)."""

    def __init__(self, cfg: BlurConfig, stop: threading.Event | None = None):
        self.cfg = cfg
        self.frames: list[np.ndarray] = []
        # The fill runs at close on the exposure's thread, for up to minutes on large frames: an
        # abort or a shutdown must end it, or the daemon's grace runs out and nothing is saved.
        self._stop = stop or threading.Event()

    def observe(self, frame: AlignedFrame) -> None:
        self.frames.append(frame.image.astype(np.float32) / frame.unit)

    def close(self) -> None:
        self.frames = []

    def nothing_to_fill(self) -> str | None:
        return "fewer than two frames" if len(self.frames) < 2 else None

    def finish(self, plain) -> tuple[np.ndarray, dict[str, Any]]:
        t0 = time.perf_counter()
        n = len(self.frames)
        if n < 2:
            return plain.image, {"mode": "paper", "applied": False, "why": "fewer than two frames"}
        stopped = (plain.image, {"mode": "paper", "applied": False,
                                 "why": "stopped during the fill (abort or shutdown); the plain aligned sum was written"})
        greys = [_grey_u8(f, 1.0) for f in self.frames]
        flows = []
        for k in range(n - 1):
            if self._stop.is_set():
                return stopped
            flows.append(cv2.calcOpticalFlowFarneback(greys[k], greys[k + 1], None, 0.5, 5, 15, 3, 5, 1.2, 0))
        mags = [np.hypot(f[..., 0], f[..., 1]) for f in flows]
        max_motion = float(max(m.max() for m in mags))
        s = int(min(self.cfg.max_inbetweens, math.ceil(max_motion)))
        stats: dict[str, Any] = {"mode": "paper", "max_motion_px": round(max_motion, 3), "S": s,
                                 "moving_fraction": round(float(np.mean(np.maximum.reduce(mags) >= self.cfg.background_px)), 5)}
        if max_motion < self.cfg.background_px:
            stats.update(applied=False, why="nothing moves more than the background threshold",
                         time_s=round(time.perf_counter() - t0, 4))
            return plain.image, stats
        # Background template: the earliest frame in which a pixel moves < 2 px.
        template = np.zeros_like(self.frames[0])
        have = np.zeros(self.frames[0].shape[:2], bool)
        for k in range(n):
            bg = mags[min(k, n - 2)] < self.cfg.background_px
            take = bg & ~have
            template[take] = self.frames[k][take]
            have |= take
        template[~have] = plain.image[~have]
        total = np.sum(self.frames, axis=0, dtype=np.float32)
        holes = 0
        for k in range(n - 1):
            for i in range(1, s + 1):
                if self._stop.is_set():
                    return stopped
                acc, wsum = splat_bilinear(self.frames[k], flows[k], i / (s + 1))
                hole = wsum < 1e-3
                holes += int(hole.sum())
                wdiv = np.where(hole, 1.0, wsum)
                inb = acc / (wdiv[..., None] if acc.ndim == 3 else wdiv)
                inb[hole] = template[hole]
                total += inb
        img = total / (n + (n - 1) * s)
        # The paper assumes full overlap; at borders not covered by every frame keep the plain mean.
        img = np.where((plain.count >= n)[..., None] if img.ndim == 3 else plain.count >= n, img, plain.image)
        stats.update(applied=True, hole_pixels=holes, time_s=round(time.perf_counter() - t0, 4))
        return img.astype(np.float32, copy=False), stats


# --------------------------------------------------------------------------- auto
RIGID_PASSES = 8  # in-betweens whose weight fields the affine fill holds at once (1080p: 2 MB each)
NO_GAPS = "frames have no gaps (exposure = frame period); give --exposure-s if they were shorter"


def _gap_worth_filling(dt_s: float, exposure_s: float, cfg) -> bool:
    """A gap between two frames ``dt_s`` apart (mid to mid), each exposed ``exposure_s`` (their
    mean): longer than timestamp jitter (``min_gap_fraction`` of the period)."""
    return dt_s > 0 and (dt_s - exposure_s) / dt_s >= cfg.min_gap_fraction


class AutoBlurFill:
    """Incremental, region-limited, occlusion-aware blur fill (see module docstring)."""

    def nothing_to_fill(self) -> str | None:
        """Why the close will have nothing to fill, from the frames' times alone (the worker may
        still be behind): fewer than two frames, or no gap worth filling between any two; else None."""
        seen = self._seen
        if len(seen) < 2:
            return "fewer than two frames"
        if not any(_gap_worth_filling(b[0] - a[0], 0.5 * (a[1] + b[1]), self.cfg) for a, b in zip(seen, seen[1:])):
            return NO_GAPS
        return None

    def __init__(self, cfg: BlurConfig, stop: threading.Event | None = None):
        self.cfg = cfg
        self._q: queue.Queue = queue.Queue(maxsize=1)  # each waiting frame is a full-size copy
        self._thread: threading.Thread | None = None
        self._stop = stop or threading.Event()
        self._closing = threading.Event()
        self._missed = 0  # frames given up on while stopping: the fill is then not applied
        self._error: BaseException | None = None
        self._prev: AlignedFrame | None = None
        self._first: AlignedFrame | None = None
        self._correction: np.ndarray | None = None  # sum over gaps of (in-betweens - cross-fade), time units
        self._mask_small: np.ndarray | None = None  # where any gap moved, working scale
        self._grey_scale: float | None = None
        self._dis_detect = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
        self._dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
        self._dis_finer: dict[int, cv2.DISOpticalFlow] = {}  # levels finer -> DIS (see _pan_goes_on)
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="sssi-blurtile")
        self._turns: list[tuple[np.ndarray, float]] = []  # this gap's fitted turns: centre (full px), rad/s
        self._last_turns: list[tuple[np.ndarray, float]] = []  # the previous gap's
        self._gap_dt = 0.0
        self._grey_cache: dict[tuple, np.ndarray] = {}  # (frame index, box, size) -> flow-resolution grey
        self._pan_box: tuple[int, int, int, int] | None = None  # the last gap's one affine region (whole frame)
        self.gaps: list[dict[str, Any]] = []
        self.times: list[tuple[float, float]] = []  # (t_mid, exposure) of each frame
        self._seen: list[tuple[float, float]] = []  # the same, as handed over (the worker may be behind)
        self.work_s = 0.0

    # Frames arrive on the stacker's thread; the work happens on ours.
    def observe(self, frame: AlignedFrame) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="sssi-blurfill", daemon=True)
            self._thread.start()
        own = AlignedFrame(frame.index, frame.t_mid_s, frame.exposure_s, frame.image.copy(), frame.unit,
                           frame.grey_small.copy(), frame.factor)
        self._seen.append((frame.t_mid_s, frame.exposure_s))
        while True:  # back-pressure on the stacker, but never past a stop
            try:
                self._q.put(own, timeout=0.1)
                return
            except queue.Full:
                if self._stop.is_set() or self._closing.is_set():
                    self._missed += 1
                    return

    def _run(self) -> None:
        while True:
            fr = self._q.get()
            if fr is None or self._closing.is_set():
                return
            if self._error is not None:
                continue
            try:
                t0 = time.perf_counter()
                faults.check("blurfill_worker")
                self._take(fr)
                self.work_s += time.perf_counter() - t0
            except BaseException as e:  # the plain sum is still good; report, don't crash the exposure
                self._error = e

    def _take(self, fr: AlignedFrame) -> None:
        self.times.append((fr.t_mid_s, fr.exposure_s))
        if self._first is None:
            self._first = fr
            g = fr.grey_small
            self._grey_scale = 255.0 / max(float(np.percentile(g, 99.5)), 1e-6)
            self._mask_small = np.zeros(g.shape, np.float32)
        if self._prev is not None:
            self._gap(self._prev, fr)
        self._prev = fr  # after the last frame: the last frame

    def _small_u8(self, g: np.ndarray) -> np.ndarray:
        return np.clip(g * self._grey_scale, 0, 255).astype(np.uint8)

    def _gap(self, a: AlignedFrame, b: AlignedFrame) -> None:
        cfg = self.cfg
        dt = b.t_mid_s - a.t_mid_s
        e = 0.5 * (a.exposure_s + b.exposure_s)
        gap_time = dt - e
        # + 0.0: a float hair below zero (no gap) is printed 0.0, not -0.0; a real overlap stays negative
        info: dict[str, Any] = {"between": [a.index, b.index], "gap_s": round(gap_time, 6) + 0.0}
        self._gap_dt = dt
        self.gaps.append(info)
        if not _gap_worth_filling(dt, e, cfg):
            info["skipped"] = "no gap worth filling"
            return
        if self._pan_box is not None and self._pan_goes_on(a, b, dt, e, gap_time, info):
            return
        f = a.factor
        ga, gb = self._small_u8(a.grey_small), self._small_u8(b.grey_small)
        flow = dis_flow(self._dis_detect, ga, gb)
        mag = np.hypot(flow[..., 0], flow[..., 1]) * f
        # Moving means: the flow says so AND the pixels really changed. Flow alone invents
        # motion in flat or noisy areas; the change test (against the noise floor, from the
        # median difference) throws that out.
        diff = cv2.GaussianBlur(cv2.absdiff(ga, gb), (5, 5), 0)
        thr = max(3.0, 3.0 * float(np.median(diff)))
        moving = ((mag >= cfg.background_px) & (diff > thr)).astype(np.uint8)
        moving = cv2.morphologyEx(moving, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        info["moving_fraction"] = round(float(moving.mean()), 5)
        if not moving.any():
            info["max_motion_px"] = round(float(mag.max()), 3)
            return
        # A short gap is worth filling as long as things move across it: a 5 % gap at 21 px per
        # period is a 1 px hole in every trail (measured: duty 0.95 unfilled was 0.66 dB below
        # the fill at 0.9, the truth).
        fastest = float(mag[moving > 0].max())
        in_gap = fastest * gap_time / dt
        if in_gap < cfg.min_gap_motion_px:
            info["max_motion_px"] = round(fastest, 3)
            info["skipped"] = f"things move {in_gap:.2f} px during the gap: nothing to fill"
            return
        # Each moving blob grows by its own largest motion (the trail it sweeps), not the global one.
        n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(moving, connectivity=8)
        blob_max = np.zeros(n_lab)
        on = moving > 0
        np.maximum.at(blob_max, labels[on], mag[on])
        boxes = []
        for i in range(1, n_lab):
            x, y, w, h, _area = stats[i]
            r = int(math.ceil(blob_max[i] / f)) + 1
            boxes.append([max(0, x - r), max(0, y - r), min(ga.shape[1], x + w + r), min(ga.shape[0], y + h + r)])
        boxes = _merge_boxes(boxes)
        for x0, y0, x1, y1 in boxes:
            cv2.rectangle(self._mask_small, (x0, y0), (x1 - 1, y1 - 1), 1.0, -1)
        H, W = a.image.shape[:2]
        regions = []
        self._turns, self._last_turns = [], self._turns
        for x0, y0, x1, y1 in boxes:
            box = (max(0, y0 * f - 8), min(H, y1 * f + 8), max(0, x0 * f - 8), min(W, x1 * f + 8))
            try:
                regions.append(self._render_region(a, b, box, dt, e, gap_time, info))
            except (cv2.error, ValueError) as err:  # one bad region: the plain sum stands there
                info.setdefault("region_errors", []).append(f"{box}: {str(err).strip().splitlines()[-1][:160]}")
        info["regions"] = regions
        # One region, the whole frame, that moved as one (a subject-tracked pan's background) is tried
        # first next gap: nothing can move out of that box. A smaller one's box moves on with it.
        whole = (0, H, 0, W)
        one = len(boxes) == 1 and len(regions) == 1 and regions[0]["trajectory"] == "affine"
        self._pan_box = whole if one and tuple(regions[0]["box_yx"]) == (0, 0, H, W) else None

    def _pan_goes_on(self, a: AlignedFrame, b: AlignedFrame, dt: float, e: float, gap_time: float,
                     info: dict) -> bool:
        """The last gap's one region, the whole frame, moved as one: fill it again with affine warps
        if it still does, without looking for movers again (profiled: about an eighth of a 1080p
        pan's gap), and on grey copies at ``rigid_flow_short_side`` (half the usual, at 1080p): one
        affine map and where it holds need no per-pixel motion, so the trust, the members and the
        fit are worked out on a quarter of the pixels. DIS then runs one level finer, so its patches
        cover what they cover at the usual scale: with its usual levels the band it gets wrong at the
        edges the pan uncovers doubled (measured, 640x480 pan: the frame 0.6 dB below the usual
        scale's). Measured, 1080p pan, 8 frames, against the tracking camera's truth: background
        56.14 -> 56.35 dB (mono), 56.47 -> 56.67 (RGB), the whole frame 46.87 -> 46.94 and
        49.07 -> 49.20; a gap 112-142 -> 81-89 ms (mono, the fill alone, three alternations with the
        code before). False (nothing written) if the region no longer moves as one."""
        box, self._pan_box = self._pan_box, None
        try:
            region = self._render_region(a, b, box, dt, e, gap_time, info, rigid_only=True)
        except (cv2.error, ValueError):
            return False  # detection looks again, and says what fails
        if region is None:
            return False
        region["found_by"] = "the previous gap's region"
        self._turns, self._last_turns = [], self._turns
        info["regions"] = [region]
        self._pan_box = box
        return True

    def _render_region(self, a: AlignedFrame, b: AlignedFrame, box, dt, e, gap_time, info,
                       rigid_only: bool = False) -> dict[str, Any] | None:
        """Fill one moving region's gap. Flow, trust and the motion at each in-between time are
        worked out once for the region at flow resolution; the full-resolution rendering is done
        in tiles (read with a halo as wide as the motion), so memory stays bounded whatever the
        region's size, and written straight into the correction image. ``rigid_only``: only if
        the region moves as one, by more than ``min_gap_motion_px`` in the gap (else None, and
        nothing is written)."""
        cfg = self.cfg
        y0, y1, x0, x1 = box
        H, W = a.image.shape[:2]
        h, w = y1 - y0, x1 - x0
        usual = max(1, int(round(min(H, W) / cfg.flow_short_side)))
        ff = max(1, int(round(min(H, W) / cfg.rigid_flow_short_side))) if rigid_only else usual
        hs, ws = max(16, h // ff), max(16, w // ff)
        sa, sb = self._flow_grey(a, box, (ws, hs)), self._flow_grey(b, box, (ws, hs))
        dis = self._finer_dis(ff / usual)
        fa = dis_flow(dis, sa, sb)  # A -> B, flow-scale pixels
        fb = dis_flow(dis, sb, sa)  # B -> A
        grid_s = _pixel_grid(hs, ws)
        # Forward-backward consistency: a point's trip A -> B -> A should come home.
        back_at_a = cv2.remap(fb, grid_s + fa, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        back_at_b = cv2.remap(fa, grid_s + fb, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        # In the usual scale's flow px at any scale: DIS's errors are about constant in flow px (measured,
        # 1080p pan, copies of 270 rows: a tolerance scaled with them put 10 % of the background off the
        # map, against 7 %, and cost it 0.6 dB).
        tol2 = (cfg.fb_tolerance_px / usual) ** 2
        ca = np.exp(-_sq(fa + back_at_a) / tol2).astype(np.float32)
        cb = np.exp(-_sq(fb + back_at_b) / tol2).astype(np.float32)
        if cfg.rigid and h * w >= cfg.rigid_min_fraction * H * W:
            motion = rigid.fit_rigid(fa, fb, ca, cb, box, cfg.background_px / ff, math.sqrt(tol2),
                                     cfg.rigid_min_share, cfg.min_turn_deg)
            if motion is not None:
                reach = rigid.largest_displacement(motion, hs, ws) * ff
                if not (rigid_only and reach * gap_time / dt < cfg.min_gap_motion_px):
                    return self._render_rigid(a, b, box, motion, reach, dt, e, gap_time, info, hs, ws)
        if rigid_only:
            return None
        mag_a = np.hypot(fa[..., 0], fa[..., 1])
        mag_b = np.hypot(fb[..., 0], fb[..., 1])
        max_motion = float(max(mag_a.max(), mag_b.max())) * ff
        turn = None
        if cfg.trajectory == "auto":
            turn = self._fit_turn(sa, sb, fa, fb, ca, cb, grid_s, box, ff, tol2)
            if turn is not None:  # the refined turn may move the body further than its flow said
                on = turn[1] > 0.5
                if on.any():
                    d = turn[0].points_at(grid_s, 1.0)[on] - grid_s[on]
                    max_motion = max(max_motion, float(np.sqrt(_sq(d).max())) * ff)
        # Candidates for the motion field at time tau: every pixel of A (moving +tau*v) and of B.
        xx, yy = grid_s[..., 0].ravel(), grid_s[..., 1].ravel()
        px, py = np.concatenate([xx, xx]), np.concatenate([yy, yy])
        vx = np.concatenate([fa[..., 0].ravel(), -fb[..., 0].ravel()])
        vy = np.concatenate([fa[..., 1].ravel(), -fb[..., 1].ravel()])
        along = np.concatenate([np.ones(hs * ws, np.float32), -np.ones(hs * ws, np.float32)])
        # Priority buckets (static < moving < moving and trusted), radix-sorted: where several
        # candidates land on one pixel, the last written wins, i.e. the trusted foreground.
        still = cfg.background_px / ff
        prio = np.concatenate([((mag_a >= still).astype(np.uint8) * (1 + (ca > 0.5))).ravel(),
                               ((mag_b >= still).astype(np.uint8) * (1 + (cb > 0.5))).ravel()])
        order = np.argsort(prio, kind="stable")
        px, py, vx, vy, along = (v[order] for v in (px, py, vx, vy, along))
        s, taus, wt = self._inbetween_times(max_motion, dt, e, gap_time)
        if self._correction is None:
            self._correction = np.zeros(a.image.shape, np.float32)
        tiles = _tiles(box, cfg.max_tile_px, int(min(cfg.max_tile_px // 2, math.ceil(max_motion) + 8)), (H, W))
        grids = [np.dstack(np.meshgrid(np.arange(c2 - r2, c3 - r2, dtype=np.float32),
                                       np.arange(c0 - r0, c1 - r0, dtype=np.float32)))
                 for (c0, c1, c2, c3), (r0, r1, r2, r3) in tiles]  # output pixel -> position in the read box
        cross = np.zeros((hs, ws, 2), np.float32)  # weights of the cross-fade fallback, applied once
        fallback = 0.0
        if turn is not None:
            rot, mem_a, mem_b = turn
        for tau in map(float, taus):
            v = self._motion_at(px, py, vx, vy, along, tau, hs, ws)
            # Trust: does each frame's own flow agree with the projected motion where we sample it?
            pa = grid_s - tau * v
            pb = grid_s + (1 - tau) * v
            va = cv2.remap(fa, pa, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            vb = cv2.remap(fb, pb, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            ka = cv2.remap(ca, pa, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            kb = cv2.remap(cb, pb, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            oa = np.exp(-_sq(va - v) / tol2) * ka
            ob = np.exp(-_sq(vb + v) / tol2) * kb
            wa, wb = (1 - tau) * oa, tau * ob
            rel = np.clip(np.maximum(oa, ob), 0, 1)
            den = wa + wb + 1e-6
            # Per pixel: A sampled back along the motion, B forward, and (where the flow can't be
            # trusted) the plain cross-fade, blended softly so there are no seams.
            if turn is None:
                fields = np.dstack([v[..., 0] * ff, v[..., 1] * ff, wt * rel * wa / den, wt * rel * wb / den]).astype(np.float32)
                cross[..., 0] += wt * (1 - rel) * (1 - tau)
                cross[..., 1] += wt * (1 - rel) * tau
                fallback += float(np.mean(rel < 0.5))
            else:
                # On the turning body the point at x came from A along the arc and goes on to B
                # along it; elsewhere the straight-line motion as above, blended by membership.
                ra, rb = rot.points_at(grid_s, -tau), rot.points_at(grid_s, 1 - tau)
                m = np.maximum(cv2.remap(mem_a, ra, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
                               cv2.remap(mem_b, rb, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
                m3, k = m[..., None], 1 - m
                d_a = (grid_s - (m3 * ra + (1 - m3) * pa)) * ff
                d_b = ((m3 * rb + (1 - m3) * pb) - grid_s) * ff
                fields = (np.ascontiguousarray(np.dstack([d_a, d_b]), np.float32),
                          np.dstack([wt * (m * (1 - tau) + k * rel * wa / den),
                                     wt * (m * tau + k * rel * wb / den)]).astype(np.float32))
                cross[..., 0] += wt * k * (1 - rel) * (1 - tau)
                cross[..., 1] += wt * k * (1 - rel) * tau
                fallback += float(np.mean(k * (rel < 0.5) > 0.5))
            self._each_tile(lambda t: self._render_tile(a, b, box, t[0][0], t[0][1], t[1], ff, fields, tau),
                            list(zip(tiles, grids)))
        half = np.float32(0.5 * gap_time)
        for core, _read in tiles:
            c0, c1, c2, c3 = core
            cw = _sample_region(cross, box, core, ff)
            ia = a.image[c0:c1, c2:c3].astype(np.float32) * np.float32(1.0 / a.unit)
            ib = b.image[c0:c1, c2:c3].astype(np.float32) * np.float32(1.0 / b.unit)
            # Store only the difference from what the plain sum already says about this gap.
            ka, kb = cw[..., 0] - half, cw[..., 1] - half
            if ia.ndim == 3:
                ka, kb = ka[..., None], kb[..., None]
            self._correction[c0:c1, c2:c3] += ia * ka + ib * kb
        info["max_motion_px"] = round(max(info.get("max_motion_px", 0.0), max_motion), 3)
        info["S"] = max(info.get("S", 0), s)
        out = {"box_yx": [int(y0), int(x0), int(y1), int(x1)], "S": s, "max_motion_px": round(max_motion, 3),
               "tiles": len(tiles), "fallback_fraction": round(fallback / len(taus), 4),
               "trajectory": "linear" if turn is None else "rotation"}
        if turn is not None:
            c = trajectory.to_full(rot, box, (hs, ws))
            out["rotation"] = {"centre_xy_px": [round(float(c[0]), 2), round(float(c[1]), 2)],
                               "turn_deg": round(math.degrees(rot.angle_rad), 3), "frames_fitted": rot.frames,
                               "inlier_share": round(rot.inlier_share, 3), "rms_px": round(rot.rms_px * ff, 3)}
        return out

    def _each_tile(self, render, tiles: list) -> None:
        """``render(tile)`` for each tile: on the pool when there are several (tiles write disjoint
        parts of the correction, so they are safe in parallel)."""
        if len(tiles) > 1:
            list(self._pool.map(render, tiles))
        else:
            render(tiles[0])

    def _finer_dis(self, coarser: float) -> cv2.DISOpticalFlow:
        """The region flow's DIS for grey copies ``coarser`` times coarser than the usual: as many
        pyramid levels finer inside it, so that its patches cover what they cover at the usual scale."""
        finer = min(self._dis.getFinestScale(), max(0, int(round(math.log2(max(coarser, 1.0))))))
        if not finer:
            return self._dis
        if finer not in self._dis_finer:
            dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
            dis.setFinestScale(self._dis.getFinestScale() - finer)
            self._dis_finer[finer] = dis
        return self._dis_finer[finer]

    def _flow_grey(self, fr: AlignedFrame, box, size: tuple[int, int]) -> np.ndarray:
        """The region's grey copy at flow resolution. A frame is B of one gap and A of the next, and a
        large region (a pan's whole background) keeps its box: the copy is made once for both."""
        key = (fr.index, tuple(box), size)
        got = self._grey_cache.get(key)
        if got is None:
            y0, y1, x0, x1 = box
            img = fr.image[y0:y1, x0:x1]
            if img.ndim == 3:  # linear, so grey and averaging commute
                img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
            # Averaged in linear light, then the curve, on the small copy (full resolution: 5-7 ms at 1080p)
            got = _grey_u8(cv2.resize(img, size, interpolation=cv2.INTER_AREA), fr.unit)
            # only the newest frame's copies can be asked for again (by the next gap)
            self._grey_cache = {k: v for k, v in self._grey_cache.items() if k[0] >= fr.index}
            self._grey_cache[key] = got
        return got

    def _inbetween_times(self, max_motion: float, dt: float, e: float, gap_time: float):
        """How many in-betweens, at which fractions of the gap, each weighing what.

        Each in-between is made from motion-blurred keyframes, so it already smears over the blur
        length v*e; spaced by that length (or step_px if longer) they tile the gap like one
        continuous exposure. Each weighs gap_time / S."""
        cfg = self.cfg
        spacing = max(cfg.step_px, max_motion * e / dt)
        s = int(min(cfg.max_inbetweens, max(1, math.ceil(max_motion * (gap_time / dt) / spacing))))
        lo = 0.5 * e / dt
        return s, lo + (np.arange(s) + 0.5) / s * (1 - 2 * lo), np.float32(gap_time / s)

    def _render_rigid(self, a: AlignedFrame, b: AlignedFrame, box, motion: rigid.RigidMotion, max_motion: float,
                      dt: float, e: float, gap_time: float, info: dict, hs: int, ws: int) -> dict[str, Any]:
        """A large region that moves as one: each in-between by two affine warps (see rigid.py),
        written into the correction image as the general renderer writes it: the reads, minus the
        plain cross-fade they replace. Each in-between's weights are the plain (1 - tau, tau)
        shares except in the boxes around what does not follow the motion (the subject, other
        movers, the edge the pan uncovers): they are worked out only there, at flow scale, into a
        region-wide field of the shares (profiled, 1080p mono pan: this renderer's part of a gap
        about 100 -> 60 ms, against weighting each box at full resolution), which ``_rigid_band``
        applies. Bands of the region's full width, each no larger than a tile, bound the memory
        and share the cores; each does a lot of up to RIGID_PASSES in-betweens at once."""
        cfg = self.cfg
        s, taus, wt = self._inbetween_times(max_motion, dt, e, gap_time)
        if self._correction is None:
            self._correction = np.zeros(a.image.shape, np.float32)
        y0, y1, x0, x1 = box
        dboxes = rigid.deviation_boxes(motion)
        rows = max(1, cfg.max_tile_px * cfg.max_tile_px // (x1 - x0))
        bands = [(r, min(y1, r + rows)) for r in range(y0, y1, rows)]
        frames = (a.image, b.image)  # read in their stored form (uint16 linear, or float32)
        units = (1.0 / a.unit, 1.0 / b.unit)
        # Per box, the cross-fade weights of A and of B that the reads replace, summed over the gap.
        rel_sums = [(np.zeros((by1 - by0, bx1 - bx0), np.float32), np.zeros((by1 - by0, bx1 - bx0), np.float32))
                    for bx0, by0, bx1, by1 in dboxes]
        # A few in-betweens' weight fields at a time (flow scale), each band then doing them all at
        # once: a colour band's planes are held only while that band is done, and the fields held
        # stay a few whatever S.
        taus = [float(t) for t in taus]
        for k in range(0, len(taus), RIGID_PASSES):
            passes = [(tau, *self._rigid_fields(motion, tau, float(wt), dboxes, rel_sums, units)) for tau in
                      taus[k:k + RIGID_PASSES]]
            if k + RIGID_PASSES >= len(taus):  # the last lot: the frames' own pass too
                passes.append((None, *self._replaced_fields(dboxes, rel_sums, (hs, ws), gap_time, units)))
            self._each_tile(lambda band: self._rigid_band(frames, box, band, passes, motion.matrix_full, dboxes),
                            bands)
        info["max_motion_px"] = round(max(info.get("max_motion_px", 0.0), max_motion), 3)
        info["S"] = max(info.get("S", 0), s)
        return {"box_yx": [int(y0), int(x0), int(y1), int(x1)], "S": s, "max_motion_px": round(max_motion, 3),
                "tiles": len(bands), "flow_size": [ws, hs], "off_map_fraction": round(1.0 - float(motion.member_a.mean()), 4),
                "trajectory": "affine", "affine": {"inlier_share": round(motion.inlier_share, 3),
                                                   "turn_deg": round(motion.turn_deg, 3),
                                                   "weighted_boxes": len(dboxes)}}

    @staticmethod
    def _rigid_fields(motion: rigid.RigidMotion, tau: float, wt: float, dboxes: list, rel_sums: list,
                      units: tuple[float, float]) -> tuple[list[np.ndarray], tuple[float, float]]:
        """The in-between at ``tau``'s weight fields for A's and B's reads (flow scale, 1/unit of each
        frame): the plain shares ``wt`` x (1 - tau, tau), and in the boxes ``dboxes`` the weights
        worked out there, whose replaced cross-fade is added to ``rel_sums``; and the two plain
        shares, as the fields hold them outside the boxes."""
        shares = (wt * (1 - tau), wt * tau)
        plain = tuple(float(np.float32(share * unit)) for share, unit in zip(shares, units))
        fields = [np.full(motion.member_a.shape, p, np.float32) for p in plain]
        for (bx0, by0, bx1, by1), (ra, rb) in zip(dboxes, rel_sums):
            w_a, w_b, rel = rigid.inbetween_weights(motion, tau, wt, (bx0, by0, bx1, by1))
            cv2.multiply(w_a, units[0], dst=fields[0][by0:by1, bx0:bx1])
            cv2.multiply(w_b, units[1], dst=fields[1][by0:by1, bx0:bx1])
            cv2.scaleAdd(rel, shares[0], ra, dst=ra)
            cv2.scaleAdd(rel, shares[1], rb, dst=rb)
        return fields, plain

    @staticmethod
    def _replaced_fields(dboxes: list, rel_sums: list, shape: tuple[int, int], gap_time: float,
                         units: tuple[float, float]) -> tuple[list[np.ndarray], tuple[float, float]]:
        """The weight fields of the frames themselves (flow scale, 1/unit of each), and their value
        outside the boxes: what the plain sum holds for the gap, per frame, is half of it, which the
        reads replace, so -gap/2 outside the boxes (the reads replaced all of it there); in them,
        minus the cross-fade the reads replaced (``rel_sums``), since the cross-fade they fall back
        on stays."""
        plain = tuple(float(np.float32(-0.5 * gap_time * u)) for u in units)
        fields = [np.full(shape, p, np.float32) for p in plain]
        for f, unit, i in zip(fields, units, (0, 1)):
            for (bx0, by0, bx1, by1), r in zip(dboxes, rel_sums):
                cv2.multiply(r[i], -unit, dst=f[by0:by1, bx0:bx1])
        return fields, plain

    def _rigid_band(self, frames: tuple[np.ndarray, np.ndarray], box, band: tuple[int, int], passes: list,
                    matrix_full: np.ndarray, dboxes: list) -> None:
        """correction += sum over ``passes`` of field_a . read_a + field_b . read_b, over rows ``band``
        of the region: the reads of ``frames`` (A, B, as stored) for the in-between at each pass's
        tau (the frames themselves for tau None), weighed by the region's flow-scale fields
        upsampled bilinearly.

        Colour: a field holds its plain share outside the deviation boxes ``dboxes`` (flow scale) and
        the pixel bilinear reaches beyond them (``rigid.deviation_patches``), so each read is
        added at that share in one pass over all three channels, and only in the patches is the
        field upsampled, to add its difference from the share. Mono: the field is upsampled once
        over the band and applied with the read in one multiply-add (there the patches' small
        calls cost more than they save). Measured, 1080p RGB pan, pipelined with the fill on
        (with the warped reads into one buffer and ``_malloc``): the subject 201-254 -> 140-146 ms
        a frame, against each plane read and weighed by the whole field (``bench_pan.py``: 1.56-1.97
        -> 1.13-1.41x background)."""
        r0, r1 = band
        y0, y1, x0, x1 = box
        core = (r0, r1, x0, x1)
        out = self._correction[r0:r1, x0:x1]
        mono = frames[0].ndim == 2
        flow_shape = passes[0][1][0].shape
        taps = [] if mono else [rigid.patch_taps(box, flow_shape, rect)
                                for rect in rigid.deviation_patches(dboxes, box, flow_shape, band)]
        buf = np.empty(out.shape, frames[0].dtype)  # every warped read of the band, in turn
        for tau, fields, shares in passes:
            to = (None, None) if tau is None else rigid.read_maps(matrix_full, tau, x0, r0)
            for img, field, share, m in zip(frames, fields, shares, to):
                read = img[r0:r1, x0:x1] if m is None else rigid.warp_read(img, m, core, out=buf)
                if mono:
                    cv2.accumulateProduct(read.astype(np.float32, copy=False), _field_rows(field, box, r0, r1), out)
                    continue
                cv2.addWeighted(out, 1.0, read, share, 0.0, dst=out, dtype=cv2.CV_32F)
                for tp in taps:
                    d = rigid.field_patch(field, tp)
                    d -= np.float32(share)
                    p0, p1, q0, q1 = tp.rect
                    sl = (slice(p0 - r0, p1 - r0), slice(q0 - x0, q1 - x0))
                    cv2.accumulateProduct(read[sl].astype(np.float32), cv2.merge([d] * read.shape[2]), out[sl])

    def _fit_turn(self, sa, sb, fa, fb, ca, cb, grid_s, box, ff, tol2):
        """A rotation fitted to the region's flow, with the masks of the pixels that follow it, or
        None (straight lines then). A centre that the previous gap also found (three frames on one
        axis) is averaged with it, and marks the fit as three-frame."""
        cfg = self.cfg
        hs, ws = sa.shape
        rot = trajectory.fit_rotation(fa, fb, ca, cb, cfg.background_px / ff, math.sqrt(tol2), cfg.min_turn_deg,
                                      min_share=0.3)
        if rot is None:
            return None
        moving = np.hypot(fa[..., 0], fa[..., 1]) >= cfg.background_px / ff
        trajectory.refine_angle(sa, sb, rot, grid_s, moving)
        c_full = trajectory.to_full(rot, box, (hs, ws))
        extent = min(box[1] - box[0], box[3] - box[2])
        self._turns.append((c_full, rot.angle_rad / max(self._gap_dt, 1e-9)))  # a candidate for the next gap
        for c_prev, w_prev in self._last_turns:
            # The same axis, turning at about the same rate over the gap before: three frames agree.
            if (np.hypot(*(c_prev - c_full)) <= max(4.0, 0.05 * extent)
                    and abs(w_prev * self._gap_dt - rot.angle_rad) <= 0.3 * abs(rot.angle_rad)):
                c_full = 0.5 * (c_full + c_prev)
                rot.centre, rot.frames = trajectory.from_full(c_full, box, (hs, ws)), 3
                break
        if rot.frames < 3 and rot.inlier_share < 0.5:
            return None  # a weak fit that no earlier gap confirms: straight lines
        mem_a, mem_b = trajectory.membership(sa, sb, fa, fb, rot, grid_s)
        return rot, mem_a, mem_b

    def _render_tile(self, a, b, box, core, read, grid, ff, fields, tau) -> None:
        """One in-between's contribution inside one tile, at full resolution. The frames are
        sampled in their stored form (uint16 linear) and the 1/unit scale rides on the weights."""
        c0, c1, c2, c3 = core
        r0, r1, r2, r3 = read
        ia = a.image[r0:r1, r2:r3]
        ib = b.image[r0:r1, r2:r3]
        if isinstance(fields, tuple):  # a turn: displacements back to A and on to B, then the weights
            d = _sample_region(fields[0], box, core, ff)
            wts = _sample_region(fields[1], box, core, ff)
            sa_img = cv2.remap(ia, grid - d[..., :2], None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            sb_img = cv2.remap(ib, grid + d[..., 2:], None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        else:
            f = _sample_region(fields, box, core, ff)  # vx, vy (full-res px), weight of A, weight of B
            vf = np.ascontiguousarray(f[..., :2])
            sa_img = cv2.remap(ia, cv2.scaleAdd(vf, -tau, grid), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            sb_img = cv2.remap(ib, cv2.scaleAdd(vf, 1 - tau, grid), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            wts = f[..., 2:]
        wts[..., 0] *= np.float32(1.0 / a.unit)
        wts[..., 1] *= np.float32(1.0 / b.unit)
        w_a, w_b = (wts[..., 0:1], wts[..., 1:2]) if ia.ndim == 3 else (wts[..., 0], wts[..., 1])
        out = self._correction[c0:c1, c2:c3]
        out += sa_img * w_a
        out += sb_img * w_b

    @staticmethod
    def _motion_at(px, py, vx, vy, along, tau, hs, ws) -> np.ndarray:
        """Motion field at time tau from the priority-sorted candidates (last write wins)."""
        t = np.where(along > 0, tau, tau - 1.0)  # A moves forward by tau*v, B back by (1-tau)*v
        qx = np.rint(px + t * vx).astype(np.int64)
        qy = np.rint(py + t * vy).astype(np.int64)
        ok = (qx >= 0) & (qx < ws) & (qy >= 0) & (qy < hs)
        idx = qy[ok] * ws + qx[ok]
        out = np.zeros((hs * ws, 2), np.float32)
        out[idx, 0] = vx[ok]
        out[idx, 1] = vy[ok]
        return out.reshape(hs, ws, 2)

    def close(self, timeout_s: float = 2.0) -> bool:
        """Stop the worker and the tile pool (frames not yet taken are dropped); True once ended."""
        self._closing.set()
        while True:  # make room for the end marker: waiting frames are dropped
            try:
                self._q.get_nowait()
            except queue.Empty:
                break
        try:
            self._q.put_nowait(None)
        except queue.Full:
            pass  # the worker took a frame in between; it sees _closing after that frame
        ended = True
        if self._thread is not None:
            self._thread.join(timeout_s)
            ended = not self._thread.is_alive()
        self._pool.shutdown(wait=ended)
        return ended

    def finish(self, plain: StackResult) -> tuple[np.ndarray, dict[str, Any]]:
        t0 = time.perf_counter()
        if self._thread is not None:
            while True:  # the worker takes its end marker; once stopping, it gets a bounded wait
                try:
                    self._q.put(None, timeout=0.1)
                    break
                except queue.Full:
                    if self._stop.is_set() and time.perf_counter() - t0 > 2.0:
                        break
            while self._thread.is_alive():
                self._thread.join(0.1)
                if self._stop.is_set() and time.perf_counter() - t0 > 2.0:
                    self._error = self._error or TimeoutError("the blur-fill worker did not finish within 2 s of the stop")
                    break
        self._pool.shutdown(wait=not self._thread or not self._thread.is_alive())
        wait_s = time.perf_counter() - t0
        stats: dict[str, Any] = {"mode": "auto", "gaps": self.gaps, "worker_s": round(self.work_s, 4)}
        if self._error is not None:
            stats.update(applied=False, error=f"{type(self._error).__name__}: {self._error}",
                         why="blur fill failed; the plain aligned sum was written")
            return plain.image, stats
        if self._missed and self._error is None:
            stats.update(applied=False, why=f"the exposure stopped before the fill took {self._missed} frame(s); "
                                            "the plain aligned sum was written")
            return plain.image, stats
        if self._correction is None or len(self.times) < 2:
            if len(self.times) < 2:
                why = "fewer than two frames"
            elif all(g.get("skipped") for g in self.gaps):
                why = NO_GAPS
            else:
                why = "nothing moved more than the background threshold in the gaps"
            stats.update(applied=False, why=why, time_s=round(time.perf_counter() - t0, 4))
            return plain.image, stats
        n = len(self.times)
        t_first, e_first = self.times[0]
        t_last, e_last = self.times[-1]
        span = (t_last + e_last / 2) - (t_first - e_first / 2)
        # Time weights differ from the plain mean's equal weights only at the two ends
        # (each end frame owns half a gap less); correct for that where things move.
        dt_mean = (t_last - t_first) / (n - 1)
        e_mean = float(np.mean([x[1] for x in self.times]))
        r_end = (e_mean + (dt_mean - e_mean) / 2) / span - 1.0 / n
        r_mid = dt_mean / span - 1.0 / n
        unit = self._first.unit
        h, w = plain.image.shape[:2]
        f = self._first.factor
        # Where to blend: the moving boxes (small mask, softened), scaled to full size on their
        # bounding box only, and only where every frame covered the pixel.
        soft = cv2.GaussianBlur(self._mask_small, (0, 0), 1.0)
        sy, sx = np.nonzero(soft > 1e-3)
        out = plain.image  # ours to change: the plain image is not used after this
        alpha = None
        if sy.size:
            sy0, sy1, sx0, sx1 = sy.min(), sy.max() + 1, sx.min(), sx.max() + 1
            y0, y1, x0, x1 = sy0 * f, min(h, sy1 * f), sx0 * f, min(w, sx1 * f)
            alpha = cv2.resize(soft[sy0:sy1, sx0:sx1], ((sx1 - sx0) * f, (sy1 - sy0) * f),
                               interpolation=cv2.INTER_LINEAR)[:y1 - y0, :x1 - x0]
            alpha *= plain.count[y0:y1, x0:x1] >= n
            sl = (slice(y0, y1), slice(x0, x1))
            p = out[sl]
            scale = plain.gain
            k = r_end - r_mid
            # out += alpha * (fill - plain), with fill - plain = scale/span * correction
            #   + scale*k * (first + last) - 2k * plain; done in place, one region, few passes.
            d = cv2.add(self._first.image[sl], self._prev.image[sl], dtype=cv2.CV_32F)
            d *= np.float32(scale * k / unit)
            d = cv2.scaleAdd(self._correction[sl], scale / span, d)
            d = cv2.scaleAdd(p, -2.0 * k, d)
            d *= alpha[..., None] if p.ndim == 3 else alpha
            p += d
        moving = 0.0 if alpha is None else float(np.count_nonzero(alpha > 0.5)) / (h * w)
        regions = [r for g in self.gaps for r in g.get("regions", [])]
        stats["trajectory"] = {"mode": self.cfg.trajectory, "regions": len(regions),
                               "on_arcs": sum(r.get("trajectory") == "rotation" for r in regions),
                               "affine": sum(r.get("trajectory") == "affine" for r in regions)}
        stats.update(applied=True, span_s=round(span, 6), moving_fraction=round(moving, 5),
                     max_motion_px=max((g.get("max_motion_px", 0.0) for g in self.gaps), default=0.0),
                     S_max=max((g.get("S", 0) for g in self.gaps), default=0),
                     wait_for_worker_s=round(wait_s, 4), time_s=round(time.perf_counter() - t0, 4))
        return out, stats

