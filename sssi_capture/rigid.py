"""Large regions that move as one, for the blur fill: the background of a subject-tracked pan.

Once the frames are registered to a subject, the whole background moves between frames, nearly
rigidly (the pan, the shake's roll). The general renderer (``AutoBlurFill._render_region``)
works pixel by pixel: a motion field splatted per in-between, and full-resolution coordinate
maps, which over the whole frame costs ~15x a background-aligned burst's gap (measured, 1080p
pan). Where one affine map explains the region's trusted moving flow, each in-between is
instead two whole-region affine warps, A back along the motion and B on along it.

A point p of A is at W(tau) p = ((1 - tau) I + tau M) p at fraction tau of the gap (M: A -> B),
so the in-between at q reads A at W(tau)^-1 q and B at M W(tau)^-1 q: straight lines, as the
general renderer draws them. As there, each read counts by whether the pixel it lands on
follows the motion (visibility: where A shows the subject in front of the background, B is
read; the reverse on the other side), and where neither does (the subject itself, other
movers) the in-between is the plain cross-fade. A region that turns by more than
``max_turn_deg`` a gap is left to the arcs of ``trajectory.py``.

Coordinates are flow-scale region pixels unless a name says ``_full``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class RigidMotion:
    """One affine map A -> B for a region, and which pixels of A and of B follow it."""

    matrix: np.ndarray  # 3x3, flow scale, A -> B
    matrix_full: np.ndarray  # 3x3, full-resolution image px, A -> B
    member_a: np.ndarray  # (hs, ws) float32 in [0, 1]: A's pixel follows the map (soft)
    member_b: np.ndarray  # (hs, ws) float32: B's pixel came by it
    inlier_share: float  # of the trusted moving flow vectors fitted
    turn_deg: float


def _members(flow: np.ndarray, trust: np.ndarray, m: np.ndarray, tol_px: float) -> np.ndarray:
    hs, ws = flow.shape[:2]
    x, y = np.arange(ws, dtype=np.float32)[None, :], np.arange(hs, dtype=np.float32)[:, None]
    # the flow less the map's own displacement (m - I) p, by broadcasting: no grid of points
    dx = flow[..., 0] - ((np.float32(m[0, 0] - 1) * x + np.float32(m[0, 2])) + np.float32(m[0, 1]) * y)
    dy = flow[..., 1] - ((np.float32(m[1, 0]) * x + np.float32(m[1, 2])) + np.float32(m[1, 1] - 1) * y)
    hard = ((dx * dx + dy * dy < tol_px * tol_px) & (trust > 0.5)).astype(np.float32)
    return cv2.GaussianBlur(hard, (0, 0), 1.0)  # a soft seam to the cross-fade


def fit_rigid(fa: np.ndarray, fb: np.ndarray, trust_a: np.ndarray, trust_b: np.ndarray,
              box: tuple[int, int, int, int], still_px: float, tol_px: float, min_share: float,
              max_turn_deg: float, max_points: int = 4000, seed: int = 0) -> RigidMotion | None:
    """An affine map fitted (RANSAC) to a region's trusted moving flow A -> B, or None unless it
    explains at least ``min_share`` of those vectors within ``tol_px`` and turns less than
    ``max_turn_deg``.

    Parameters
    ----------
    fa, fb : (hs, ws, 2) float32 flows A -> B and B -> A of the region, at flow scale.
    trust_a, trust_b : (hs, ws) forward-backward consistency in [0, 1].
    box : (y0, y1, x0, x1) the region in full-resolution image px (the flow is its resized copy).
    still_px, tol_px : flow-scale px; motion below ``still_px`` is not fitted.
    """
    hs, ws = fa.shape[:2]
    step = max(1, int(math.sqrt(hs * ws / (4 * max_points))))  # a grid of candidates, then a sample
    sub, tsub = fa[::step, ::step], trust_a[::step, ::step]
    yy, xx = np.mgrid[0:hs:step, 0:ws:step].astype(np.float32)
    sel = (sub[..., 0] * sub[..., 0] + sub[..., 1] * sub[..., 1] >= still_px * still_px) & (tsub > 0.5)
    n = int(np.count_nonzero(sel))
    if n < 30 or n < 0.25 * sel.size:  # a rigid region is mostly moving, trusted flow
        return None
    src = np.stack([xx[sel], yy[sel]], axis=1)
    dst = src + sub[sel]
    if n > max_points:
        keep = np.random.default_rng(seed).choice(n, max_points, replace=False)
        src, dst = src[keep], dst[keep]
    m, inl = cv2.estimateAffine2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=tol_px, maxIters=500,
                                  confidence=0.99)
    if m is None or inl is None:
        return None
    share = float(inl.mean())
    turn = math.degrees(math.atan2(m[1, 0] - m[0, 1], m[0, 0] + m[1, 1]))
    if share < min_share or abs(turn) >= max_turn_deg:
        return None
    m3 = np.vstack([m, [0, 0, 1]])
    member_a = _members(fa, trust_a, m3, tol_px)
    member_b = _members(fb, trust_b, np.linalg.inv(m3), tol_px)
    # Flow scale -> image px: the region of w x h px was resized to ws x hs.
    y0, y1, x0, x1 = box
    sx, sy = (x1 - x0) / ws, (y1 - y0) / hs
    t = np.array([[sx, 0, x0 + 0.5 * sx - 0.5], [0, sy, y0 + 0.5 * sy - 0.5], [0, 0, 1]])
    return RigidMotion(m3, t @ m3 @ np.linalg.inv(t), member_a, member_b, share, turn)


def _sweep_kernel(d: np.ndarray, margin: int) -> np.ndarray:
    """A dilation kernel: the segment from 0 to -``d`` (flow px, OpenCV's dilate takes the max over
    q + offset), thickened by ``margin`` on every side."""
    r = int(math.ceil(max(abs(d[0]), abs(d[1])))) + margin
    k = np.zeros((2 * r + 1, 2 * r + 1), np.uint8)
    cv2.line(k, (r, r), (int(round(r - d[0])), int(round(r - d[1]))), 1, thickness=2 * margin + 1)
    return k


def deviation_boxes(motion: RigidMotion, cell: int = 32) -> list[tuple[int, int, int, int]]:
    """Disjoint flow-scale boxes (x0, y0, x1, y1) outside which every in-between's reads follow
    the motion (both members 1): the pixels of A or B that do not, swept along the path the motion
    carries them within the gap (an in-between at tau reads A's pixel p at p + tau d, B's p' at
    p' - (1 - tau) d, d the map's displacement) and grown by how far d strays over the region
    plus the reads' bilinear reach; covered by runs of ``cell``-px cells along each row of cells
    (a bounding box would join the edge the pan uncovers with everything else). Sweeping along
    the motion, not a square of its length, keeps a compact subject's boxes to its trail."""
    hs, ws = motion.member_a.shape
    m = motion.matrix
    centre = np.array([(ws - 1) / 2, (hs - 1) / 2, 1.0])
    d = (m @ centre - centre)[:2]
    corners = np.array([[0, 0, 1], [ws - 1, 0, 1], [0, hs - 1, 1], [ws - 1, hs - 1, 1]], float).T
    stray = float(np.abs((m @ corners - corners)[:2] - d[:, None]).max())
    # the reads' bilinear reach (1 px); the members' seam is already in ``off`` (below 1 there)
    margin = int(math.ceil(stray)) + 1
    off = np.zeros((hs, ws), np.uint8)
    for member, sweep in ((motion.member_a, d), (motion.member_b, -d)):
        out = cv2.compare(member, 1.0 - 1e-6, cv2.CMP_LT)
        cv2.bitwise_or(off, cv2.dilate(out, _sweep_kernel(sweep, margin)), dst=off)
    ny, nx = -(-hs // cell), -(-ws // cell)
    padded = np.zeros((ny * cell, nx * cell), np.uint8)
    padded[:hs, :ws] = off
    cells = padded.reshape(ny, cell, nx, cell).max(axis=(1, 3)) > 0
    boxes: list[list[int]] = []  # [x0, y0, x1, y1] in cells
    open_runs: dict[tuple[int, int], list[int]] = {}  # the previous row's runs, by (start, end)
    for cy in range(ny):
        row = np.concatenate([[False], cells[cy], [False]])
        edges = np.flatnonzero(row[1:] != row[:-1])  # run starts and ends, alternately
        runs = {}
        for c0, c1 in zip(edges[::2].tolist(), edges[1::2].tolist()):
            b = open_runs.get((c0, c1))
            if b is not None:  # the same run as the row above: that box grows down
                b[3] = cy + 1
            else:
                b = [c0, cy, c1, cy + 1]
                boxes.append(b)
            runs[(c0, c1)] = b
        open_runs = runs
    return [(x0 * cell, y0 * cell, min(ws, x1 * cell), min(hs, y1 * cell)) for x0, y0, x1, y1 in boxes]


def read_maps(matrix: np.ndarray, tau: float, x0: float, y0: float) -> tuple[np.ndarray, np.ndarray]:
    """The 2x3 maps (for ``WARP_INVERSE_MAP``) from an in-between's pixels, counted from (x0, y0),
    to where they are read in A (W(tau)^-1 q) and in B (M W(tau)^-1 q); ``matrix`` M at the scale
    of those pixels (flow scale for the weights, ``matrix_full`` for the reads)."""
    back = np.linalg.inv((1 - tau) * np.eye(3) + tau * matrix) @ np.array([[1.0, 0, x0], [0, 1, y0], [0, 0, 1]])
    return back[:2], (matrix @ back)[:2]


def largest_displacement(motion: RigidMotion, hs: int, ws: int) -> float:
    """How far the map moves the region's corners, flow-scale px: the motion of a gap (the flow's
    own largest vector is an outlier's as often as not)."""
    corners = np.array([[0, 0, 1], [ws, 0, 1], [0, hs, 1], [ws, hs, 1]], float).T
    d = (motion.matrix @ corners - corners)[:2]
    return float(np.sqrt((d * d).sum(axis=0)).max())


def inbetween_weights(motion: RigidMotion, tau: float, weight: float,
                      box: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inside the flow-scale ``box`` (x0, y0, x1, y1), for the in-between at ``tau`` weighing
    ``weight``: the weights of A's and B's reads, (h, w) each, and the share ``rel`` of the
    in-between that the reads make (the plain cross-fade makes the rest). Where both frames'
    pixels follow the motion the weights are the plain shares ``weight`` x (1 - tau, tau)."""
    x0, y0, x1, y1 = box
    to_a, to_b = read_maps(motion.matrix, tau, x0, y0)
    flags, size = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, (x1 - x0, y1 - y0)
    oa = cv2.warpAffine(motion.member_a, to_a, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
    ob = cv2.warpAffine(motion.member_b, to_b, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
    rel = np.minimum(np.maximum(oa, ob), np.float32(1.0))  # members are in [0, 1]
    oa *= np.float32(1 - tau)  # in place: the reads' visibility-weighted shares
    ob *= np.float32(tau)
    k = rel * np.float32(weight)
    k /= oa + ob + np.float32(1e-6)
    return oa * k, ob * k, rel


def warp_read(img: np.ndarray, to: np.ndarray, core: tuple[int, int, int, int],
              out: np.ndarray | None = None) -> np.ndarray:
    """``img`` read through the map ``to`` (from ``read_maps``) over the tile ``core``, in its stored
    form, straight from the whole image (the motion reads from outside the tile), edges replicated
    as the general renderer does; into ``out`` when given (a buffer used again: a new 1080p RGB
    read's first touch of its pages costs as much as the warp itself, measured)."""
    y0, y1, x0, x1 = core
    return cv2.warpAffine(img, to, (x1 - x0, y1 - y0), dst=out, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def deviation_patches(dboxes: list, box, flow_shape: tuple[int, int], rows: tuple[int, int]) -> list[tuple]:
    """Disjoint full-resolution rectangles (r0, r1, c0, c1), within ``rows`` of the region ``box``
    (y0, y1, x0, x1), outside which the region's weight fields, upsampled bilinearly, hold their
    plain share: each flow-scale box of ``dboxes`` grown by the one flow pixel that bilinear reaches.
    Where grown boxes overlap, their union is cut into strips of rows (a joined bounding box could
    be most of the frame), so that no pixel is counted twice."""
    y0, y1, x0, x1 = box
    hs, ws = flow_shape
    sy, sx = (y1 - y0) / hs, (x1 - x0) / ws  # a full-res pixel reads the flow pixels within one of it
    grown = []
    for bx0, by0, bx1, by1 in dboxes:
        r0 = max(rows[0], y0 + math.floor((by0 - 1) * sy))
        r1 = min(rows[1], y0 + math.ceil((by1 + 1) * sy))
        if r0 < r1:
            grown.append((r0, r1, max(x0, x0 + math.floor((bx0 - 1) * sx)), min(x1, x0 + math.ceil((bx1 + 1) * sx))))
    edges = sorted({g[0] for g in grown} | {g[1] for g in grown})
    out: list[list[int]] = []
    open_spans: dict[tuple[int, int], list[int]] = {}  # the strip above's rectangles, by columns
    for a, b in zip(edges[:-1], edges[1:]):
        spans: list[list[int]] = []
        for c0, c1 in sorted((g[2], g[3]) for g in grown if g[0] <= a and b <= g[1]):
            if spans and c0 <= spans[-1][1]:
                spans[-1][1] = max(spans[-1][1], c1)
            else:
                spans.append([c0, c1])
        now = {}
        for c0, c1 in spans:
            r = open_spans.get((c0, c1))
            if r is not None and r[1] == a:  # the same columns as the strip above: it grows down
                r[1] = b
            else:
                r = [a, b, c0, c1]
                out.append(r)
            now[(c0, c1)] = r
        open_spans = now
    return [tuple(r) for r in out]


def bilinear_taps(lo: int, hi: int, origin: int, n_full: int, n_flow: int):
    """For full-resolution pixels lo..hi-1 along one axis of a region starting at ``origin`` and
    ``n_full`` px long, resized to ``n_flow`` px: the flow pixels before and after each, and the
    weight of the one after (float32). Pixel centres: flow px u is full px origin + (u + 0.5) *
    n_full / n_flow - 0.5; the edges are held."""
    pos = np.clip((np.arange(lo, hi) - origin + 0.5) * (n_flow / n_full) - 0.5, 0, n_flow - 1)
    i0 = pos.astype(np.intp)
    return i0, np.minimum(i0 + 1, n_flow - 1), (pos - i0).astype(np.float32)


PATCH_COLUMNS = 256  # pixel columns per product in field_patch: its cost grows with their square


@dataclass
class PatchTaps:
    """Where a rectangle's full-resolution pixels read a flow-scale field (see ``field_patch``):
    made once per rectangle and used for every in-between's fields."""

    rect: tuple[int, int, int, int]  # r0, r1, c0, c1 (full-res px)
    iy0: np.ndarray  # flow rows above and below each pixel row, and the weight of the lower one
    iy1: np.ndarray
    fy: np.ndarray
    u0: int  # the flow columns read
    u1: int
    chunks: list  # (first and end pixel column, first and end flow column read, (flow cols, px cols) weights)


def patch_taps(box, flow_shape: tuple[int, int], rect: tuple[int, int, int, int]) -> PatchTaps:
    """The bilinear taps of ``rect``'s pixels in a flow-scale field of the region ``box``, with pixel
    centres as the region-wide upsampling takes them."""
    y0, y1, x0, x1 = box
    hs, ws = flow_shape
    iy0, iy1, fy = bilinear_taps(rect[0], rect[1], y0, y1 - y0, hs)
    ix0, ix1, fx = bilinear_taps(rect[2], rect[3], x0, x1 - x0, ws)
    chunks = []
    for c0 in range(0, ix0.size, PATCH_COLUMNS):
        c1 = min(ix0.size, c0 + PATCH_COLUMNS)
        u0, u1 = int(ix0[c0]), int(ix1[c1 - 1]) + 1
        cols = np.arange(c1 - c0)
        wx = np.zeros((u1 - u0, c1 - c0), np.float32)
        wx[ix0[c0:c1] - u0, cols] = 1 - fx[c0:c1]
        wx[ix1[c0:c1] - u0, cols] += fx[c0:c1]  # at the edge both taps are one pixel
        chunks.append((c0, c1, u0, u1, wx))
    return PatchTaps(rect, iy0, iy1, fy[:, None], int(ix0[0]), int(ix1[-1]) + 1, chunks)


def field_patch(field: np.ndarray, taps: PatchTaps) -> np.ndarray:
    """The flow-scale ``field`` at the pixels of ``taps.rect``, bilinear: the rows by gathering whole
    rows, the columns by small products with their weights (a gather along the rows is several
    times slower)."""
    sub = field[:, taps.u0:taps.u1]
    top = sub[taps.iy0]
    rows = top + (sub[taps.iy1] - top) * taps.fy
    if len(taps.chunks) == 1:
        return rows @ taps.chunks[0][4]
    out = np.empty((rows.shape[0], taps.rect[3] - taps.rect[2]), np.float32)
    for c0, c1, u0, u1, wx in taps.chunks:
        np.matmul(rows[:, u0 - taps.u0:u1 - taps.u0], wx, out=out[:, c0:c1])
    return out
