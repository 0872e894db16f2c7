"""How long each exposure was, when nobody wrote it down: estimated from the burst itself.

A thing moving v px per frame period is smeared by the exposure over v x exposure / period
px, so the exposure's share of the period (the duty cycle) is the blur length of a moving
outline over the thing's displacement between frames. From up to two triples of consecutive
frames A, B, C (and the frames beside them):

- what moves: dense flow on the stacker's small grey copies, less the camera's own motion
  (an affine map fitted to the flow where nothing moves; rotation included);
- how each moving blob moves: found again in A and in C by template matching on its own
  pixels, on the small copies and then at full resolution (flow inside a flat-textured thing
  is unreliable); the central difference gives its image motion at B's time;
- the blur: at points of the blob's outline that cross its own motion (leading and trailing
  edges), along the motion, B minus C where the thing went equals (1 - alpha) times the
  background's own difference, where alpha, the thing's share in B, is a ramp as long as the
  blur (see ``_measure``): the thing's texture cancels, the background's drives a least-squares
  fit of the ramp's length; fits that explain little (texture, rotation, non-rigid motion)
  are dropped.

The median over the outlines is the estimate; its confidence says how sure that is to be
within 0.1, from the outlines' spread and number. No moving content, nothing to estimate (and
the blur fill has nothing to fill either).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .align import small_grey
from .color import decode_lut
from .flow import dis_flow
from .frames import Frame


MIN_MATCH = 0.5


class TimingConfig(BaseModel):
    """Tuning of the duty-cycle estimate."""

    model_config = ConfigDict(extra="forbid")

    short_side_px: int = Field(270, ge=64, description="motion is found on grey copies this size")
    spacing_px: int = Field(48, ge=8, le=512, description="measured outline points are at least this far apart "
                            "(full-resolution px)")
    max_outlines: int = Field(10, ge=1, le=64, description="outline points measured per frame triple")
    min_edge_alignment: float = Field(0.8, ge=0.5, le=1.0, description="outline points measured are where the "
                                      "outline's normal is within acos(this) of the motion (0.8: 37 degrees). "
                                      "Along the motion a blurred edge's ramp is the blur's length at any angle; "
                                      "measured on 8 bursts: 0.9 left the first triple too few points (a second "
                                      "one then doubles the cost), 0.7-0.8 the same errors")
    min_motion_px: float = Field(6.0, gt=0, description="a thing must move at least this far per frame period "
                                 "(full-resolution px): below, a short exposure's blur is too short to measure")
    max_motion_px: float = Field(60.0, gt=0, description="... and at most this far (tracking range)")
    moving_px: float = Field(1.5, gt=0, description="flow beyond the camera's own by this much (small-copy px "
                             "per period) is moving content")
    max_triples: int = Field(3, ge=1, le=16, description="at most this many frame triples (the middle ones first; "
                             "each costs ~25 ms at 1080p) ...")
    enough_confidence: float = Field(0.6, ge=0, le=1, description="... stopping once the estimate is this sure")
    min_fit: float = Field(0.9, ge=0, le=1, description="share of an outline's signal the blurred-step fit "
                           "must explain (less: texture, rotation, non-rigid motion)")
    min_confidence: float = Field(0.3, ge=0, le=1, description="below this an estimate is not used")


@dataclass
class TimingEstimate:
    """The exposure's share of the frame period as measured from the burst (None: not measurable)."""

    duty: float | None
    confidence: float
    outlines: int  # outline points measured
    why: str | None = None  # when duty is None, or the confidence is low
    spread: float | None = None  # median absolute deviation of the outlines' duties
    time_ms: float = 0.0
    source: str = "estimated from motion blur against displacement between frames"
    per_outline: list[dict[str, float]] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)  # outline points and blobs given up on, by reason

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["per_outline"] = d["per_outline"][:16]
        return d


