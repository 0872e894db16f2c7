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
           gap and weighted by the true gap time. Memory: two full frames and
           one correction image, whatever the burst length.
"""
from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class BlurConfig(BaseModel):
    """Tuning of the blur fill; defaults follow the paper where it gives a number."""

    model_config = ConfigDict(extra="forbid")

    background_px: float = Field(2.0, gt=0, description="motion below this is background (paper: 2 px)")
    max_inbetweens: int = Field(48, ge=1, le=512, description="cap on in-betweens per gap")
    step_px: float = Field(1.0, gt=0, description="auto: most motion between consecutive in-betweens")
    min_gap_fraction: float = Field(0.05, ge=0, lt=1, description="skip the fill when gaps are shorter than this")
    fb_tolerance_px: float = Field(1.5, gt=0, description="auto: forward-backward disagreement still trusted")
    flow_short_side: int = Field(540, ge=64, description="auto: flow resolution (short side of the image)")


@dataclass
class AlignedFrame:
    """What the stacker hands on for each accepted frame, already in the reference view."""

    index: int
    t_mid_s: float
    exposure_s: float
    image: np.ndarray  # full resolution, linear; may be a buffer the stacker reuses: copy what you keep
    unit: float  # value of full scale in ``image``
    grey_small: np.ndarray  # aligned grey copy at the stacker's working scale (code values)
    factor: int  # full-resolution pixels per working pixel


class BlurFill(Protocol):
    def observe(self, frame: AlignedFrame) -> None: ...

    def finish(self, plain) -> tuple[np.ndarray, dict[str, Any]]: ...


def make_blur_fill(mode: str, config: BlurConfig | None = None) -> BlurFill | None:
    """``off`` gives None (plain aligned sum); ``paper`` and ``auto`` as described above."""
    cfg = config or BlurConfig()
    if mode == "off":
        return None
    if mode == "paper":
        return PaperBlurFill(cfg)
    if mode == "auto":
        return AutoBlurFill(cfg)
    raise ValueError(f"blur fill mode {mode!r} unknown; use off, paper or auto")


def _grey_u8(img: np.ndarray, unit: float) -> np.ndarray:
    """Perceptual (square-root) 8-bit grey of a linear image, for flow estimation."""
    g = img if img.ndim == 2 else cv2.cvtColor(img.astype(np.float32, copy=False), cv2.COLOR_RGB2GRAY)
    return np.clip(np.sqrt(np.maximum(g.astype(np.float32) / unit, 0)) * 255.0, 0, 255).astype(np.uint8)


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

    def __init__(self, cfg: BlurConfig):
        self.cfg = cfg
        self.frames: list[np.ndarray] = []

    def observe(self, frame: AlignedFrame) -> None:
        self.frames.append(frame.image.astype(np.float32) / frame.unit)

    def finish(self, plain) -> tuple[np.ndarray, dict[str, Any]]:
        t0 = time.perf_counter()
        n = len(self.frames)
        if n < 2:
            return plain.image, {"mode": "paper", "applied": False, "why": "fewer than two frames"}
        gain = plain.image.dtype.type(1.0)
        greys = [_grey_u8(f, 1.0) for f in self.frames]
        flows = [cv2.calcOpticalFlowFarneback(greys[k], greys[k + 1], None, 0.5, 5, 15, 3, 5, 1.2, 0)
                 for k in range(n - 1)]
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
        return (img * gain).astype(np.float32), stats


# --------------------------------------------------------------------------- auto
class AutoBlurFill:
    """Incremental, region-limited, occlusion-aware blur fill (see module docstring)."""

    def __init__(self, cfg: BlurConfig):
        self.cfg = cfg
        self._q: queue.Queue = queue.Queue(maxsize=2)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._prev: AlignedFrame | None = None
        self._first: AlignedFrame | None = None
        self._last: AlignedFrame | None = None
        self._correction: np.ndarray | None = None  # sum over gaps of (in-betweens - cross-fade), time units
        self._mask_small: np.ndarray | None = None  # where any gap moved, working scale
        self._grey_scale: float | None = None
        self._dis_detect = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
        self._dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        self.gaps: list[dict[str, Any]] = []
        self.times: list[tuple[float, float]] = []  # (t_mid, exposure) of each frame
        self.work_s = 0.0

    # Frames arrive on the stacker's thread; the work happens on ours.
    def observe(self, frame: AlignedFrame) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="sssi-blurfill", daemon=True)
            self._thread.start()
        own = AlignedFrame(frame.index, frame.t_mid_s, frame.exposure_s, frame.image.copy(), frame.unit,
                           frame.grey_small.copy(), frame.factor)
        self._q.put(own)

    def _run(self) -> None:
        while True:
            fr = self._q.get()
            if fr is None:
                return
            if self._error is not None:
                continue
            try:
                t0 = time.perf_counter()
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
        self._prev = fr
        self._last = fr

    def _small_u8(self, g: np.ndarray) -> np.ndarray:
        return np.clip(g * self._grey_scale, 0, 255).astype(np.uint8)

    def _gap(self, a: AlignedFrame, b: AlignedFrame) -> None:
        cfg = self.cfg
        dt = b.t_mid_s - a.t_mid_s
        e = 0.5 * (a.exposure_s + b.exposure_s)
        gap_time = dt - e
        info: dict[str, Any] = {"between": [a.index, b.index], "gap_s": round(gap_time, 6)}
        self.gaps.append(info)
        if dt <= 0 or gap_time / dt < cfg.min_gap_fraction:
            info["skipped"] = "no gap worth filling"
            return
        f = a.factor
        ga, gb = self._small_u8(a.grey_small), self._small_u8(b.grey_small)
        flow = self._dis_detect.calc(ga, gb, None)
        mag = np.hypot(flow[..., 0], flow[..., 1]) * f
        moving = (mag >= cfg.background_px).astype(np.uint8)
        moving = cv2.morphologyEx(moving, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        info["moving_fraction"] = round(float(moving.mean()), 5)
        if not moving.any():
            info["max_motion_px"] = round(float(mag.max()), 3)
            return
        reach = int(math.ceil(float(mag[moving > 0].max()) / f)) + 2
        grown = cv2.dilate(moving, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * reach + 1, 2 * reach + 1)))
        np.maximum(self._mask_small, grown.astype(np.float32), out=self._mask_small)
        n_lab, _, boxes, _ = cv2.connectedComponentsWithStats(grown, connectivity=8)
        H, W = a.image.shape[:2]
        regions = []
        for x, y, w, h, area in boxes[1:]:
            x0, y0 = max(0, x * f - 8), max(0, y * f - 8)
            x1, y1 = min(W, (x + w) * f + 8), min(H, (y + h) * f + 8)
            regions.append(self._render_region(a, b, (y0, y1, x0, x1), dt, e, gap_time, info))
        info["regions"] = regions

    def _render_region(self, a: AlignedFrame, b: AlignedFrame, box, dt, e, gap_time, info) -> dict[str, Any]:
        cfg = self.cfg
        y0, y1, x0, x1 = box
        H, W = a.image.shape[:2]
        ia = a.image[y0:y1, x0:x1].astype(np.float32) * (1.0 / a.unit)
        ib = b.image[y0:y1, x0:x1].astype(np.float32) * (1.0 / b.unit)
        h, w = ia.shape[:2]
        ff = max(1, int(round(min(H, W) / cfg.flow_short_side)))
        hs, ws = max(8, h // ff), max(8, w // ff)
        sa = cv2.resize(_grey_u8(ia, 1.0), (ws, hs), interpolation=cv2.INTER_AREA)
        sb = cv2.resize(_grey_u8(ib, 1.0), (ws, hs), interpolation=cv2.INTER_AREA)
        fa = self._dis.calc(sa, sb, None)  # A -> B, flow-scale pixels
        fb = self._dis.calc(sb, sa, None)  # B -> A
        yy, xx = np.mgrid[0:hs, 0:ws].astype(np.float32)
        # Forward-backward consistency: a point's trip A -> B -> A should come home.
        back_at_a = cv2.remap(fb, xx + fa[..., 0], yy + fa[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        back_at_b = cv2.remap(fa, xx + fb[..., 0], yy + fb[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        tol = cfg.fb_tolerance_px / ff
        ca = np.exp(-np.sum((fa + back_at_a) ** 2, axis=2) / (tol * tol)).astype(np.float32)
        cb = np.exp(-np.sum((fb + back_at_b) ** 2, axis=2) / (tol * tol)).astype(np.float32)
        mag_a = np.hypot(fa[..., 0], fa[..., 1])
        mag_b = np.hypot(fb[..., 0], fb[..., 1])
        max_motion = float(max(mag_a.max(), mag_b.max())) * ff
        # Candidates for the motion field at time tau: every pixel of A (moving +tau*v) and of B.
        px = np.concatenate([xx.ravel(), xx.ravel()])
        py = np.concatenate([yy.ravel(), yy.ravel()])
        vx = np.concatenate([fa[..., 0].ravel(), -fb[..., 0].ravel()])
        vy = np.concatenate([fa[..., 1].ravel(), -fb[..., 1].ravel()])
        along = np.concatenate([np.ones(hs * ws, np.float32), -np.ones(hs * ws, np.float32)])
        prio = np.concatenate([(mag_a * (0.25 + ca)).ravel(), (mag_b * (0.25 + cb)).ravel()])
        order = np.argsort(prio, kind="stable")
        px, py, vx, vy, along = (v[order] for v in (px, py, vx, vy, along))
        span_frac = gap_time / dt
        s = int(min(cfg.max_inbetweens, max(1, math.ceil(max_motion * span_frac / cfg.step_px))))
        lo = 0.5 * e / dt
        taus = lo + (np.arange(s) + 0.5) / s * (1 - 2 * lo)
        wt = gap_time / s
        acc = np.zeros_like(ia)
        fallback = 0.0
        gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
        ch = ia.ndim == 3
        for tau in map(float, taus):
            v = self._motion_at(px, py, vx, vy, along, float(tau), hs, ws)
            # Trust: does each frame's own flow agree with the projected motion where we sample it?
            va = cv2.remap(fa, xx - tau * v[..., 0], yy - tau * v[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            vb = cv2.remap(-fb, xx + (1 - tau) * v[..., 0], yy + (1 - tau) * v[..., 1], cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
            ka = cv2.remap(ca, xx - tau * v[..., 0], yy - tau * v[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            kb = cv2.remap(cb, xx + (1 - tau) * v[..., 0], yy + (1 - tau) * v[..., 1], cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
            oa = np.exp(-np.sum((va - v) ** 2, axis=2) / (tol * tol)) * ka
            ob = np.exp(-np.sum((vb - v) ** 2, axis=2) / (tol * tol)) * kb
            wa = ((1 - tau) * oa).astype(np.float32)
            wb = (tau * ob).astype(np.float32)
            rel = np.clip(np.maximum(oa, ob), 0, 1).astype(np.float32)
            # Up to full resolution, inside the region only.
            vf = cv2.resize(v, (w, h), interpolation=cv2.INTER_LINEAR) * ff
            wa_f = cv2.resize(wa, (w, h), interpolation=cv2.INTER_LINEAR)
            wb_f = cv2.resize(wb, (w, h), interpolation=cv2.INTER_LINEAR)
            rel_f = cv2.resize(rel, (w, h), interpolation=cv2.INTER_LINEAR)
            sa_img = cv2.remap(ia, gx - tau * vf[..., 0], gy - tau * vf[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            sb_img = cv2.remap(ib, gx + (1 - tau) * vf[..., 0], gy + (1 - tau) * vf[..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
            den = wa_f + wb_f + 1e-6
            if ch:
                wa_f, wb_f, den, rel_c = wa_f[..., None], wb_f[..., None], den[..., None], rel_f[..., None]
            else:
                rel_c = rel_f
            interp = (wa_f * sa_img + wb_f * sb_img) / den
            cross = (1 - tau) * ia + tau * ib
            acc += wt * (rel_c * interp + (1 - rel_c) * cross)
            fallback += float(np.mean(rel < 0.5))
        # Store only the difference from what the plain sum already says about this gap.
        corr = acc - gap_time * 0.5 * (ia + ib)
        if self._correction is None:
            self._correction = np.zeros(a.image.shape, np.float32)
        self._correction[y0:y1, x0:x1] += corr
        info["max_motion_px"] = round(max(info.get("max_motion_px", 0.0), max_motion), 3)
        info["S"] = max(info.get("S", 0), s)
        return {"box_yx": [int(y0), int(x0), int(y1), int(x1)], "S": s, "max_motion_px": round(max_motion, 3),
                "fallback_fraction": round(fallback / len(taus), 4)}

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

    def finish(self, plain) -> tuple[np.ndarray, dict[str, Any]]:
        t0 = time.perf_counter()
        if self._thread is not None:
            self._q.put(None)
            self._thread.join()
        wait_s = time.perf_counter() - t0
        stats: dict[str, Any] = {"mode": "auto", "gaps": self.gaps, "worker_s": round(self.work_s, 4)}
        if self._error is not None:
            stats.update(applied=False, error=f"{type(self._error).__name__}: {self._error}",
                         why="blur fill failed; the plain aligned sum was written")
            return plain.image, stats
        if self._correction is None or len(self.times) < 2:
            stats.update(applied=False, why="nothing moved more than the background threshold" if len(self.times) > 1
                         else "fewer than two frames", time_s=round(time.perf_counter() - t0, 4))
            return plain.image, stats
        n = len(self.times)
        t_first, e_first = self.times[0]
        t_last, e_last = self.times[-1]
        span = (t_last + e_last / 2) - (t_first - e_first / 2)
        gain = plain.image.dtype.type(1.0)
        # Time weights differ from the plain mean's equal weights only at the two ends
        # (each end frame owns half a gap less); correct for that where things move.
        dt_mean = (t_last - t_first) / (n - 1)
        e_mean = float(np.mean([x[1] for x in self.times]))
        r_end = (e_mean + (dt_mean - e_mean) / 2) / span - 1.0 / n
        r_mid = dt_mean / span - 1.0 / n
        unit = self._first.unit
        full_cov = plain.count >= n
        h, w = plain.image.shape[:2]
        alpha = cv2.resize(cv2.GaussianBlur(self._mask_small, (0, 0), 1.0), (w, h), interpolation=cv2.INTER_LINEAR)
        alpha *= full_cov
        ys, xs = np.nonzero(alpha > 1e-3)
        out = plain.image.copy()
        if ys.size:
            y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
            sl = (slice(y0, y1), slice(x0, x1))
            p = plain.image[sl]
            ends = (self._first.image[sl].astype(np.float32) + self._last.image[sl].astype(np.float32)) / unit
            scale = plain_scale(plain)
            fill = p + scale * (self._correction[sl] / span + (r_end - r_mid) * (ends - 2 * p / scale))
            a = alpha[sl][..., None] if p.ndim == 3 else alpha[sl]
            out[sl] = p + a * (fill - p)
        stats.update(applied=True, span_s=round(span, 6), moving_fraction=round(float(np.mean(alpha > 0.5)), 5),
                     max_motion_px=max((g.get("max_motion_px", 0.0) for g in self.gaps), default=0.0),
                     S_max=max((g.get("S", 0) for g in self.gaps), default=0),
                     wait_for_worker_s=round(wait_s, 4), time_s=round(time.perf_counter() - t0, 4))
        return (out * gain).astype(np.float32), stats


def plain_scale(plain) -> float:
    """Output gain relative to a plain mean in full-scale units (the stacker's ``gain``)."""
    return float(getattr(plain, "gain", 1.0))
