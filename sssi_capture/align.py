"""Coarse-to-fine, gradient-based registration of a frame to the reference.

Inverse-compositional Lucas-Kanade (Baker & Matthews 2004) on a small grey copy:
the reference is fixed (the first frame, never the previous one, so no error
accumulates), so its gradients, Jacobian and Hessian are computed once and every
new frame costs one small warp and one small matrix product per iteration.

Coordinates are taken about the image centre, which makes the translation scale
exactly with an INTER_AREA downsampling by an integer factor, and keeps the
rotation and translation parameters well conditioned.

Models: euclidean (shift and roll), affine, and homography (a hand-held wide-angle
camera also pitches and yaws; the two perspective parameters are taken on coordinates
scaled by the level's half width, so that all eight are of one size).

Moving content ("the background decides"): a plain fit, converged, whose residual still holds
blobs of outliers (more than noise explains) is refitted by iteratively reweighted least
squares. Each point's weight is Tukey's biweight of its residual times a blob term (the share
of its neighbourhood beyond a low threshold; moving things are blobs, and inside one many
residuals are small), with islands mostly surrounded by blobs made blobs too; the scale is the
residual's lower quartile (it survives 75 % contamination). Weights are recomputed at the
start of each finer level and after each weighted fit until the estimate stops moving. The
weighted Hessian is taken from a subsample: it only sets the step, the answer is where the
weighted gradient over every point vanishes. A burst without moving content never takes that
path: its result is the plain least-squares one, bit for bit.

A plain fit's steps shrink by a steady ratio (they overshoot), so once two show it the rest of the
series is added at once (``Aligner._tail``): ~5.3 iterations a 1080p frame instead of 7, and the
answer as close to the converged one. Per iteration the work beside the sampling warp is one
product (J^T v with the sum of v) and a dot, the photometric normalisation folded into them;
the small algebra around them (centre shifts, the corners test, the ridged Hessian, the update)
uses fixed per-level matrices and Python floats instead of fresh numpy 3x3s, and the match is
taken once per fit, not per iteration. LAPACK still inverts and solves: a closed form is equal
only to rounding, and the robust path's 8-bit weights make a last-bit change a visible one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

EUCLIDEAN = "euclidean"
AFFINE = "affine"
HOMOGRAPHY = "homography"
MODELS = (EUCLIDEAN, AFFINE, HOMOGRAPHY)  # simplest first
N_PARAMS = {EUCLIDEAN: 3, AFFINE: 6, HOMOGRAPHY: 8}

#: Tukey's biweight constant (95 % efficiency on Gaussian noise), in robust standard deviations.
TUKEY_C = 4.685
#: The blob term: a point keeps full weight while at most CLUSTER_LOW of its neighbourhood (1/30
#: of the short side) is beyond CLUSTER_SIGMAS, none from CLUSTER_HIGH. Low, because inside a
#: moving thing many residuals are small (flat parts, slow parts, smooth non-rigid flow):
#: measured at 1080p with half the frame moving, a 2.5-sigma term left a homography 0.56 px RMS
#: off at the corners, 1.25 sigma 0.11 px. The price: once weighted, a static textured frame
#: loses some of its points too (see GRAD_PX), at no cost in accuracy (0.040 against 0.038 px
#: RMS), and only a frame with moving content is ever weighted.
CLUSTER_SIGMAS = 1.25
CLUSTER_LOW = 0.15
CLUSTER_HIGH = 0.35
#: Islands: a point whose wider neighbourhood (1/ISLAND_DIV of the short side) is more than
#: ISLAND_VOTE blob is blob (a water patch's locally still spots pulled a homography 0.8 px).
ISLAND_DIV = 8
ISLAND_VOTE = 0.6
#: The gate: a plain fit, at the coarsest level or converged at the finest, with more than
#: OUTLIER_GATE of its points where more than GATE_SHARE of the neighbourhood is beyond
#: GATE_SIGMAS is refitted with weights. Measured at 1080p: static bursts at most 0.04 %, a
#: homography's coarsest level on a pitching burst 0.3 %, half the frame moving 11-23 %. The
#: middle levels, left at a coarser tolerance, show their residual misregistration as blobs,
#: so they are not asked.
GATE_SIGMAS = 3.0
GATE_SHARE = 0.2
OUTLIER_GATE = 0.02
#: A residual is judged against the noise plus GRAD_PX (level px) of misfit times the local
#: gradient. Measured: without it, a real kitchen clip (a white table, a textured rest) read
#: 86 % moving and its fit stood still; at 0.2, 1080p with half the frame moving stays 0.043 px
#: RMS (euclidean) and 0.13 px (homography, pitching), and a static frame, once weighted,
#: loses 29 % of its points (not 61 %).
GRAD_PX = 0.2
#: Reweighting rounds after the first weighted fit (coarsest, middle, finest level); a round
#: that moved the estimate by less than ROUND_TOL_PX (level px, at the corners) is the last.
#: Measured: one round at the finest level left an affine fit 0.22 px off, three 0.085 px.
ROUNDS = (2, 0, 3)
ROUND_TOL_PX = 0.03
#: An axis whose squared gradients sum to less than this share of the other's has no texture across
#: it (stripes): the coarse shift from phase correlation is not taken along it.
APERTURE_RATIO = 1e-3
#: A plain fit's steps are taken as a geometric series once two show a steady ratio of less than
#: this; measured at 1080p: ratios -0.2 to -0.35 at every level, and 7.0 -> 5.3 iterations a frame.
SECANT_MAX = 0.5
_Q25_TO_SIGMA = 1.0 / 0.31864  # |N(0, 1)|'s lower quartile is 0.31864
# The same, on the residual quantised to 255 steps of TUKEY_C sigmas (see Aligner._weights).
_CLUSTER_Q = int(255 * CLUSTER_SIGMAS / TUKEY_C)
_GATE_Q = int(255 * GATE_SIGMAS / TUKEY_C)
_HIGH_Q = int(255 * CLUSTER_HIGH)
_GATE_SHARE_Q = int(255 * GATE_SHARE)
_TUKEY_LUT = np.square(np.clip(1.0 - np.square(np.arange(256) / 255.0), 0, 1)).astype(np.float32)
_BLOB_LUT = np.clip((CLUSTER_HIGH - np.arange(256) / 255.0) / (CLUSTER_HIGH - CLUSTER_LOW), 0, 1).astype(np.float32)


@dataclass
class AlignResult:
    """Where a frame sits relative to the reference.

    ``matrix`` (full resolution; 2x3 for euclidean and affine, 3x3 for a homography) maps
    reference pixel coordinates to frame pixel coordinates; ``warpAffine`` (or
    ``warpPerspective``) of the frame with ``WARP_INVERSE_MAP`` brings it into the reference view.
    """

    matrix: np.ndarray
    correlation: float
    iterations: int
    shift_px: float
    rotation_deg: float
    seed: np.ndarray  # centred working-scale 3x3, to start the next frame's search from
    downweighted_fraction: float = 0.0  # finest level's points given weight < 0.5 (0: plain least squares)
    outlier_fraction: float = 0.0  # finest level's points inside blobs of outliers (the gate's measure)
    model: str = EUCLIDEAN
    shift_xy_px: tuple[float, float] = (0.0, 0.0)  # where the reference's centre lands in the frame, minus it


def small_grey(pixels: np.ndarray, factor: int) -> np.ndarray:
    """The working copy: grey, box-averaged ``factor`` x ``factor``, float32.

    Both steps are linear, so their order only moves integer rounding; grey first shrinks one
    channel instead of three, and an even factor is taken as 2x2 steps, which OpenCV has a fast
    path for. Measured: 1080p mono8 0.70 -> 0.18 ms, 1080p RGB 1.04 -> 0.52 ms, 24 MP RGB 41 ->
    13 ms; the copy moves by at most one code value (the extra rounding step)."""
    h, w = pixels.shape[0] // factor * factor, pixels.shape[1] // factor * factor
    small = pixels[:h, :w]
    if small.ndim == 3:
        small = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
    while factor > 1 and factor % 2 == 0:
        small = cv2.resize(small, (small.shape[1] // 2, small.shape[0] // 2), interpolation=cv2.INTER_AREA)
        factor //= 2
    if factor > 1:
        small = cv2.resize(small, (small.shape[1] // factor, small.shape[0] // factor), interpolation=cv2.INTER_AREA)
    return small.astype(np.float32)


class _Level:
    """Precomputed inverse-compositional data for one pyramid level of the reference.

    Each iteration samples the new frame at the reference's points only: by default every
    inner pixel, a rectangle sampled with one affine warp. With ``max_points`` a large level
    keeps only its strongest-gradient pixels (the top quarter of each block), sampled through
    coordinate maps (``cv2.remap``): fewer points, but measured noisier (RMS 0.073 vs
    0.054 px at 1080p), so it is not the default.
    """

    rect: tuple[int, int, int, int] | None = None  # (x0, y0, w, h) when the points are a full rectangle

    def __init__(self, ref: np.ndarray, model: str, border: int, max_points: int | None = None,
                 roi: tuple[int, int, int, int] | None = None):
        self.shape = ref.shape
        h, w = ref.shape
        self.center = np.array([(w - 1) / 2, (h - 1) / 2])
        self.projective = model == HOMOGRAPHY
        self.persp_scale = float(max(self.center))  # perspective parameters are per this many px
        gx = cv2.Sobel(ref, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
        gy = cv2.Sobel(ref, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
        # A border band is left out so that small shifts never read outside the frame.
        inner = np.zeros((h, w), bool)
        # roi (x0, y0, x1, y1, level px): only the points inside it register (a tracked subject).
        bx0, by0, bx1, by1 = (border, border, w - border, h - border) if roi is None else \
            (max(border, roi[0]), max(border, roi[1]), min(w - border, roi[2]), min(h - border, roi[3]))
        if bx1 - bx0 < 2 or by1 - by0 < 2:
            raise NoRegistrationPoints(f"registration box {roi} leaves no points inside the {w}x{h} level")
        inner[by0:by1, bx0:bx1] = True
        mag = np.where(inner, gx * gx + gy * gy, -1.0)
        n_inner = int(inner.sum())
        if max_points is not None and n_inner > max_points:
            block = max(2, int(math.sqrt(n_inner / max_points * 4)))  # keep the top quarter of each block
            hb, wb = h // block * block, w // block * block
            blocks = mag[:hb, :wb].reshape(hb // block, block, wb // block, block).transpose(0, 2, 1, 3)
            blocks = blocks.reshape(hb // block, wb // block, block * block)
            k = max(1, block * block // 4)
            top = np.argpartition(blocks, -k, axis=2)[..., -k:]
            by, bx = np.mgrid[0:hb // block, 0:wb // block]
            ys = (by[..., None] * block + top // block).ravel()
            xs = (bx[..., None] * block + top % block).ravel()
            keep = mag[ys, xs] > 0
            ys, xs = ys[keep], xs[keep]
        else:
            ys, xs = np.nonzero(inner)
            # Every inner pixel, in row order: sampling is then one affine warp of that rectangle.
            self.rect = (bx0, by0, bx1 - bx0, by1 - by0)
            self._rect_t = np.array([[1.0, 0, bx0], [0, 1, by0], [0, 0, 1]])  # the rectangle's origin
        self.px = xs.astype(np.float32)
        self.py = ys.astype(np.float32)
        self.bbox = np.array([[xs.min(), ys.min(), 1], [xs.max(), ys.min(), 1], [xs.min(), ys.max(), 1],
                              [xs.max(), ys.max(), 1]], float).T
        # The same corners and centre shifts as Python floats and fixed matrices: the per-iteration
        # 3x3 work is a few microseconds of call overhead per numpy op, so it avoids them.
        self._corners = [(float(x), float(y)) for x, y in self.bbox[:2].T]
        self._t = np.eye(3)
        self._t[:2, 2] = self.center
        self._ti = np.eye(3)
        self._ti[:2, 2] = -self.center
        gxs, gys = gx[ys, xs], gy[ys, xs]
        self.grad2 = np.ascontiguousarray(gxs * gxs + gys * gys, dtype=np.float32)  # for the residual's scale
        xx, yy = self.px - self.center[0], self.py - self.center[1]
        if model == EUCLIDEAN:
            sd = np.stack([gxs, gys, -yy * gxs + xx * gys], axis=1)
        elif model == AFFINE:
            sd = np.stack([gxs, gys, xx * gxs, yy * gxs, xx * gys, yy * gys], axis=1)
        else:
            radial = xx * gxs + yy * gys
            s = np.float32(1.0 / self.persp_scale)
            sd = np.stack([gxs, gys, xx * gxs, yy * gxs, xx * gys, yy * gys,
                           -(xx * s) * radial, -(yy * s) * radial], axis=1)
        self.sd = np.ascontiguousarray(sd, dtype=np.float32)
        # The steepest descent images transposed, with a row of ones under them: one product with
        # a sampled frame gives J^T v and its sum (see Aligner._plain). sd_t is a view of it.
        self.sd1_t = np.ones((self.sd.shape[1] + 1, self.sd.shape[0]), np.float32)
        self.sd1_t[:-1] = self.sd.T
        self.sd_t = self.sd1_t[:-1]
        self.ref = ref[ys, xs].astype(np.float32)
        sd64 = self.sd.astype(np.float64)
        self.jt_one = sd64.sum(axis=0)  # J^T 1 and J^T ref, exact in float64
        self.jt_ref = sd64.T @ self.ref.astype(np.float64)
        self.ref_mean = float(self.ref.mean())
        self.ref_std = float(self.ref.std()) + 1e-12
        self.ref_sum = float(self.ref.sum(dtype=np.float64))
        self.ref_sq = float(np.dot(self.ref.astype(np.float64), self.ref))
        self.hessian = (self.sd.T @ self.sd).astype(np.float64)
        self.hessian_ridged = _ridged(self.hessian)  # the plain fit's, while no point is out
        self.n = self.ref.size
        # Per-iteration scratch, so the hot loop allocates nothing.
        self.err_buf = np.empty(self.n, np.float32)
        self.tmp_buf = np.empty(self.n, np.float32)
        self.sub = max(1, self.n // 16384)  # every sub-th point is enough for the residual's scale
        # The weighted Hessian only sets the step size (the answer is where the weighted gradient,
        # over every point, vanishes), so ~30k points of it are enough: 4-5x cheaper at 1080p.
        self.hsub = max(1, self.n // 30000)
        self.sd_t_h = np.ascontiguousarray(self.sd_t[:, ::self.hsub])
        k = max(5, min(h, w) // 30) | 1  # neighbourhood for the outlier share: ~1/30 of the short side
        self.ksize = (k, k)
        self.q_buf = np.empty((self.n, 1), np.uint8)
        # The misfit part of the residual's scale (see Aligner._quantised), made once; and on the
        # gate's every-other-point grid of a large level, with buffers for that grid.
        self.grad2_px = self.grad2 * np.float32(GRAD_PX * GRAD_PX)
        if self.rect is not None:
            gh, gw = -(-self.rect[3] // 2), -(-self.rect[2] // 2)
            self.grad2_px_grid = np.ascontiguousarray(self.grad2_px.reshape(self.rect[3], self.rect[2])[::2, ::2])
            self.grid_bufs = (np.empty((gh, gw), np.float32), np.empty((gh, gw), np.float32))
        if self.rect is None:
            self._ys, self._xs = ys, xs
            self._canvas = np.zeros((h, w), np.uint8)
            cover = np.zeros((h, w), np.float32)
            cover[ys, xs] = 1.0
            self._cover = np.maximum(cv2.blur(cover, self.ksize)[ys, xs], 1e-6)
        if self.rect is None:  # a point subset is sampled through coordinate maps (remap)
            # remap's maps are at most 32767 wide, so the point list is laid out in rows of 1024.
            self._rows = -(-self.n // 1024)
            pad = self._rows * 1024 - self.n
            self._px = np.concatenate([self.px, np.full(pad, self.px[0], np.float32)])
            self._py = np.concatenate([self.py, np.full(pad, self.py[0], np.float32)])
            self.map_x = np.empty(self._rows * 1024, np.float32)
            self.map_y = np.empty(self._rows * 1024, np.float32)

    def to_pixels(self, m: np.ndarray) -> np.ndarray:
        """``_centered_to_pixels(m, self.center)``, with the two shifts made once."""
        return self._t @ m @ self._ti

    def sample(self, img: np.ndarray, mp: np.ndarray) -> np.ndarray:
        """``img`` at the reference points mapped through the pixel map ``mp`` (NaN outside)."""
        if self.projective:
            return self._sample_projective(img, mp)
        if self.rect is not None:
            x0, y0, w, h = self.rect
            (a, b, c), (d, e, f) = mp[:2].tolist()  # Python floats: numpy scalar indexing is slower
            m = np.array([[a, b, a * x0 + b * y0 + c], [d, e, d * x0 + e * y0 + f]])
            # One pass instead of building coordinate maps: same bilinear sampling as remap.
            return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan")).reshape(-1)
        mx, my = self.map_x, self.map_y
        np.multiply(self._px, np.float32(mp[0, 0]), out=mx)
        mx += self._py * np.float32(mp[0, 1])
        mx += np.float32(mp[0, 2])
        np.multiply(self._px, np.float32(mp[1, 0]), out=my)
        my += self._py * np.float32(mp[1, 1])
        my += np.float32(mp[1, 2])
        out = cv2.remap(img, mx.reshape(self._rows, 1024), my.reshape(self._rows, 1024), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
        return out.reshape(-1)[:self.n]

    def _sample_projective(self, img: np.ndarray, mp: np.ndarray) -> np.ndarray:
        if self.rect is not None:
            x0, y0, w, h = self.rect
            return cv2.warpPerspective(img, mp @ self._rect_t, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                       borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan")).reshape(-1)
        den = self._px * np.float32(mp[2, 0]) + self._py * np.float32(mp[2, 1]) + np.float32(mp[2, 2])
        mx = (self._px * np.float32(mp[0, 0]) + self._py * np.float32(mp[0, 1]) + np.float32(mp[0, 2])) / den
        my = (self._px * np.float32(mp[1, 0]) + self._py * np.float32(mp[1, 1]) + np.float32(mp[1, 2])) / den
        out = cv2.remap(img, mx.reshape(self._rows, 1024), my.reshape(self._rows, 1024), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
        return out.reshape(-1)[:self.n]

    def neighbourhood_share(self, flags: np.ndarray) -> np.ndarray:
        """For each point, the share (0-255, uint8) of its neighbourhood's points whose ``flags``
        (uint8, 0 or 255) are set."""
        if self.rect is not None:
            _, _, w, h = self.rect
            return cv2.blur(flags.reshape(h, w), self.ksize, borderType=cv2.BORDER_REFLECT).reshape(-1, 1)
        self._canvas[self._ys, self._xs] = flags.reshape(-1)
        share = cv2.blur(self._canvas.astype(np.float32), self.ksize)[self._ys, self._xs] / self._cover
        return np.clip(share + 0.5, 0, 255).astype(np.uint8).reshape(-1, 1)

    def fill_islands(self, share: np.ndarray) -> np.ndarray:
        """``share`` with the places mostly surrounded by outlier blobs made blobs too (in place).

        A moving thing's flat or slowly moving parts leave small residuals, yet move with it
        (measured: islands inside a churning water patch, 7 % of its points, pulled a homography
        0.8 px at 1080p). So a second, wide neighbourhood votes: where more than ISLAND_VOTE
        of it is blob, the point is blob. Along a blob's straight edge the background sees half
        of it, and stays."""
        if self.rect is not None:
            _, _, w, h = self.rect
            grid = share.reshape(h, w)
        else:
            h, w = self.shape
            self._canvas[self._ys, self._xs] = share.reshape(-1)
            grid = self._canvas
        blob = cv2.threshold(grid, _HIGH_Q, 255, cv2.THRESH_BINARY)[1]
        k = max(self.ksize[0], min(h, w) // ISLAND_DIV) | 1
        vote = cv2.blur(blob, (k, k), borderType=cv2.BORDER_REFLECT)
        holes = vote > int(255 * ISLAND_VOTE)
        if self.rect is not None:
            grid[holes] = 255
        else:
            share[holes[self._ys, self._xs].reshape(-1, 1)] = 255
        return share

    def corners_inside(self, mp: np.ndarray) -> bool:
        """The points' bounding box, mapped through ``mp``, lies inside the level's image."""
        (a, b, c), (d, e, f), (g, h, i) = mp.tolist() if self.projective else (*mp[:2].tolist(), (0.0, 0.0, 1.0))
        xmax, ymax = self.shape[1] - 1, self.shape[0] - 1
        for x, y in self._corners:  # four corners in plain floats: cheaper than four numpy ops
            wz = g * x + h * y + i
            if wz <= 0:
                return False
            u, v = (a * x + b * y + c) / wz, (d * x + e * y + f) / wz
            if not (0 <= u <= xmax and 0 <= v <= ymax):
                return False
        return True


def _delta_matrix(dp: list[float], model: str, persp_scale: float = 1.0) -> np.ndarray:
    # Built from one list (no np.eye and slice assignments: this runs every iteration).
    if model == EUCLIDEAN:
        c, s = math.cos(dp[2]), math.sin(dp[2])
        return np.array([[c, -s, dp[0]], [s, c, dp[1]], [0.0, 0.0, 1.0]])
    last = [dp[6] / persp_scale, dp[7] / persp_scale, 1.0] if model == HOMOGRAPHY else [0.0, 0.0, 1.0]
    return np.array([[1 + dp[2], dp[3], dp[0]], [dp[4], 1 + dp[5], dp[1]], last])


def border_px(shape: tuple[int, ...]) -> int:
    """The band along a level's edges (px) whose points registration leaves out, so that small
    shifts never read outside the frame."""
    return max(2, min(shape[:2]) // 40)


def _ridged(hess: np.ndarray) -> np.ndarray:
    """The Hessian the Gauss-Newton step solves with. Relative Tikhonov term: an aperture-problem
    scene (a ramp, stripes) has a singular Hessian; this picks the smallest update instead of
    failing. Made once per fixed Hessian (a level's, a round of weights'), not per iteration."""
    ridge = 1e-6 * float(np.trace(hess)) / hess.shape[0] + 1e-12
    return hess + ridge * np.eye(hess.shape[0])


def _rescale(m: np.ndarray, k: float, projective: bool) -> np.ndarray:
    """A centred map on a grid ``k`` times finer (in place): translation times k, perspective row over k."""
    m[:2, 2] *= k
    if projective:
        m[2, :2] /= k
    return m


def _robust_sigma(err: np.ndarray, step: int) -> float:
    """Noise level of the residual from its lower quartile (a subsample is enough)."""
    a = np.abs(err[::step])
    k = a.size // 4
    return float(np.partition(a, k)[k]) * _Q25_TO_SIGMA + 1e-12


def project(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Where the 2x3 or 3x3 map ``m`` sends the points ``pts`` (3xN homogeneous); 2xN."""
    m = np.asarray(m, float)
    out = m[:2] @ pts
    if m.shape[0] == 3 and (m[2, 0] or m[2, 1] or m[2, 2] != 1):
        out = out / (m[2] @ pts)
    return out


