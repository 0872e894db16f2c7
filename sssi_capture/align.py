"""Coarse-to-fine, gradient-based registration of a frame to the reference.

Inverse-compositional Lucas-Kanade (Baker & Matthews 2004) on a small grey copy:
the reference is fixed (the first frame, never the previous one, so no error
accumulates), so its gradients, Jacobian and Hessian are computed once and every
new frame costs one small warp and one small matrix product per iteration.

Coordinates are taken about the image centre, which makes the translation scale
exactly with an INTER_AREA downsampling by an integer factor, and keeps the
rotation and translation parameters well conditioned.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

EUCLIDEAN = "euclidean"
AFFINE = "affine"


@dataclass
class AlignResult:
    """Where a frame sits relative to the reference.

    ``matrix`` (2x3, full resolution) maps reference pixel coordinates to frame
    pixel coordinates; ``warpAffine(frame, matrix, WARP_INVERSE_MAP)`` brings the
    frame into the reference view.
    """

    matrix: np.ndarray
    correlation: float
    iterations: int
    shift_px: float
    rotation_deg: float
    seed: np.ndarray  # centred working-scale 3x3, to start the next frame's search from
    shift_xy_px: tuple[float, float] = (0.0, 0.0)  # where the reference's centre lands in the frame, minus it


def small_grey(pixels: np.ndarray, factor: int) -> np.ndarray:
    """The cheap way for full-size frames: shrink first (in the integer domain), then go grey."""
    h, w = pixels.shape[0] // factor * factor, pixels.shape[1] // factor * factor
    small = pixels[:h, :w]
    if factor > 1:
        small = cv2.resize(small, (w // factor, h // factor), interpolation=cv2.INTER_AREA)
    if small.ndim == 3:
        small = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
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

    def __init__(self, ref: np.ndarray, model: str, border: int, max_points: int | None = None):
        self.shape = ref.shape
        h, w = ref.shape
        self.center = np.array([(w - 1) / 2, (h - 1) / 2])
        gx = cv2.Sobel(ref, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
        gy = cv2.Sobel(ref, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
        # A border band is left out so that small shifts never read outside the frame.
        inner = np.zeros((h, w), bool)
        inner[border:h - border, border:w - border] = True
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
            self.rect = (border, border, w - 2 * border, h - 2 * border)
        self.px = xs.astype(np.float32)
        self.py = ys.astype(np.float32)
        self.bbox = np.array([[xs.min(), ys.min(), 1], [xs.max(), ys.min(), 1], [xs.min(), ys.max(), 1],
                              [xs.max(), ys.max(), 1]], float).T
        gxs, gys = gx[ys, xs], gy[ys, xs]
        xx, yy = self.px - self.center[0], self.py - self.center[1]
        if model == EUCLIDEAN:
            sd = np.stack([gxs, gys, -yy * gxs + xx * gys], axis=1)
        else:
            sd = np.stack([gxs, gys, xx * gxs, yy * gxs, xx * gys, yy * gys], axis=1)
        self.sd = np.ascontiguousarray(sd, dtype=np.float32)
        self.sd_t = np.ascontiguousarray(self.sd.T)
        self.ref = ref[ys, xs].astype(np.float32)
        self.ref_mean = float(self.ref.mean())
        self.ref_std = float(self.ref.std()) + 1e-12
        self.ref_sum = float(self.ref.sum(dtype=np.float64))
        self.ref_sq = float(np.dot(self.ref.astype(np.float64), self.ref))
        self.hessian = (self.sd.T @ self.sd).astype(np.float64)
        self.n = self.ref.size
        # Per-iteration scratch, so the hot loop allocates nothing.
        self.err_buf = np.empty(self.n, np.float32)
        if self.rect is None:  # a point subset is sampled through coordinate maps (remap)
            # remap's maps are at most 32767 wide, so the point list is laid out in rows of 1024.
            self._rows = -(-self.n // 1024)
            pad = self._rows * 1024 - self.n
            self._px = np.concatenate([self.px, np.full(pad, self.px[0], np.float32)])
            self._py = np.concatenate([self.py, np.full(pad, self.py[0], np.float32)])
            self.map_x = np.empty(self._rows * 1024, np.float32)
            self.map_y = np.empty(self._rows * 1024, np.float32)

    def sample(self, img: np.ndarray, mp: np.ndarray) -> np.ndarray:
        """``img`` at the reference points mapped through the 2x3 pixel map ``mp`` (NaN outside)."""
        if self.rect is not None:
            x0, y0, w, h = self.rect
            m = np.array([[mp[0, 0], mp[0, 1], mp[0, 0] * x0 + mp[0, 1] * y0 + mp[0, 2]],
                          [mp[1, 0], mp[1, 1], mp[1, 0] * x0 + mp[1, 1] * y0 + mp[1, 2]]])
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


def _delta_matrix(dp: np.ndarray, model: str) -> np.ndarray:
    m = np.eye(3)
    if model == EUCLIDEAN:
        c, s = math.cos(dp[2]), math.sin(dp[2])
        m[:2, :2] = [[c, -s], [s, c]]
        m[:2, 2] = dp[:2]
    else:
        m[0, :] = [1 + dp[2], dp[3], dp[0]]
        m[1, :] = [dp[4], 1 + dp[5], dp[1]]
    return m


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
    model : {"euclidean", "affine"}
    levels : int
        Pyramid levels above the working scale (each halves the size).
    max_shift_px : float
        Search range at full resolution; beyond it the frame is rejected.
    """

    def __init__(self, reference_small: np.ndarray, factor: int, full_shape: tuple[int, int],
                 model: str = EUCLIDEAN, levels: int | None = None, max_shift_px: float | None = None,
                 iterations: tuple[int, int] = (30, 10), eps: float = 1e-2, eps_coarse: float = 0.1,
                 max_points: int | None = None):
        if model not in (EUCLIDEAN, AFFINE):
            raise ValueError(f"alignment model {model!r} unknown; use 'euclidean' or 'affine'")
        self.model = model
        self.factor = factor
        self.full_shape = full_shape
        h, w = reference_small.shape
        if levels is None:
            levels = max(0, int(math.floor(math.log2(min(h, w) / 40))))
        self.max_shift_px = max_shift_px if max_shift_px is not None else 0.25 * min(full_shape)
        self.iterations = iterations
        self.eps = eps
        self.eps_coarse = eps_coarse
        pyr = [reference_small.astype(np.float32)]
        for _ in range(levels):
            ph, pw = pyr[-1].shape[0] // 2 * 2, pyr[-1].shape[1] // 2 * 2
            pyr.append(cv2.resize(pyr[-1][:ph, :pw], (pw // 2, ph // 2), interpolation=cv2.INTER_AREA))
        self.pyramid_refs = pyr
        self.levels = [_Level(r, model, border=max(2, min(r.shape) // 40), max_points=max_points) for r in pyr]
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
        if init is None:
            # Coarsest level: phase correlation gives the translation to start from.
            (dx, dy), _ = cv2.phaseCorrelate(self.pyramid_refs[-1].astype(np.float64), pyr[-1].astype(np.float64))
            m[:2, 2] = [dx, dy]
        total_it = 0
        corr = 0.0
        for li in range(n - 1, -1, -1):
            lvl = self.levels[li]
            img = pyr[li]
            max_it = self.iterations[0] if li == n - 1 else self.iterations[1]
            for _ in range(max_it):
                total_it += 1
                mp = _centered_to_pixels(m, lvl.center)
                v = lvl.sample(img, mp)
                hess, rmu, rsig, nv, err = lvl.hessian, lvl.ref_mean, lvl.ref_std, lvl.n, lvl.err_buf
                inside = mp[:2] @ lvl.bbox
                fully_inside = (inside.min() >= 0 and inside[0].max() <= lvl.shape[1] - 1
                                and inside[1].max() <= lvl.shape[0] - 1)
                bad = None if fully_inside else np.flatnonzero(np.isnan(v))
                if bad is not None and bad.size:
                    # Points mapped outside the frame drop out. Their share is taken off the
                    # precomputed sums rather than compacting every array: cheap when few are out.
                    nv = lvl.n - bad.size
                    if nv < 0.3 * lvl.n:
                        raise AlignmentError("divergence", "the estimate left the frame (less than 30% overlap)")
                    v[bad] = 0.0
                    sdb, refb = lvl.sd[bad], lvl.ref[bad].astype(np.float64)
                    hess = hess - (sdb.T @ sdb).astype(np.float64)
                    rmu = (lvl.ref_sum - refb.sum()) / nv
                    rsig = math.sqrt(max((lvl.ref_sq - float(refb @ refb)) / nv - rmu * rmu, 0.0)) + 1e-12
                # Photometric normalisation: gain and offset changes must not look like motion.
                mu = float(v.sum(dtype=np.float64)) / nv
                sig = math.sqrt(max(float(np.dot(v, v)) / nv - mu * mu, 0.0)) + 1e-12
                gain = rsig / sig
                np.multiply(v, gain, out=err)
                err += rmu - mu * gain
                err -= lvl.ref
                if bad is not None and bad.size:
                    err[bad] = 0.0
                corr = 1.0 - float(np.dot(err, err)) / nv / (2 * rsig * rsig)
                # Relative Tikhonov term: an aperture-problem scene (a ramp, stripes) has a singular
                # Hessian; this picks the smallest update instead of failing.
                ridge = 1e-6 * float(np.trace(hess)) / hess.shape[0] + 1e-12
                dp = np.linalg.solve(hess + ridge * np.eye(hess.shape[0]), (lvl.sd_t @ err).astype(np.float64))
                m = m @ np.linalg.inv(_delta_matrix(dp, self.model))
                if not np.all(np.isfinite(m)):
                    raise AlignmentError("divergence", "the estimate did not converge (non-finite)")
                step = abs(dp[0]) + abs(dp[1]) + (abs(dp[2]) * min(lvl.shape) if self.model == EUCLIDEAN else
                                                  np.abs(dp[2:]).sum() * min(lvl.shape))
                if step < (self.eps if li == 0 else self.eps_coarse):
                    break
            if li > 0:
                m[:2, 2] *= 2.0
        full = self.to_full(m)
        dx, dy = (float(v) for v in full[:2, 2] - (np.eye(2) - full[:2, :2]) @ self.full_center)
        rot = math.degrees(math.atan2(full[1, 0], full[0, 0]))
        return AlignResult(matrix=full[:2].copy(), correlation=corr, iterations=total_it,
                           shift_px=math.hypot(dx, dy), rotation_deg=rot, seed=m, shift_xy_px=(dx, dy))

    def to_full(self, m_centered_small: np.ndarray) -> np.ndarray:
        """Working-scale centred map to full-resolution pixel map (3x3)."""
        mf = m_centered_small.copy()
        mf[:2, 2] *= self.factor
        return _centered_to_pixels(mf, self.full_center)


class AlignmentError(Exception):
    """Registration failed; ``reason`` is a short machine-readable cause."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def corner_rms_error(est: np.ndarray, true: np.ndarray, shape: tuple[int, int]) -> float:
    """RMS displacement (px) between where two maps send the image corners."""
    h, w = shape
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    a = np.asarray(est, float)[:2] @ corners
    b = np.asarray(true, float)[:2] @ corners
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=0))))