def _grey_linear(pixels: np.ndarray, frame: Frame) -> np.ndarray:
    """A full-resolution crop to grey, linear light, float32 (1.0 = full scale)."""
    fmt = frame.pixel_format
    if pixels.dtype == np.float32:
        g = pixels if pixels.ndim == 2 else cv2.cvtColor(pixels, cv2.COLOR_RGB2GRAY)
        return np.ascontiguousarray(g, np.float32)
    lut = decode_lut(min(fmt.bit_depth, 16), frame.encoding)
    # OpenCV's lookup for 8-bit codes: the same table, several times faster than numpy's indexing.
    lin = cv2.LUT(pixels, lut) if pixels.dtype == np.uint8 else np.take(lut, pixels)
    return lin if lin.ndim == 2 else cv2.cvtColor(lin, cv2.COLOR_RGB2GRAY)


def _u8(g: np.ndarray, scale: float) -> np.ndarray:
    return np.clip(g * scale, 0, 255).astype(np.uint8)


def estimate_duty(frames: Sequence[Frame], config: TimingConfig | None = None) -> TimingEstimate:
    """Estimate the exposure's share of the frame period from consecutive frames of a burst.

    Parameters
    ----------
    frames : sequence of Frame
        At least three consecutive frames, evenly spaced (the period is whatever separates them).
    config : TimingConfig, optional

    Returns
    -------
    TimingEstimate
        ``duty`` None when there is no moving content to measure (or too little).
    """
    cfg = config or TimingConfig()
    t0 = time.perf_counter()
    if len(frames) < 3:
        return TimingEstimate(None, 0.0, 0, why="fewer than three frames")
    pix = [f.pixels for f in frames]
    if frames[0].pixel_format.layout.is_bayer:
        return TimingEstimate(None, 0.0, 0, why="Bayer frames: give the exposure (--exposure-s)")
    h, w = pix[0].shape[:2]
    factor = max(1, int(round(min(h, w) / cfg.short_side_px)))
    mid = len(frames) // 2
    triples = sorted(range(1, len(frames) - 1), key=lambda j: abs(j - mid))[:cfg.max_triples]
    smalls: dict[int, np.ndarray] = {}
    small_u8 = _LazySmall(pix, factor, smalls)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
    dis_fast = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
    duties: list[float] = []
    per_outline: list[dict[str, float]] = []
    saw_motion = False
    rejected: dict[str, int] = {}

    def reject(why: str) -> None:
        rejected[why] = rejected.get(why, 0) + 1
    for k in triples:
        fb = small_u8[k]
        # Moving: where the flow, less the camera's (its affine part), says so; differences alone
        # would miss a thing's inside wherever it overlaps itself from frame to frame.
        fwd = dis_flow(dis, fb, small_u8[k + 1])  # B -> C, at B's pixels (small-copy px)
        back = dis_flow(dis, fb, small_u8[k - 1])  # B -> A
        # Per period, less the camera's motion (the two affine fits' difference: one field to evaluate).
        rel = fwd - back
        cf, cb = _affine_coef(fwd, None), _affine_coef(back, None)
        if cf is not None and cb is not None:  # None: too few pixels to fit (a tiny frame)
            rel -= _affine_field(fwd.shape, cf - cb)
        rel *= 0.5
        moving = (np.hypot(rel[..., 0], rel[..., 1]) > cfg.moving_px).astype(np.uint8)
        moving = cv2.morphologyEx(moving, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        if moving.mean() < 0.002:
            continue
        # The camera's own motion B -> A and B -> C: an affine map fitted to the flow where nothing
        # moves (rotation included: the background's displacement anywhere).
        flows = {k - 1: back, k + 1: fwd}
        for j in (k - 2, k + 2):  # two periods away, where a thing has cleared its own outline
            if j in small_u8:  # only the camera's motion is wanted from these: the fastest flow will do
                flows[j] = dis_flow(dis_fast, fb, small_u8[j])
        to_bg = {j: _camera_map(flow, moving, factor) for j, flow in flows.items()}
        if to_bg[k - 1] is None or to_bg[k + 1] is None:
            reject("camera motion not found")
            continue
        to_bg = {j: m for j, m in to_bg.items() if m is not None}
        saw_motion = True
        # Each moving blob is found again in A and C (template matching on the small copies, then
        # at full resolution, on the blob's own pixels), which gives its motion per period.
        n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(moving, connectivity=8)
        soft = cv2.GaussianBlur(moving.astype(np.float32), (0, 0), 1.5)
        gx = cv2.Sobel(soft, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(soft, cv2.CV_32F, 0, 1, ksize=3)
        gm = np.hypot(gx, gy)
        reach = int(math.ceil(cfg.max_motion_px / factor)) + 2
        # Outline points, as arrays per blob: strength, x, y, leading edge, and which blob (its motion).
        cands: list[tuple[np.ndarray, ...]] = []
        blobs: list[tuple] = []
        for i in range(1, n_lab):
            x, y, bw, bh, area = stats[i]
            if area < 64:
                continue
            sub = (labels[y:y + bh, x:x + bw] == i)
            core = cv2.erode(sub.astype(np.uint8), np.ones((3, 3), np.uint8))
            if core.sum() < 32:
                continue
            va = _find(fb[y:y + bh, x:x + bw], small_u8[k - 1], x, y, reach, core)
            vc = _find(fb[y:y + bh, x:x + bw], small_u8[k + 1], x, y, reach, core)
            if va is None or vc is None:
                reject("blob not found again")
                continue
            # To the full-resolution pixel, on the blob's own pixels there.
            va = _refine(pix, frames, k, k - 1, x, y, bw, bh, core, np.asarray(va) * factor, factor)
            vc = _refine(pix, frames, k, k + 1, x, y, bw, bh, core, np.asarray(vc) * factor, factor)
            if va is None or vc is None:
                reject("blob not found again")
                continue
            va, vc = va / factor, vc / factor
            vx, vy = 0.5 * (vc[0] - va[0]), 0.5 * (vc[1] - va[1])  # small px per period
            vv = math.hypot(vx, vy)
            if not (cfg.min_motion_px <= vv * factor <= cfg.max_motion_px):
                reject("motion out of range")
                continue
            # Its outline where it crosses its own motion (leading and trailing edges).
            ring = cv2.dilate(sub.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            ys, xs = np.nonzero(ring & (gm[y:y + bh, x:x + bw] > 0.2 * float(gm.max())))
            ys, xs = ys + y, xs + x
            dot = gx[ys, xs] * vx + gy[ys, xs] * vy
            align = np.abs(dot) / (gm[ys, xs] * vv)
            keep = align >= cfg.min_edge_alignment
            # Leading edge (the mask falls along the motion) or trailing edge (it rises).
            cands.append((gm[ys, xs][keep] * align[keep], xs[keep], ys[keep], dot[keep] < 0,
                          np.full(int(keep.sum()), len(blobs))))
            blobs.append((va, vc))
        strength, cx, cy, clead, cblob = (np.concatenate(c) for c in zip(*cands)) if cands else [np.zeros(0)] * 5
        top = np.argsort(-strength, kind="stable")[:400]  # strongest first; ties keep their order
        taken: list[tuple[float, float]] = []
        spacing = max(2, cfg.spacing_px // factor)
        for x, y, lead, b in zip(cx[top].tolist(), cy[top].tolist(), clead[top].tolist(), cblob[top].tolist()):
            va, vc = blobs[b]
            if len(taken) >= cfg.max_outlines:
                break
            if any(abs(x - tx) < spacing and abs(y - ty) < spacing for tx, ty in taken):
                continue
            taken.append((x, y))
            xf, yf = x * factor + (factor - 1) / 2, y * factor + (factor - 1) / 2
            cams = {j: (mj @ [xf, yf, 1.0])[:2] - (xf, yf) for j, mj in to_bg.items()}
            m = _measure(pix, frames, k, xf, yf, np.asarray(va) * factor, np.asarray(vc) * factor, lead,
                         cams, cfg, reject)
            if m is None:
                continue
            duties.append(m["duty"])
            per_outline.append(m)
        if duties and _confidence(np.clip(np.array(duties), 0.0, 1.0))[0] >= cfg.enough_confidence:
            break
    ms = (time.perf_counter() - t0) * 1e3
    if not duties:
        why = ("nothing moves: no blur to measure (and no gap to fill)" if not saw_motion else
               "moving content, but no outline could be measured (too slow, rotating, non-rigid, or at the edge)")
        return TimingEstimate(None, 0.0, 0, why=why, time_ms=round(ms, 2), per_outline=per_outline, rejected=rejected)
    arr = np.clip(np.array(duties), 0.0, 1.0)
    conf, duty, mad = _confidence(arr)
    est = TimingEstimate(round(duty, 4), round(conf, 3), len(arr), spread=round(mad, 4), time_ms=round(ms, 2),
                         per_outline=per_outline, rejected=rejected)
    if conf < cfg.min_confidence:
        est.why = f"low confidence ({conf:.2f} < {cfg.min_confidence}): {len(arr)} outline(s), spread {mad:.3f}"
    return est


def _confidence(duties: np.ndarray) -> tuple[float, float, float]:
    """(confidence, median, median absolute deviation) of the outlines' duties. Confidence: that
    the median is within 0.1 of the truth, from its standard error (1.25 x the robust sigma over
    sqrt(n)), and that there were enough outlines (6) to trust their spread."""
    duty = float(np.median(duties))
    mad = float(np.median(np.abs(duties - duty)))
    se = 1.25 * 1.4826 * max(mad, 0.01) / math.sqrt(len(duties))
    return max(0.0, 1.0 - se / 0.1) * min(1.0, len(duties) / 6), duty, mad


class _LazySmall(dict):
    """Small grey 8-bit copies, made when first asked for (a later triple may never be needed)."""

    def __init__(self, pix, factor: int, smalls: dict[int, np.ndarray]):
        super().__init__()
        self.pix, self.factor, self.smalls, self.scale = pix, factor, smalls, None

    def __contains__(self, j) -> bool:
        return 0 <= j < len(self.pix)

    def __missing__(self, j: int) -> np.ndarray:
        g = small_grey(self.pix[j], self.factor)
        if self.scale is None:
            self.scale = 255.0 / max(float(np.percentile(g[::2, ::2], 99.5)), 1e-6)
        self.smalls[j] = g
        self[j] = out = _u8(g, self.scale)
        return out


def _affine_coef(flow: np.ndarray, moving: np.ndarray | None) -> np.ndarray | None:
    """The affine map (3x2: x, y, 1 -> flow) that the flow shows where nothing moves: least
    squares on every 8th pixel each way, refitted once without the worst-fitting tenth (flow
    errors, movers not yet masked)."""
    hs, ws = flow.shape[:2]
    yy, xx = np.mgrid[0:hs:8, 0:ws:8]
    keep = np.ones(yy.shape, bool) if moving is None else moving[::8, ::8] == 0
    x, y = xx[keep].astype(np.float64), yy[keep].astype(np.float64)
    f = flow[::8, ::8][keep].astype(np.float64)
    if x.size < 50:
        return None
    a = np.stack([x, y, np.ones_like(x)], axis=1)
    coef, *_ = np.linalg.lstsq(a, f, rcond=None)
    res = np.hypot(*(a @ coef - f).T)
    sel = res <= np.partition(res, int(0.9 * (res.size - 1)))[int(0.9 * (res.size - 1))]
    coef, *_ = np.linalg.lstsq(a[sel], f[sel], rcond=None)
    return coef


def _affine_field(shape: tuple[int, ...], coef: np.ndarray) -> np.ndarray:
    """An affine map's flow (3x2 ``coef``: x, y, 1 -> flow) evaluated at every pixel of ``shape``."""
    hs, ws = shape[:2]
    x, y = np.arange(ws, dtype=np.float32)[None, :], np.arange(hs, dtype=np.float32)[:, None]
    c = coef.astype(np.float32)
    out = np.empty((hs, ws, 2), np.float32)  # a row and a column broadcast: no coordinate grids
    for k in (0, 1):
        out[..., k] = x * c[0, k] + y * c[1, k] + c[2, k]
    return out


def _camera_map(flow: np.ndarray, moving: np.ndarray, factor: int) -> np.ndarray | None:
    """The 3x3 full-resolution map B -> other frame of the camera's motion, from the flow (small-copy
    px, at B's pixels) where nothing moves."""
    coef = _affine_coef(flow, moving)
    if coef is None:
        return None
    m_small = np.eye(3)
    m_small[:2, :] += coef.T  # x' = x + flow(x)
    sc = np.array([[factor, 0, (factor - 1) / 2], [0, factor, (factor - 1) / 2], [0, 0, 1.0]])
    return sc @ m_small @ np.linalg.inv(sc)


def _find(tmpl: np.ndarray, img: np.ndarray, x: int, y: int, reach: int,
          mask: np.ndarray | None = None) -> tuple[float, float] | None:
    """Where the small-copy template cut at (x, y) sits in ``img`` within ``reach`` px: its
    displacement (dx, dy), to a fraction of a pixel, or None if it is not clearly there. Only
    the ``mask``ed part of the template counts (the thing, not the background around it)."""
    h, w = img.shape
    th, tw = tmpl.shape
    x0, y0 = max(0, x - reach), max(0, y - reach)
    x1, y1 = min(w, x + tw + reach), min(h, y + th + reach)
    if x1 - x0 < tw + 2 or y1 - y0 < th + 2 or float(tmpl.std()) < 1.0:
        return None
    r = cv2.matchTemplate(img[y0:y1, x0:x1], tmpl, cv2.TM_CCOEFF_NORMED, mask=mask)
    r = np.nan_to_num(r, nan=-1.0, posinf=-1.0, neginf=-1.0)
    _, best, _, (bx, by) = cv2.minMaxLoc(r)
    if best < 0.6:
        return None

    def sub(c0, cm, c1):
        den = c0 - 2 * cm + c1
        return 0.5 * (c0 - c1) / den if den < 0 else 0.0

    fx = sub(r[by, bx - 1], r[by, bx], r[by, bx + 1]) if 0 < bx < r.shape[1] - 1 else 0.0
    fy = sub(r[by - 1, bx], r[by, bx], r[by + 1, bx]) if 0 < by < r.shape[0] - 1 else 0.0
    return x0 + bx + fx - x, y0 + by + fy - y


def _refine(pix, frames, k: int, j: int, x: int, y: int, bw: int, bh: int, core: np.ndarray,
            guess: np.ndarray, factor: int, reach: int = 4, cap: int = 96) -> np.ndarray | None:
    """The blob's displacement from frame k to frame j at full resolution (to a fraction of a
    pixel), searched within ``reach`` px of ``guess``; only the blob's pixels count."""
    H, W = pix[k].shape[:2]
    x0, y0, x1, y1 = x * factor, y * factor, (x + bw) * factor, (y + bh) * factor
    if x1 - x0 > cap:  # a big blob: its middle is enough, and cheaper
        c = (x0 + x1) // 2
        x0, x1 = c - cap // 2, c + cap // 2
    if y1 - y0 > cap:
        c = (y0 + y1) // 2
        y0, y1 = c - cap // 2, c + cap // 2
    gx, gy = int(round(guess[0])), int(round(guess[1]))
    sx0, sy0, sx1, sy1 = x0 + gx - reach, y0 + gy - reach, x1 + gx + reach, y1 + gy + reach
    if min(x0, y0, sx0, sy0) < 0 or max(x1, sx1) > W or max(y1, sy1) > H:
        return None
    mask = cv2.resize(core, (bw * factor, bh * factor), interpolation=cv2.INTER_NEAREST)
    mask = mask[y0 - y * factor:y1 - y * factor, x0 - x * factor:x1 - x * factor]
    if mask.sum() < 64:
        return None
    tmpl = _grey_linear(pix[k][y0:y1, x0:x1], frames[k])
    area = _grey_linear(pix[j][sy0:sy1, sx0:sx1], frames[j])
    r = cv2.matchTemplate(area, tmpl, cv2.TM_CCOEFF_NORMED, mask=mask.astype(np.float32))
    r = np.nan_to_num(r, nan=-1.0, posinf=-1.0, neginf=-1.0)
    _, best, _, (bx, by) = cv2.minMaxLoc(r)
    if best < MIN_MATCH or not (0 < bx < r.shape[1] - 1 and 0 < by < r.shape[0] - 1):
        return None

    def sub(c0, cm, c1):
        den = c0 - 2 * cm + c1
        return 0.5 * (c0 - c1) / den if den < 0 else 0.0

    fx = sub(r[by, bx - 1], r[by, bx], r[by, bx + 1])
    fy = sub(r[by - 1, bx], r[by, bx], r[by + 1, bx])
    return np.array([gx - reach + bx + fx, gy - reach + by + fy])


def _measure(pix, frames, k: int, xb: float, yb: float, to_a: np.ndarray, to_c: np.ndarray, lead: bool,
             cams: dict[int, np.ndarray], cfg: TimingConfig, reject) -> dict[str, float] | None:
    """Blur length and motion at one outline point (xb, yb) of frame k (full-resolution px).

    ``to_a``, ``to_c``: where the thing moved from B (frame k) to A (k-1) and to C (k+1);
    ``cams[j]``: where the background moved from B to frame j. Along the motion, at a leading
    edge, with alpha the share of the thing in B (a ramp b long: the blurred outline) and bg
    the background, at each point x:
        B(x) - C(x + to_c) = (1 - alpha(x)) * (bg(x) - bg(x + to_c - cams[k+1]))
    C where the thing went has the thing's own texture, which cancels; bg comes from a frame
    behind the thing (k-2 when there is one, else A), where the camera put it, so the
    background's texture drives the fit. A trailing edge is the same with the frames' roles
    mirrored and the rows reversed. The shifts are each frame's own: the hand's shake varies the
    speed from period to period, and a common one leaves residue as large as the blur's signal."""
    v_img = 0.5 * (to_c - to_a)  # the thing's image motion per period at B's time: what blurs it
    v = float(np.hypot(*v_img))
    if not (cfg.min_motion_px <= v <= cfg.max_motion_px):
        reject("motion out of range")
        return None
    ux, uy = v_img / v
    bmax = 1.05 * v + 2  # a blur longer than the motion per period would be an exposure past the period
    length = int(2 * (2.0 * bmax + 40))  # the outline is only known to ~10 px (flow on small copies)
    rows = 24
    side = -1 if lead else 1  # the background is behind a leading edge's thing in earlier frames
    fo, to_o = (k + 1, to_c) if lead else (k - 1, to_a)
    fb = k + 2 * side if k + 2 * side in cams else k + side
    gap = abs(fb - k)
    rel = to_o - cams[fo]  # the thing's motion over the background
    cam_b = cams[fb]
    pb = _along(pix[k], frames[k], xb, yb, ux, uy, length, rows)
    po = _along(pix[fo], frames[fo], xb + to_o[0], yb + to_o[1], ux, uy, length, rows)
    g0 = _along(pix[fb], frames[fb], xb + cam_b[0], yb + cam_b[1], ux, uy, length, rows)
    g1 = _along(pix[fb], frames[fb], xb + cam_b[0] + rel[0], yb + cam_b[1] + rel[1], ux, uy, length, rows)
    if pb is None or po is None or g0 is None or g1 is None:
        reject("edge of frame")
        return None
    y, g = pb - po, g0 - g1
    if not lead:
        y, g = y[:, ::-1], g[:, ::-1]
    step = float(abs(rel[0] * ux + rel[1] * uy))  # how far the fit's other side reaches
    # Where is the outline in each row? As a sharp step: y ~ 0 on the thing, y ~ g beyond it;
    # the cumulative sums give every position's misfit at once. Each row is then rolled so that
    # its outline is in the middle, and the blurred fit only searches near it.
    ahead = np.cumsum((y - g)[:, ::-1] ** 2, axis=1)[:, ::-1]  # sum over x >= e
    behind = np.cumsum(y ** 2, axis=1)  # sum over x <= e
    n = y.shape[1]
    margin = int(step) + 4
    cost = behind[:, :-1] + ahead[:, 1:]
    cost[:, :margin] = np.inf
    cost[:, n - margin - 1:] = np.inf
    e = np.argmin(cost, axis=1)
    half = int(step + 0.5 * bmax) + 6  # all the fit looks at
    cols = np.clip(e[:, None] + np.arange(-half, half + 1)[None, :], 0, n - 1)
    r_idx = np.arange(y.shape[0])[:, None]
    y, g = y[r_idx, cols], g[r_idx, cols]
    res = _matte_fit(y, g, step, bmax, 0.5 * bmax + 4, gap)
    if res is None or res[1] < cfg.min_fit:
        reject("no clean edge")
        return None
    b, quality = res
    return {"frame": k, "x": round(float(xb), 1), "y": round(float(yb), 1), "motion_px": round(v, 2),
            "blur_px": round(b, 2), "duty": round(b / v, 4), "fit": round(quality, 3), "leading": bool(lead)}


def _matte_fit(y: np.ndarray, g: np.ndarray, v: float, max_width: float, centre_px: float, gap: int = 1):
    """The ramp length b (and how much of y the best fit explains) for y = (1 - ramp) * g.

    Every candidate (length, position) is tried on every row at once: the residual's three
    terms are sums of the rows against the candidates' ramps, from prefix sums. Each row has
    its own position (an oblique outline crosses the rows at different places), the length is
    common. Only where the background frame shows background on both sides does the relation
    hold: beyond gap x v - b/2 behind the outline (``gap`` periods between B and that frame)."""
    n = y.shape[1]
    u = np.arange(n, dtype=np.float64) - (n - 1) / 2
    lengths = np.arange(1.0, max_width + 0.01, 1.0)
    shifts = np.arange(-centre_px, centre_px + 0.01, 1.0)
    bl, sh = np.meshgrid(lengths, shifts, indexing="ij")
    bl, sh = bl.ravel(), sh.ravel()  # every candidate (length-major, as the scores are reshaped below)
    # One window for every candidate, so that their misfits compare: from where A shows
    # background whatever the length (v - b/2 behind the outline, for the longest b) to v ahead.
    # (The window is the same for all, so the columns outside it are simply left out.)
    lo = min(-2.0, -(gap * v - 0.5 * max_width) + 2.0)
    valid = (u > lo) & (u < v)
    # The model is 1 - alpha = clip((u - sh) / bl + 0.5, 0, 1): 0 on the thing, 1 beyond, a ramp
    # from sh - bl/2 to sh + bl/2 between. Its sums against the data, sum(g y (1 - alpha))
    # and sum(g^2 (1 - alpha)^2), are a tail sum plus polynomial moments over the ramp: prefix sums
    # give every candidate's in O(1) (the same sums as the dense products, 10x cheaper).
    y = y.astype(np.float64)[:, valid]
    g = g.astype(np.float64)[:, valid]
    uv = u[valid]
    cnt = max(int(valid.sum()), 1)
    tot = (y * y).sum(axis=1)[:, None]  # rows x 1: every candidate sees the same window
    r_lo, r_hi = sh - 0.5 * bl, sh + 0.5 * bl
    i_lo = np.searchsorted(uv, r_lo, side="right")  # first column inside the ramp (u > r_lo)
    i_hi = np.searchsorted(uv, r_hi, side="left")  # first column at or past its end (u >= r_hi)

    def prefix(a):
        return np.concatenate([np.zeros((a.shape[0], 1)), np.cumsum(a, axis=1)], axis=1)

    gy, gg = g * y, g * g
    p0, p1 = prefix(gy), prefix(gy * uv)
    q0, q1, q2 = prefix(gg), prefix(gg * uv), prefix(gg * uv * uv)

    def over_ramp(p):
        return p[:, i_hi] - p[:, i_lo]

    fit = (p0[:, -1:] - p0[:, i_hi]) + (over_ramp(p1) - r_lo * over_ramp(p0)) / bl  # -1: the whole row
    sig = (q0[:, -1:] - q0[:, i_hi]) + (over_ramp(q2) - 2 * r_lo * over_ramp(q1)
                                         + r_lo * r_lo * over_ramp(q0)) / (bl * bl)
    ss = tot - 2.0 * fit + sig  # rows x K; sig: the model's own energy (a flat background says nothing)
    mean_ss = ss / cnt
    nl, ns = lengths.size, shifts.size
    per_len = mean_ss.reshape(-1, nl, ns)
    pos = np.argmin(per_len, axis=2)  # each row's best position for each length
    r_idx = np.arange(y.shape[0])[:, None]
    l_idx = np.arange(nl)[None, :]
    best_ss = per_len[r_idx, l_idx, pos]
    sig_at = sig.reshape(-1, nl, ns)[r_idx, l_idx, pos]
    tot_at = np.broadcast_to(tot / cnt, best_ss.shape)
    rows_ok = sig_at.mean(axis=1) > 1e-12
    if rows_ok.sum() < 3:
        return None
    score = best_ss[rows_ok].sum(axis=0)
    li = int(np.argmin(score))
    explained = 1.0 - float(score[li]) / max(float(tot_at[rows_ok, li].sum()), 1e-20)
    b = float(lengths[li])
    if b / 2 > -lo + 1:
        # The ramp runs back past where the background frame still shows background: only its
        # front half was seen, and a half ramp fits shorter ones as well (measured: 0.9 read
        # as 0.6). A background frame two periods away (gap 2) sees the whole of it.
        return None
    if 0 < li < nl - 1:  # between the 1 px steps: a parabola through the three best
        a, c0, c = score[li - 1], score[li], score[li + 1]
        den = a - 2 * c0 + c
        if den > 0:
            b += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
    return b, explained


def _along(pixels: np.ndarray, frame: Frame, x: float, y: float, ux: float, uy: float, length: int,
           width: int) -> np.ndarray | None:
    """A ``width`` x ``length`` patch of a frame centred on (x, y), resampled so that the motion
    (ux, uy) runs along its rows."""
    h, w = pixels.shape[:2]
    r = int(math.ceil(math.hypot(length, width) / 2)) + 2
    x0, y0 = int(x) - r, int(y) - r
    if x0 < 0 or y0 < 0 or x0 + 2 * r > w or y0 + 2 * r > h:
        return None
    g = _grey_linear(pixels[y0:y0 + 2 * r, x0:x0 + 2 * r], frame)
    cx, cy = x - x0, y - y0
    # Output column u, row v -> input: centre + (u - length/2) * motion + (v - width/2) * normal.
    m = np.array([[ux, -uy, cx - ux * length / 2 + uy * width / 2],
                  [uy, ux, cy - uy * length / 2 - ux * width / 2]], np.float64)
    return cv2.warpAffine(g, m, (length, width), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)
