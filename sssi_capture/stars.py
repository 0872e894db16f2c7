"""Stars: detection, per-frame quality and a coarse star-pattern match.

For star fields, where the gradient registration (``align.py``) cannot start: a dim field is
mostly noise at the working scale, hours of drift put the field beyond its search range, and
an alt-az mount turns it. Here:

- :func:`detect_stars`: a background map (a median of a 1/32 copy, so vignetting and
  gradients do not count), the noise from the residual's median absolute deviation, a
  PSF-sized smoothing, local maxima above ``sigma`` noise sigmas (one per blob), then each
  star's centroid, flux and FWHM (from its area above half maximum). Single hot pixels
  (FWHM < ``MIN_FWHM_PX``) are not stars. Vectorised: OpenCV filters and one gather of
  small windows.
- :func:`quality`: the frame's star count, median FWHM and background.
- :func:`match_stars`: triangles of the brightest stars, compared by their side ratios
  (invariant to shift, rotation and scale); every pair of similar triangles proposes a
  similarity map, the one that brings the most stars onto stars wins, and the map is refitted
  on all stars it pairs. No KD-tree: a few dozen stars make the brute-force distances cheap.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations

import cv2
import numpy as np

#: A detection narrower than this (FWHM, px; 1.8 is 3 pixels above half maximum) is a hot pixel, a pair
#: of them, or a cosmic ray, not a star.
MIN_FWHM_PX = 1.8
#: FWHM of the detection kernel (a Gaussian of sigma 1 px).
KERNEL_FWHM_PX = 2.0 * math.sqrt(2.0 * math.log(2.0))
#: A detection whose half-maximum area is this much longer than wide (ratio of its second moments'
#: axes, squared) is a piece of a satellite or plane trail, not a star: stars read 1.1-1.3, even a
#: badly trailed one below 4 (2:1), trail pieces 13-17 (measured: a 2 px trail across 480x360).
MAX_ELONGATION = 6.0
#: Half-width of the window that measures each star.
WINDOW_R = 6
#: A star field's median FWHM is under this (px of the image judged). The window (2 WINDOW_R + 1 px)
#: measures at most ~14.5 px, and anything wider than it reads 11.5-12.5 (measured: the outline of
#: a white disc on a 24 MP frame's working copy, 11.9, passed a limit of 12); simulated fields of
#: 20 px stars read 9.6-9.8 on a 640x480 frame's working copy, of 3-8 px 1.3-4.2.
MAX_FIELD_FWHM_PX = 10.5
#: Brightest stars taken for triangles (C(20, 3) = 1140 triangles per frame).
N_TRIANGLE_STARS = 20
#: The final fit pairs at most this many of the brightest stars of each frame (plenty for the map).
N_FIT_STARS = 300
#: Triangles whose side ratios differ by less than this are taken as similar.
TRIANGLE_TOL = 0.01
#: A pair of stars is a match when the map puts them this close (px).
MATCH_TOL_PX = 2.5
#: A star match needs this many stars paired (a random pattern pairs 3 at best) ...
MIN_MATCHED = 5
#: ... and this share of the smaller star list: in a dense field (hundreds of stars) a few pairs
#: fall within the tolerance by chance (measured: 5 of 260 after a slew).
MIN_MATCHED_SHARE = 0.1


@dataclass
class Stars:
    """Stars detected in one frame, brightest first (pixel coordinates of the frame)."""

    xy: np.ndarray  # (N, 2) centroids, x and y
    flux: np.ndarray  # (N,) sum above the background inside the window (input units)
    peak: np.ndarray  # (N,) highest pixel above the background
    fwhm_px: np.ndarray  # (N,)
    background: float  # median of the background map (input units)
    noise: float  # one pixel's noise (input units)
    covered: float = 0.0  # share of the pixels above the detection threshold
    elongated: np.ndarray | None = None  # (N,) bool: far longer than wide (a trail's piece); None: none is

    @property
    def round_xy(self) -> np.ndarray:
        """The centroids of the detections that are not elongated, brightest first: the ones that
        form triangles (a trail's pieces, the brightest "stars" of their frame, crowded them out)."""
        return self.xy if self.elongated is None else self.xy[~self.elongated]

    def __len__(self) -> int:
        return len(self.flux)

    @property
    def median_fwhm_px(self) -> float | None:
        return float(np.median(self.fwhm_px)) if len(self) else None


@dataclass
class StarMatch:
    """A star-pattern match: ``matrix`` (2x3) maps reference pixels to frame pixels."""

    matrix: np.ndarray
    matched: int  # stars paired
    rms_px: float  # their RMS distance after the fit
    rotation_deg: float
    scale: float


def grey(pixels: np.ndarray) -> np.ndarray:
    """A float32 grey copy of a frame (mono or RGB), in its code values."""
    g = cv2.cvtColor(pixels, cv2.COLOR_RGB2GRAY) if pixels.ndim == 3 else pixels
    return g.astype(np.float32)


def background_map(img: np.ndarray, cell: int = 32) -> tuple[np.ndarray, float]:
    """The sky under the stars: a median-filtered 1/``cell`` copy, interpolated back to full
    size; and its median (the frame's background level)."""
    h, w = img.shape
    sw, sh = max(3, w // cell), max(3, h // cell)
    small = cv2.resize(img, (sw, sh), interpolation=cv2.INTER_AREA)
    small = cv2.medianBlur(small, 5)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR), float(np.median(small))


def _mad_sigma(a: np.ndarray) -> float:
    """Gaussian sigma from the median absolute deviation (robust to the stars)."""
    a = a.ravel()
    return 1.4826 * float(np.median(np.abs(a - np.median(a)))) + 1e-12


def detect_stars(img: np.ndarray, sigma: float = 5.0, max_stars: int = 2000, min_fwhm_px: float = MIN_FWHM_PX) -> Stars:
    """Stars in a grey float32 image: the local maxima of a PSF-smoothed copy above ``sigma`` noise
    sigmas, one per connected blob, measured on the unsmoothed image.

    Parameters
    ----------
    img : ndarray
        HxW float32, linear or encoded code values.
    sigma : float
        Detection threshold in noise sigmas of the smoothed image.
    max_stars : int
        Keep at most this many (the brightest).
    min_fwhm_px : float
        Narrower detections are hot pixels, not stars (0 on a binned copy, where stars are that small).

    Returns
    -------
    Stars
    """
    if img.ndim != 2:
        raise ValueError(f"detect_stars takes a grey HxW image, not shape {img.shape}; use stars.grey()")
    h, w = img.shape
    bg, level = background_map(img)
    res = cv2.subtract(img, bg)
    step = max(3, int(math.sqrt(h * w / 40000)))  # ~40,000 samples are plenty for the noise
    noise = _mad_sigma(res[::step, ::step])
    det = cv2.GaussianBlur(res, (0, 0), 1.0)
    snoise = _mad_sigma(det[::step, ::step])
    above = det > sigma * snoise
    peaks = above & (det >= cv2.dilate(det, np.ones((5, 5), np.uint8)))
    r = WINDOW_R
    peaks[:r] = peaks[-r:] = False
    peaks[:, :r] = peaks[:, -r:] = False
    ys, xs = np.nonzero(peaks)
    covered = float(np.count_nonzero(above[::2, ::2])) / above[::2, ::2].size
    empty = Stars(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), level, noise, covered)
    if len(xs) == 0:
        return empty
    # One star per maximum: a flat (clipped) top has several equal ones; keep the highest in each
    # 4x4 cell (cheaper than labelling the whole frame; stars that close are one blob anyway).
    val = det[ys, xs]
    order = np.argsort(-val)
    cell = (ys[order] // 4).astype(np.int64) * (w // 4 + 1) + xs[order] // 4
    _, first = np.unique(cell, return_index=True)
    keep = order[first]
    keep = keep[np.argsort(-val[keep])][: 4 * max_stars]
    ys, xs = ys[keep], xs[keep]
    off = np.arange(-r, r + 1)
    win = res[ys[:, None, None] + off[None, :, None], xs[:, None, None] + off[None, None, :]]  # (N, S, S)
    peak = win.reshape(len(xs), -1).max(axis=1)
    # Centroid on the smoothed copy (the noise averaged down), twice: the second window is
    # centred on the first answer, so the aperture's own offset does not pull it.
    dy, dx = np.meshgrid(off, off, indexing="ij")
    inner = (dx * dx + dy * dy) <= 9
    cx, cy = xs.astype(float), ys.astype(float)
    lim_y, lim_x = h - 1 - r, w - 1 - r
    for _ in range(2):
        iy = np.clip(np.round(cy).astype(int), r, lim_y)
        ix = np.clip(np.round(cx).astype(int), r, lim_x)
        dwin = det[iy[:, None, None] + off[None, :, None], ix[:, None, None] + off[None, None, :]]
        wpos = np.where(inner, np.clip(dwin - 0.5 * sigma * snoise, 0, None), 0.0)
        tot = wpos.sum(axis=(1, 2)) + 1e-12
        cx = ix + (wpos * dx).sum(axis=(1, 2)) / tot
        cy = iy + (wpos * dy).sum(axis=(1, 2)) / tot
    flux = np.where(inner, win, 0.0).sum(axis=(1, 2))
    # FWHM from the area above half maximum (a Gaussian's: pi FWHM^2 / 4), each pixel counted
    # by how far it is above (a soft step 0.2 of the peak wide), so the figure is not quantised.
    # Measured on the smoothed copy (a noisy top pixel would raise the half maximum), whose
    # kernel (sigma 1 px, FWHM 2.355 px) is then taken out in quadrature.
    # (dwin: the last centroid pass's window, around the same pixel.)
    dpeak = dwin.reshape(len(ix), -1).max(axis=1)
    rel = dwin / np.maximum(dpeak, 1e-12)[:, None, None]
    above_half = np.clip((rel - 0.5) / 0.2 + 0.5, 0.0, 1.0)
    area = above_half.sum(axis=(1, 2))
    fwhm = np.sqrt(np.clip(4.0 * area / math.pi - KERNEL_FWHM_PX ** 2, 0.0, None))
    # Hot pixels (one, or two side by side) are judged on the unsmoothed image: fewer than 3
    # pixels above half their peak.
    raw_fwhm = 2.0 * np.sqrt((win > 0.5 * peak[:, None, None]).sum(axis=(1, 2)) / math.pi)
    real = (raw_fwhm >= min_fwhm_px) & (peak > 0)
    idx = np.nonzero(real)[0]
    idx = idx[np.argsort(-flux[idx])][:max_stars]
    elongated = _elongation(above_half[idx], area[idx], dx, dy) > MAX_ELONGATION
    return Stars(np.column_stack([cx[idx], cy[idx]]), flux[idx], peak[idx], fwhm[idx],
                 level, noise, covered, elongated)


def _elongation(weights: np.ndarray, total: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Per window (N, S, S) of ``weights`` (the soft half-maximum area): the ratio of its second
    moments' major to minor axis (1 round, ~16 a trail across the window)."""
    # The five raw moments in one (N, S*S) @ (S*S, 5) product: per frame, on every detection.
    basis = np.stack([dx, dy, dx * dx, dy * dy, dx * dy]).reshape(5, -1).T.astype(float)
    m = weights.reshape(len(weights), basis.shape[0]) @ basis / np.maximum(total, 1e-12)[:, None]
    mx, my = m[:, 0], m[:, 1]
    xx, yy, xy = m[:, 2] - mx * mx, m[:, 3] - my * my, m[:, 4] - mx * my
    half, spread = (xx + yy) / 2, np.sqrt(((xx - yy) / 2) ** 2 + xy ** 2)
    return (half + spread) / np.maximum(half - spread, 1e-6)


def drop_mosaic_hot_pixels(stars: Stars, mosaic: np.ndarray) -> Stars:
    """``stars`` without the detections that are one pixel of the Bayer ``mosaic`` (HxW, the frame
    before its demosaic, the same size as the image they were found in).

    The bilinear demosaic spreads a hot pixel over 3x3 pixels, wide enough to pass the single-pixel
    test of :func:`detect_stars`; fixed to the sensor, such "stars" match the reference's own at
    the identity. In the mosaic a hot pixel stands alone: fewer than 2 of its 8 neighbours are
    above a quarter of its height over the sky (each colour site's sky taken apart, from the
    median of its 16 samples in an 8x8 window), where a star of FWHM 2.5 px lifts all 8 (a
    quarter, not a half: an uncorrected camera's red and blue sites see a white star at about
    half the green's)."""
    h, w = mosaic.shape[:2]
    if len(stars) == 0 or mosaic.ndim != 2 or h < 8 or w < 8:
        return stars
    y0 = np.clip((np.round(stars.xy[:, 1]).astype(int) // 2) * 2 - 4, 0, (h - 8) // 2 * 2)
    x0 = np.clip((np.round(stars.xy[:, 0]).astype(int) // 2) * 2 - 4, 0, (w - 8) // 2 * 2)
    off = np.arange(8)
    win = mosaic[y0[:, None, None] + off[None, :, None], x0[:, None, None] + off[None, None, :]].astype(np.float32)
    n = len(win)
    sites = win.reshape(n, 4, 2, 4, 2)
    sky = np.median(sites, axis=(1, 3), keepdims=True)  # (n, 1, 2, 1, 2): each colour site's sky
    res = (sites - sky).reshape(n, 8, 8)
    centre = res[:, 2:6, 2:6].reshape(n, -1)
    k = centre.argmax(axis=1)
    py, px = k // 4 + 2, k % 4 + 2
    peak = centre[np.arange(n), k]
    d = np.arange(-1, 2)
    nb = res[np.arange(n)[:, None, None], py[:, None, None] + d[None, :, None], px[:, None, None] + d[None, None, :]]
    lifted = (nb > 0.25 * peak[:, None, None]).reshape(n, -1).sum(axis=1) - 1  # the peak itself
    keep = np.nonzero((lifted >= 2) | (peak <= 0))[0]
    if len(keep) == n:
        return stars
    return Stars(stars.xy[keep], stars.flux[keep], stars.peak[keep], stars.fwhm_px[keep], stars.background,
                 stars.noise, stars.covered, None if stars.elongated is None else stars.elongated[keep])


def quality(stars: Stars, full_scale: float) -> dict[str, float | int | None]:
    """One frame's quality figures: star count, median FWHM (px), background and noise (fractions
    of full scale)."""
    f = stars.median_fwhm_px
    return {"stars": len(stars), "fwhm_px": None if f is None else round(f, 3),
            "background": round(stars.background / full_scale, 6), "noise": round(stars.noise / full_scale, 6)}


def is_star_field(stars: Stars, img_shape: tuple[int, int], min_stars: int = 8) -> bool:
    """Does this look like a star field (compact sources on a sky) rather than a textured scene?

    A textured scene's "stars" are the corners of its shapes and its bright blobs: wide, and
    its sky (the part near the background) is a small share. Here: at least ``min_stars``
    stars, their median FWHM under MAX_FIELD_FWHM_PX, and at most a tenth of the frame above the
    threshold."""
    del img_shape
    return (len(stars) >= min_stars and (stars.median_fwhm_px or 99) < MAX_FIELD_FWHM_PX and stars.covered < 0.1
            and len(stars) - _on_a_line(stars.xy) >= min_stars)


def _on_a_line(xy: np.ndarray, tol_px: float = 2.0) -> int:
    """How many of the points lie along one line, when most of them do: the pieces of a
    satellite or plane trail, which a detector finds as a row of "stars" (measured: a trail in
    the first frame of a dim textured burst gave 47, all on it, and switched it to the star path)."""
    if len(xy) < 3:
        return 0
    pts = np.asarray(xy, np.float32)
    vx, vy, x0, y0 = cv2.fitLine(pts, cv2.DIST_HUBER, 0, 0.01, 0.01).ravel()
    on = np.abs((pts[:, 0] - x0) * vy - (pts[:, 1] - y0) * vx) < tol_px
    return int(on.sum()) if on.sum() >= 0.5 * len(pts) else 0


def _triangles(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every triangle of the points: vertex indices (T, 3), ordered by the side opposite each
    (shortest first), and its invariants (T, 2): shortest/longest and middle/longest side."""
    n = len(xy)
    if n < 3:
        return np.zeros((0, 3), int), np.zeros((0, 2))
    tri = np.array(list(combinations(range(n), 3)), int)
    p = xy[tri]  # (T, 3, 2)
    # side opposite vertex i joins the other two
    opp = np.stack([np.linalg.norm(p[:, 1] - p[:, 2], axis=1), np.linalg.norm(p[:, 0] - p[:, 2], axis=1),
                    np.linalg.norm(p[:, 0] - p[:, 1], axis=1)], axis=1)
    order = np.argsort(opp, axis=1)
    tri = np.take_along_axis(tri, order, axis=1)
    s = np.take_along_axis(opp, order, axis=1)
    inv = np.column_stack([s[:, 0] / (s[:, 2] + 1e-12), s[:, 1] / (s[:, 2] + 1e-12)])
    # Nearly isosceles or tiny triangles order their vertices by noise: leave them out.
    ok = (s[:, 2] > 12.0) & (inv[:, 0] > 0.15) & (np.diff(s, axis=1).min(axis=1) > 0.03 * s[:, 2])
    return tri[ok], inv[ok]


def _similar_triangles(cinv: np.ndarray, rinv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (frame triangle, reference triangle) whose invariants differ by less than
    TRIANGLE_TOL in both: a sorted search on the first, then a check of the second."""
    order = np.argsort(rinv[:, 0])
    r0 = rinv[order, 0]
    lo = np.searchsorted(r0, cinv[:, 0] - TRIANGLE_TOL)
    hi = np.searchsorted(r0, cinv[:, 0] + TRIANGLE_TOL)
    n = hi - lo
    ci = np.repeat(np.arange(len(cinv)), n)
    # positions lo[c] .. hi[c] - 1 for each c, flattened
    start = np.repeat(lo - np.concatenate([[0], np.cumsum(n)[:-1]]), n)
    ri = order[start + np.arange(n.sum())]
    ok = np.abs(cinv[ci, 1] - rinv[ri, 1]) < TRIANGLE_TOL
    return ci[ok], ri[ok]


def _similarity(src: np.ndarray, dst: np.ndarray, rigid: bool = False,
                weights: np.ndarray | None = None) -> tuple[complex, complex]:
    """Least-squares z' = a z + b over point pairs (complex numbers: a is scale and rotation;
    ``rigid``: |a| = 1, the least-squares rotation and shift), optionally weighted."""
    zs = src[..., 0] + 1j * src[..., 1]
    zd = dst[..., 0] + 1j * dst[..., 1]
    w = np.ones(zs.shape[-1]) if weights is None else weights / weights.sum()
    w = w / w.sum()
    ms, md = (zs * w).sum(axis=-1, keepdims=True), (zd * w).sum(axis=-1, keepdims=True)
    cross = (w * (zd - md) * np.conj(zs - ms)).sum(axis=-1)
    a = cross / np.abs(cross) if rigid else cross / (w * np.abs(zs - ms) ** 2).sum(axis=-1)
    b = md[..., 0] - a * ms[..., 0]
    return a, b


def _pairs(ref_xy: np.ndarray, cur_xy: np.ndarray, a: complex, b: complex, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Mutually nearest pairs within ``tol`` once ``ref_xy`` is mapped by z' = a z + b."""
    z = a * (ref_xy[:, 0] + 1j * ref_xy[:, 1]) + b
    d = np.abs(z[:, None] - (cur_xy[:, 0] + 1j * cur_xy[:, 1])[None, :])
    j = d.argmin(axis=1)
    i_back = d.argmin(axis=0)
    i = np.arange(len(ref_xy))
    ok = (d[i, j] < tol) & (i_back[j] == i)
    return i[ok], j[ok]


def _within_tol(mapped: np.ndarray, cur_xy: np.ndarray, tol: float = MATCH_TOL_PX) -> np.ndarray:
    """How many of ``mapped`` (reference stars carried onto this frame, complex x + iy, shape
    (..., N)) land within ``tol`` of one of this frame's stars: the score of a map, per map."""
    cz = cur_xy[:, 0] + 1j * cur_xy[:, 1]
    return (np.abs(mapped[..., :, None] - cz).min(axis=-1) < tol).sum(axis=-1)


def _pairs_needed(n_ref: int, n_cur: int, min_matched: int = MIN_MATCHED) -> int:
    """Stars a map must pair to count as a match: ``min_matched``, or a share of the fewer."""
    return max(min_matched, int(math.ceil(MIN_MATCHED_SHARE * min(n_ref, n_cur))))


def map_brings_stars(matrix: np.ndarray, ref: Stars, cur: Stars) -> bool:
    """Does ``matrix`` (any 2x3 or 3x3 map from the reference to this frame, e.g. the gradient's)
    bring as many of the reference's brightest stars onto this frame's as a star match must pair
    (:func:`match_stars`, scored the same way)?"""
    m = np.asarray(matrix, float)
    rxy, cxy = ref.xy[:N_FIT_STARS], cur.xy[:N_FIT_STARS]
    p = np.column_stack([rxy, np.ones(len(rxy))]) @ m.T
    if m.shape[0] == 3:
        p = p[:, :2] / p[:, 2:3]
    return int(_within_tol(p[:, 0] + 1j * p[:, 1], cxy)) >= _pairs_needed(len(rxy), len(cxy))


def match_stars(ref: Stars, cur: Stars, max_scale_change: float = 0.05, min_matched: int = MIN_MATCHED,
                n_stars: int = N_TRIANGLE_STARS, rigid: bool = True) -> StarMatch | None:
    """The map from the reference's stars to this frame's, by triangle similarity; None when no
    pattern is shared (a slew, clouds, too few stars).

    Parameters
    ----------
    ref, cur : Stars
        Detections in the reference and in this frame, brightest first.
    max_scale_change : float
        Maps that change the scale by more than this share are not considered (a camera on a
        telescope does not zoom).
    min_matched : int
        Stars the winning map must pair.
    n_stars : int
        Brightest stars of each frame that form triangles.
    rigid : bool
        Fit rotation and shift only (the final fit; the proposals are similarities).

    Returns
    -------
    StarMatch or None
    """
    if len(ref) < 3 or len(cur) < 3:
        return None
    rtri, ctri = ref.round_xy[:n_stars], cur.round_xy[:n_stars]  # a trail's pieces form no triangles
    rt, rinv = _triangles(rtri)
    ct, cinv = _triangles(ctri)
    if len(rt) == 0 or len(ct) == 0:
        return None
    ci, ri = _similar_triangles(cinv, rinv)
    if len(ci) == 0:
        return None
    a, b = _similarity(rtri[rt[ri]], ctri[ct[ci]])  # one map per proposal
    ok = np.abs(np.abs(a) - 1.0) <= max_scale_change
    if not ok.any():
        return None
    a, b = a[ok], b[ok]
    # The true map is proposed by every shared triangle: vote in (rotation, shift) bins, then
    # score the busiest bins' maps by the stars they bring within MATCH_TOL_PX of a star.
    key = np.column_stack([np.round(np.degrees(np.angle(a)) / 2.0), np.round(b.real / 8.0), np.round(b.imag / 8.0)])
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    top = np.argsort(-counts)[:8]
    cand = np.array([np.nonzero(inverse == t)[0][0] for t in top])
    rs = ref.round_xy[: 2 * n_stars]
    cs = cur.round_xy[: 2 * n_stars]
    z = a[cand, None] * (rs[:, 0] + 1j * rs[:, 1])[None, :] + b[cand, None]  # (P, Nr)
    score = _within_tol(z, cs)
    k = int(cand[int(score.argmax())])
    if score.max() < min(min_matched, 3):
        return None
    aa, bb = complex(a[k]), complex(b[k])
    # Refit on every star the map pairs, twice (the pairs improve with the map), weighting each
    # pair by its fainter star's flux squared (a centroid's variance on a sky goes as 1/flux^2),
    # capped so that a few bright stars do not decide alone.
    rxy, rflux, cxy, cflux = ref.xy[:N_FIT_STARS], ref.flux[:N_FIT_STARS], cur.xy[:N_FIT_STARS], cur.flux[:N_FIT_STARS]
    need = _pairs_needed(len(rxy), len(cxy), min_matched)
    for tol in (MATCH_TOL_PX, MATCH_TOL_PX * 0.6, MATCH_TOL_PX * 0.6):
        i, j = _pairs(rxy, cxy, aa, bb, tol)
        if len(i) < need:
            return None
        f = np.minimum(rflux[i], cflux[j]).clip(1e-12, None) ** 2
        f = np.minimum(f, 20 * np.median(f))
        aa, bb = (complex(v) for v in _similarity(rxy[i], cxy[j], rigid, f))
    z = aa * (rxy[i, 0] + 1j * rxy[i, 1]) + bb
    rms = float(np.sqrt(np.mean(np.abs(z - (cxy[j, 0] + 1j * cxy[j, 1])) ** 2)))
    m = np.array([[aa.real, -aa.imag, bb.real], [aa.imag, aa.real, bb.imag]])
    return StarMatch(matrix=m, matched=len(i), rms_px=rms, rotation_deg=math.degrees(math.atan2(aa.imag, aa.real)),
                     scale=abs(aa))