def _level_box(roi_px: tuple[float, float, float, float], scale: int, shape: tuple[int, int]) -> tuple[int, ...]:
    """A full-resolution box (x, y, w, h) on a level ``scale`` times coarser: (x0, y0, x1, y1),
    inside the level, rounded inwards (no point of the level reaches outside the box)."""
    x, y, w, h = roi_px
    x0, y0 = int(math.ceil(x / scale)), int(math.ceil(y / scale))
    x1, y1 = int(math.floor((x + w) / scale)), int(math.floor((y + h) / scale))
    return max(0, x0), max(0, y0), min(shape[1], x1), min(shape[0], y1)


def _centered_to_pixels(m: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Centred-coordinate 3x3 map to a pixel-coordinate 3x3 map (same centre both sides)."""
    t = np.eye(3)
    t[:2, 2] = center
    ti = np.eye(3)
    ti[:2, 2] = -center
    return t @ m @ ti


class Aligner:
    """Registers frames to one fixed reference.

    Parameters
    ----------
    reference_small : ndarray
        Grey float32 copy of the reference frame at the working scale.
    factor : int
        Full-resolution pixels per working pixel.
    full_shape : (h, w)
        Full-resolution size of the frames.
    model : {"euclidean", "affine", "homography"}
    levels : int
        Pyramid levels above the working scale (each halves the size).
    max_shift_px : float
        Search range at full resolution; beyond it the frame is rejected.
    robust : bool
        Refit with robust weights where the plain fit leaves outliers (moving content).
    roi_px : (x, y, w, h), optional
        Only the reference's points inside this box (full-resolution px) register: a tracked
        subject (see ``subject.py``). Fewer pyramid levels then, so the box keeps ~16 px a side.
    retry_below : float
        With moving content and a seed, also fit the coarsest level from phase correlation alone,
        keeping the better (see ``_or_from_scratch``), when the seeded fit's correlation is below
        this (default: always).
    """

    def __init__(self, reference_small: np.ndarray, factor: int, full_shape: tuple[int, int],
                 model: str = EUCLIDEAN, levels: int | None = None, max_shift_px: float | None = None,
                 iterations: tuple[int, int] = (30, 10), eps: float = 1e-2, eps_coarse: float = 0.1,
                 max_points: int | None = None, robust: bool = True,
                 roi_px: tuple[float, float, float, float] | None = None, retry_below: float = math.inf):
        if model not in MODELS:
            raise ValueError(f"alignment model {model!r} unknown; use 'euclidean', 'affine' or 'homography'")
        self.model = model
        self.projective = model == HOMOGRAPHY
        self.robust = robust
        self.retry_below = retry_below
        self._moving_seen = False  # the last frame had moving content (see align)
        self.factor = factor
        self.full_shape = full_shape
        h, w = reference_small.shape
        if levels is None:
            levels = max(0, int(math.floor(math.log2(min(h, w) / 40))))
            if roi_px is not None:  # the box keeps ~16 px a side at the coarsest level
                levels = min(levels, max(0, int(math.floor(math.log2(min(roi_px[2:]) / factor / 16)))))
        self.max_shift_px = max_shift_px if max_shift_px is not None else 0.25 * min(full_shape)
        self.iterations = iterations
        self.eps = eps
        self.eps_coarse = eps_coarse
        pyr = [reference_small.astype(np.float32)]
        for _ in range(levels):
            ph, pw = pyr[-1].shape[0] // 2 * 2, pyr[-1].shape[1] // 2 * 2
            pyr.append(cv2.resize(pyr[-1][:ph, :pw], (pw // 2, ph // 2), interpolation=cv2.INTER_AREA))
        self.pyramid_refs = pyr
        # A subject: only the points in the box roi_px (full-resolution x, y, w, h) register.
        self.roi_px = roi_px
        self._rois = [None if roi_px is None else _level_box(roi_px, factor * 2 ** i, r.shape) for i, r in enumerate(pyr)]
        self.levels = [_Level(r, model, border=border_px(r.shape), max_points=max_points, roi=b)
                       for r, b in zip(pyr, self._rois)]
        self.full_center = np.array([(full_shape[1] // factor * factor - 1) / 2, (full_shape[0] // factor * factor - 1) / 2])

    def align(self, img_small: np.ndarray, init: np.ndarray | None = None) -> AlignResult:
        """Estimate the map from reference to ``img_small`` (same scale as the reference).

        ``init`` (3x3, centred working-scale coordinates) seeds the search, e.g. with
        the previous frame's answer; the estimate is still made against the reference.
        """
        pyr = [img_small]
        for lvl in self.levels[1:]:
            prev = pyr[-1]
            ph, pw = prev.shape[0] // 2 * 2, prev.shape[1] // 2 * 2
            pyr.append(cv2.resize(prev[:ph, :pw], (pw // 2, ph // 2), interpolation=cv2.INTER_AREA))
        n = len(self.levels)
        m = np.eye(3) if init is None else init.copy()
        scale = 2.0 ** (n - 1)
        m[:2, 2] /= scale
        if self.projective:
            m[2, :2] *= scale
        if init is None:
            # Coarsest level: phase correlation gives the translation to start from.
            m[:2, 2] = self._phase_shift(pyr[-1])
        total_it = 0
        corr = 0.0
        weighted = False  # once moving content was found, finer levels start weighted
        down = outliers = 0.0
        self.last_weights = None  # the finest level's final weights (None: plain least squares)
        for li in range(n - 1, -1, -1):
            lvl = self.levels[li]
            img = pyr[li]
            max_it = self.iterations[0] if li == n - 1 else self.iterations[1]
            eps = self.eps if li == 0 else self.eps_coarse
            # Reweighting rounds after the first weighted fit: more where the level is small.
            rounds = ROUNDS[0] if li == n - 1 else (ROUNDS[2] if li == 0 else ROUNDS[1])
            if self.robust and (self.projective or self._moving_seen) and li == n - 1:
                # A plain homography on the small coarsest image wanders off with moving content
                # (measured: corners 30 -> 110 px away in 30 iterations at 1080p, half the frame
                # moving), and weights picked there are picked at a wrong place; so a homography's
                # coarsest level is always weighted, and the finer levels start weighted only if
                # that fit still shows outlier blobs (else the finest level's gate decides). So is
                # every model's once the previous frame had moving content: its plain fit would
                # only wander (up to 30 iterations) before the gate sent it to the weighted one.
                m, it, corr, _ = self._rounds(lvl, img, m, max_it, eps, None, rounds)
                total_it += it
                if init is not None and corr < self.retry_below:
                    m, corr, it = self._or_from_scratch(lvl, img, pyr, m, corr, max_it, eps, rounds)
                    total_it += it
                weighted = self._outlier_fraction(lvl) > OUTLIER_GATE
                self._moving_seen = weighted
                _rescale(m, 2.0, self.projective)
                continue
            if not weighted:
                m, it, corr = self._plain(lvl, img, m, max_it, eps)
                total_it += it
                asked = self.robust and li in (0, n - 1)
                gate = self._outlier_fraction(lvl) if asked else 0.0
                if li == 0:
                    outliers = gate
                if not asked or gate <= OUTLIER_GATE:
                    if li > 0:
                        _rescale(m, 2.0, self.projective)
                    continue
                weighted = True
                self._moving_seen = True
                w = self._weights(lvl, lvl.err_buf, self._last_bad)
            else:
                w = None  # from the first residual at this level
            m, it, corr, w = self._rounds(lvl, img, m, max_it, eps, w, rounds)
            total_it += it
            if li == n - 1 and init is not None and corr < self.retry_below:
                m, corr, it = self._or_from_scratch(lvl, img, pyr, m, corr, max_it, eps, rounds)
                total_it += it
            if li == 0:
                down = w.down
                self.last_weights = w.w
                outliers = self._outlier_fraction(lvl)
            if li > 0:
                _rescale(m, 2.0, self.projective)
        full = self.to_full(m)
        if self.projective:
            c = np.array([*self.full_center, 1.0])
            d = project(full, c[:, None])[:, 0] - self.full_center
        else:
            d = full[:2, 2] - (np.eye(2) - full[:2, :2]) @ self.full_center
        dx, dy = float(d[0]), float(d[1])
        rot = math.degrees(math.atan2(full[1, 0], full[0, 0]))
        return AlignResult(matrix=(full if self.projective else full[:2]).copy(), correlation=corr,
                           iterations=total_it, shift_px=math.hypot(dx, dy), rotation_deg=rot, seed=m,
                           downweighted_fraction=down, outlier_fraction=outliers, model=self.model,
                           shift_xy_px=(dx, dy))

    # --- one level's fit ------------------------------------------------------------------
    def _or_from_scratch(self, lvl: _Level, img: np.ndarray, pyr: list[np.ndarray], m: np.ndarray, corr: float,
                         max_it: int, eps: float, rounds: int) -> tuple[np.ndarray, float, int]:
        """With moving content, a seed (the previous frames' motion carried on) can start the
        coarsest fit in a wrong valley; the coarsest level is also fitted from phase correlation
        alone, and the better match kept. Measured: a pitching 540p burst, half of it moving,
        went 8.7 px off at frame 2 from its seed (and the seeds after it further), 0.03 px from
        phase correlation. The coarsest level is small: the second fit costs ~1 ms at 1080p."""
        alt = np.eye(3)
        alt[:2, 2] = self._phase_shift(pyr[-1])
        alt, it, alt_corr, _ = self._rounds(lvl, img, alt, max_it, eps, None, rounds)
        return (alt, alt_corr, it) if alt_corr > corr else (m, corr, it)

    def _phase_shift(self, img: np.ndarray) -> tuple[float, float]:
        """Translation of the coarsest level by phase correlation; with a box, of the box and a
        margin half its size around it only (else the background's motion would answer)."""
        ref = self.pyramid_refs[-1]
        box = self._rois[-1]
        if box is not None:
            h, w = ref.shape
            mx, my = (box[2] - box[0]) // 2 + 2, (box[3] - box[1]) // 2 + 2
            x0, y0, x1, y1 = max(0, box[0] - mx), max(0, box[1] - my), min(w, box[2] + mx), min(h, box[3] + my)
            ref, img = ref[y0:y1, x0:x1], img[y0:y1, x0:x1]
        (dx, dy), _ = cv2.phaseCorrelate(ref.astype(np.float64), img.astype(np.float64))
        # Along stripes (the aperture problem) nothing pins the shift, and phase correlation's answer
        # there is arbitrary (measured: 116 px on 240 rows): start from none along an axis whose
        # points have almost no gradient across it; the fit's ridge then keeps it (see _ridged).
        gxx, gyy = self.levels[-1].hessian[0, 0], self.levels[-1].hessian[1, 1]
        if gyy < APERTURE_RATIO * gxx:
            dy = 0.0
        if gxx < APERTURE_RATIO * gyy:
            dx = 0.0
        return dx, dy

    def _rounds(self, lvl: _Level, img: np.ndarray, m: np.ndarray, max_it: int, eps: float,
                w: _Weights | None, rounds: int):
        """Weighted fits, reweighting after each, up to ``rounds`` times; stops early once a
        round moved the estimate by less than ROUND_TOL_PX at the points' corners."""
        total = 0
        for r in range(rounds + 1):
            before = lvl.to_pixels(m)
            m, it, corr, w = self._weighted(lvl, img, m, max_it, eps, w)
            total += it
            if r == rounds:
                break
            moved = np.abs(project(lvl.to_pixels(m), lvl.bbox) - project(before, lvl.bbox)).max()
            if r > 0 and moved < ROUND_TOL_PX:
                break
            w = self._weights(lvl, lvl.err_buf, self._last_bad)
        return m, total, corr, w

    def _plain(self, lvl: _Level, img: np.ndarray, m: np.ndarray, max_it: int, eps: float):
        """Least squares with the precomputed Hessian; leaves the last residual in ``lvl.err_buf``.

        Steps overshoot by a steady share (measured on noisy frames: each the last's -0.2 to
        -0.35 times), so once two steps show the rate, the rest of the series is added at once
        and the fit stops when what it would still add is below ``eps`` (see ``_tail``)."""
        it = 0
        self._last_bad = None
        err = lvl.err_buf
        prev = None
        for _ in range(max_it):
            it += 1
            mp = lvl.to_pixels(m)
            v = lvl.sample(img, mp)
            hess, rmu, rsig, nv = lvl.hessian_ridged, lvl.ref_mean, lvl.ref_std, lvl.n
            bad = None if lvl.corners_inside(mp) else np.flatnonzero(np.isnan(v))
            if bad is not None and not bad.size:
                bad = None
            if bad is None:
                # Photometric normalisation (gain and offset changes must not look like motion) taken
                # into the gradient: J^T e = gain J^T v + offset J^T 1 - J^T ref, with J^T v and the sum
                # of v from one product, and J^T 1, J^T ref made once (equal to rounding, 1e-6 px):
                # no residual pass per iteration, only after the last.
                jv = lvl.sd1_t @ v
                mu = float(jv[-1]) / nv
                sig = math.sqrt(max(float(np.dot(v, v)) / nv - mu * mu, 0.0)) + 1e-12
                gain = rsig / sig
                g = jv[:-1] * gain + ((rmu - mu * gain) * lvl.jt_one - lvl.jt_ref)
            else:
                # Points mapped outside the frame drop out. Their share is taken off the
                # precomputed sums rather than compacting every array: cheap when few are out.
                nv = lvl.n - bad.size
                if nv < 0.3 * lvl.n:
                    raise AlignmentError("divergence", "the estimate left the frame (less than 30% overlap)")
                v[bad] = 0.0
                sdb, refb = lvl.sd[bad], lvl.ref[bad].astype(np.float64)
                hess = _ridged(lvl.hessian - (sdb.T @ sdb).astype(np.float64))
                rmu = (lvl.ref_sum - refb.sum()) / nv
                rsig = math.sqrt(max((lvl.ref_sq - float(refb @ refb)) / nv - rmu * rmu, 0.0)) + 1e-12
                # (cv2's sum accumulates in double; addWeighted makes the residual in one pass.)
                mu = cv2.sumElems(v)[0] / nv
                sig = math.sqrt(max(float(np.dot(v, v)) / nv - mu * mu, 0.0)) + 1e-12
                gain = rsig / sig
                cv2.addWeighted(v.reshape(-1, 1), gain, lvl.ref.reshape(-1, 1), -1.0, rmu - mu * gain,
                                dst=err.reshape(-1, 1))
                err[bad] = 0.0
                g = lvl.sd_t @ err
            self._last_bad = bad
            dp = self._solve(hess, g)
            step = self._step(dp, lvl)
            tail = self._tail(dp, prev, lvl) if prev is not None and step >= eps else None
            if tail is not None and step * abs(tail) < eps:
                m = self._update(m, [x * (1.0 + tail) for x in dp], lvl)
                break
            m = self._update(m, dp, lvl)
            if step < eps:
                break
            prev = dp
        if it and bad is None:  # the last residual, for its match and for the gate and weights after
            cv2.addWeighted(v.reshape(-1, 1), gain, lvl.ref.reshape(-1, 1), -1.0, rmu - mu * gain, dst=err.reshape(-1, 1))
        # Only the last residual's match is returned, so it is taken once.
        corr = 1.0 - float(np.dot(err, err)) / nv / (2 * rsig * rsig) if it else 0.0
        return m, it, corr

    def _weighted(self, lvl: _Level, img: np.ndarray, m: np.ndarray, max_it: int, eps: float,
                  w: _Weights | None):
        """Weighted least squares (weights fixed for the round); ``w`` None: from the first residual."""
        it = 0
        ref, tmp, err = lvl.ref, lvl.tmp_buf, lvl.err_buf
        ref2, err2 = ref.reshape(-1, 1), err.reshape(-1, 1)
        for _ in range(max_it):
            it += 1
            mp = lvl.to_pixels(m)
            v = lvl.sample(img, mp)
            bad = None if lvl.corners_inside(mp) else np.flatnonzero(np.isnan(v))
            if bad is not None and bad.size:
                if lvl.n - bad.size < 0.3 * lvl.n:
                    raise AlignmentError("divergence", "the estimate left the frame (less than 30% overlap)")
                v[bad] = 0.0
            else:
                bad = None
            self._last_bad = bad
            v2 = v.reshape(-1, 1)
            if w is None:
                # The first residual at this level, normalised without weights, picks them.
                nv = lvl.n - (0 if bad is None else bad.size)
                refs = lvl.ref_sum - (0.0 if bad is None else float(ref[bad].sum(dtype=np.float64)))
                refq = lvl.ref_sq - (0.0 if bad is None else float(np.dot(ref[bad], ref[bad])))
                rmu = refs / nv
                rsig = math.sqrt(max(refq / nv - rmu * rmu, 0.0)) + 1e-12
                mu = float(v.sum(dtype=np.float64)) / nv
                sig = math.sqrt(max(float(np.dot(v, v)) / nv - mu * mu, 0.0)) + 1e-12
                cv2.addWeighted(v2, rsig / sig, ref2, -1.0, rmu - mu * rsig / sig, dst=err2)
                if bad is not None:
                    err[bad] = 0.0
                w = self._weights(lvl, err, bad)
            if w.wsum <= 0.0:
                # A flat, quantised patch (a blown-out window): its residuals are nearly all exactly 0,
                # so their robust sigma is 0 and every other point is an outlier; nothing is left to fit.
                raise AlignmentError("low_correlation", "every registration point was weighed out as moving "
                                     "content (a flat or clipped area?); register on a part with texture "
                                     "(a larger --align-to subject box)")
            hess, wsum, rs, rq = w.hess_ridged, w.wsum, w.rsum, w.rsq
            if bad is not None:
                # Points that left the frame since the weights were set drop out of the sums.
                wb = w.w[bad]
                sdb, refb = lvl.sd[bad], ref[bad]
                hess = _ridged(w.hess - ((sdb * wb[:, None]).T @ sdb).astype(np.float64))
                wsum -= float(wb.sum(dtype=np.float64))
                rs -= float(np.dot(wb, refb))
                rq -= float(np.dot(wb * refb, refb))
                if wsum <= 1e-6 * w.wsum:
                    raise AlignmentError("divergence", "the estimate left the frame (no weighted overlap)")
            rmu = rs / wsum
            rsig = math.sqrt(max(rq / wsum - rmu * rmu, 0.0)) + 1e-12
            np.multiply(w.w, v, out=tmp)
            mu = float(np.dot(w.w, v)) / wsum
            sig = math.sqrt(max(float(np.dot(tmp, v)) / wsum - mu * mu, 0.0)) + 1e-12
            gain = rsig / sig
            cv2.addWeighted(v2, gain, ref2, -1.0, rmu - mu * gain, dst=err2)  # err = gain v + offset - ref
            if bad is not None:
                err[bad] = 0.0
            np.multiply(w.w, err, out=tmp)
            dp = self._solve(hess, lvl.sd_t @ tmp)
            m = self._update(m, dp, lvl)
            if self._step(dp, lvl) < eps:
                break
        # The last residual's weighted match, taken once (tmp still holds w * err of it).
        corr = 1.0 - float(np.dot(tmp, err)) / wsum / (2 * rsig * rsig) if it else 0.0
        return m, it, corr, w

    def _quantised(self, lvl: _Level, err: np.ndarray, bad: np.ndarray | None) -> np.ndarray:
        """|residual| / (TUKEY_C x robust sigma) in 255 steps (uint8, 255 at and beyond)."""
        valid = err if bad is None else np.delete(err, bad)
        sigma = _robust_sigma(valid, lvl.sub)
        if not GRAD_PX:
            return cv2.convertScaleAbs(err.reshape(-1, 1), dst=lvl.q_buf, alpha=255.0 / (TUKEY_C * sigma))
        # A residual is judged against what a correct fit would still leave there: the noise, plus
        # a fraction of a pixel's misfit (interpolation, blur, the fit's own error) times the
        # local gradient. Else a frame with flat parts (a white table) calls all its texture
        # moving (measured: 86 % of a real kitchen clip, and the fit then stood still).
        den = np.add(lvl.grad2_px, np.float32(sigma * sigma), out=lvl.tmp_buf)
        np.sqrt(den, out=den)
        z = np.abs(err)
        z /= den
        return cv2.convertScaleAbs(z.reshape(-1, 1), dst=lvl.q_buf, alpha=255.0 / TUKEY_C)

    def _weights(self, lvl: _Level, err: np.ndarray, bad: np.ndarray | None) -> _Weights:
        """Robust weights of a residual (Tukey's, times the blob term), and the weighted Hessian
        and reference sums they give. Done on the residual quantised to 8 bits, through lookup
        tables: a few fast passes instead of a dozen float ones."""
        q = self._quantised(lvl, err, bad)
        _, flags = cv2.threshold(q, _CLUSTER_Q, 255, cv2.THRESH_BINARY)
        share = lvl.fill_islands(lvl.neighbourhood_share(flags))
        w = cv2.multiply(cv2.LUT(q, _TUKEY_LUT), cv2.LUT(share, _BLOB_LUT)).reshape(-1)
        if bad is not None:
            w[bad] = 0.0
        s = lvl.hsub
        hess = ((lvl.sd_t_h * w[::s]) @ lvl.sd_t_h.T).astype(np.float64) * s
        wr = np.multiply(w, lvl.ref, out=lvl.tmp_buf)
        nvalid = lvl.n - (0 if bad is None else bad.size)
        down = (np.count_nonzero(w < 0.5) - (0 if bad is None else bad.size)) / max(1, nvalid)
        return _Weights(w, float(np.sum(w, dtype=np.float64)), hess, float(np.sum(wr, dtype=np.float64)),
                        float(np.dot(wr, lvl.ref)), float(down), _ridged(hess))

    def _outlier_fraction(self, lvl: _Level) -> float:
        """Share of the last residual's points that sit in outlier blobs. A large level is judged
        on every other point each way (a quarter of the work on the path every static frame takes;
        blobs worth a refit are far larger than that grid)."""
        err, bad = lvl.err_buf, self._last_bad
        if lvl.rect is None or lvl.n < 20000:
            q = self._quantised(lvl, err, bad)
            _, flags = cv2.threshold(q, _GATE_Q, 255, cv2.THRESH_BINARY)
            share = lvl.neighbourhood_share(flags)
            return float(np.count_nonzero(share > _GATE_SHARE_Q)) / lvl.n
        _, _, w, h = lvl.rect
        sigma = _robust_sigma(err if bad is None else np.delete(err, bad), lvl.sub)
        z, den = lvl.grid_bufs  # the same float32 operations as _quantised, in place
        np.add(lvl.grad2_px_grid, np.float32(sigma * sigma), out=den)
        np.sqrt(den, out=den)
        np.abs(err.reshape(h, w)[::2, ::2], out=z)
        z /= den
        q = cv2.convertScaleAbs(z, alpha=255.0 / TUKEY_C)
        _, flags = cv2.threshold(q, _GATE_Q, 255, cv2.THRESH_BINARY)
        k = max(3, lvl.ksize[0] // 2) | 1
        share = cv2.blur(flags, (k, k), borderType=cv2.BORDER_REFLECT)
        return float(np.count_nonzero(share > _GATE_SHARE_Q)) / share.size

    @staticmethod
    def _solve(hess_ridged: np.ndarray, g: np.ndarray) -> list[float]:
        """The Gauss-Newton step (``hess_ridged`` from ``_ridged``), as Python floats. A float32
        ``g`` is widened to float64 by the solve itself (exactly, as an astype would)."""
        return np.linalg.solve(hess_ridged, g).tolist()

    def _update(self, m: np.ndarray, dp: list[float], lvl: _Level) -> np.ndarray:
        # LAPACK's inverse, not a closed form: equal to rounding, but the robust path's 8-bit
        # weights turn a last-bit change into a visibly different fit (measured on a pan: 0.02 px).
        m = m @ np.linalg.inv(_delta_matrix(dp, self.model, lvl.persp_scale))
        if self.projective:
            m /= m[2, 2]
        if not math.isfinite(sum(m.ravel().tolist())):  # a NaN or inf anywhere makes the sum so
            raise AlignmentError("divergence", "the estimate did not converge (non-finite)")
        return m

    @staticmethod
    def _tail(dp: list[float], prev: list[float], lvl: _Level) -> float | None:
        """What the steps after ``dp`` add, as a multiple of it, if the last two show a steady rate.

        Gauss-Newton near its answer steps by a steady ratio ``r`` of the last step (here negative:
        it overshoots, by what noise and Sobel's smoothing take off the reference's gradients), so
        what is left is ``dp (r + r^2 + ...) = dp r / (1 - r)``. ``r`` is the ratio of ``dp`` to
        ``prev`` along ``prev``, parameters weighed as in ``_step``; None when it is not a steady
        contraction (|r| >= SECANT_MAX): then the fit goes on step by step."""
        k = float(min(lvl.shape))
        num = den = 0.0
        for i, (a, b) in enumerate(zip(dp, prev)):
            w2 = 1.0 if i < 2 else k * k
            num += w2 * a * b
            den += w2 * b * b
        if den <= 0.0:
            return None
        r = num / den
        return r / (1.0 - r) if abs(r) < SECANT_MAX else None

    def _step(self, dp: list[float], lvl: _Level) -> float:
        return abs(dp[0]) + abs(dp[1]) + (abs(dp[2]) * min(lvl.shape) if self.model == EUCLIDEAN else
                                          sum(abs(x) for x in dp[2:]) * min(lvl.shape))

    def residual_ss(self, img_small: np.ndarray, m_centered_small: np.ndarray,
                    weights: np.ndarray | None = None) -> tuple[float, float]:
        """Weighted sum of squared, photometrically normalised residuals at the finest level for
        the map ``m_centered_small`` (any model), and the sum of the weights it used."""
        lvl = self.levels[0]
        v = lvl.sample(img_small, lvl.to_pixels(m_centered_small)).copy()
        w = np.ones(lvl.n, np.float32) if weights is None else weights.astype(np.float32, copy=True)
        out = np.isnan(v)
        v[out] = 0.0
        w[out] = 0.0
        wsum = float(w.sum(dtype=np.float64))
        rmu = float(np.dot(w, lvl.ref)) / wsum
        rsig = math.sqrt(max(float(np.dot(w * lvl.ref, lvl.ref)) / wsum - rmu * rmu, 0.0)) + 1e-12
        mu = float(np.dot(w, v)) / wsum
        sig = math.sqrt(max(float(np.dot(w * v, v)) / wsum - mu * mu, 0.0)) + 1e-12
        err = (v - mu) * np.float32(rsig / sig) + np.float32(rmu) - lvl.ref
        return float(np.dot(w * err, err)), wsum

    def to_full(self, m_centered_small: np.ndarray) -> np.ndarray:
        """Working-scale centred map to full-resolution pixel map (3x3)."""
        mf = m_centered_small.copy()
        mf[:2, 2] *= self.factor
        if self.projective:
            mf[2, :2] /= self.factor
        return _centered_to_pixels(mf, self.full_center)


@dataclass
class _Weights:
    """One round's robust weights and the weighted sums that stay fixed while they do."""

    w: np.ndarray
    wsum: float
    hess: np.ndarray
    rsum: float
    rsq: float
    down: float  # share of valid points with weight < 0.5
    hess_ridged: np.ndarray  # _ridged(hess), the one solved with while no point is out


class AlignmentError(Exception):
    """Registration failed; ``reason`` is a short machine-readable cause."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class NoRegistrationPoints(ValueError):
    """A registration box lies wholly in the band along the edge that registration leaves out."""


def corner_rms_error(est: np.ndarray, true: np.ndarray, shape: tuple[int, int]) -> float:
    """RMS displacement (px) between where two maps (2x3 or 3x3) send the image corners."""
    h, w = shape
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    a = project(est, corners)
    b = project(true, corners)
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=0))))
