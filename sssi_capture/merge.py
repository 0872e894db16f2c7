"""How the aligned frames are merged into one image: the plain mean (the default: in SSSI moving
things are signal), or a per-pixel kappa-sigma rejection of outliers (satellite and plane trails,
cosmic rays, hot pixels that wander with the shake), clipped out or winsorized.

The rejection is incremental and bounded: no frame is kept. Per pixel and channel it holds the
sum (the stacker's own accumulator), the sum of squares, the ``high`` largest samples (4 by default)
and the smallest one; per frame that is one squared accumulate and four min/max passes. At the end, the
mean and spread of each pixel's other samples (all but those extremes) are taken, corrected for
the trimming so that they estimate a Gaussian's mean and sigma without bias, and each extreme
that lies more than ``kappa`` sigma from that mean is dropped (``kappa-sigma``) or replaced by
the bound (``winsorized``). So at most ``high`` high and one low outlier per pixel are removed,
the reference frame's outliers as well as any other's (the test does not depend on frame order),
and a pixel with fewer than ``MIN_FRAMES`` samples (or ``high`` + 4) keeps its plain mean.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

RULES = ("mean", "kappa-sigma", "winsorized")
HIGH = 4  # default of the largest samples kept per pixel: a hot pixel that wanders with the shake
# comes back to the same place in several frames (3-4 of 16 at 5 px of tremor, measured), plus a trail
MIN_FRAMES = 10  # fewer samples: too few to judge, the plain mean is kept


@lru_cache(maxsize=4096)
def _trim_bias(n: int, k_high: int, k_low: int) -> tuple[float, float]:
    """For n standard normal samples with the k_high largest and k_low smallest left out: the
    expected mean of the rest (d) and the expected ratio of its sample sigma to the true one (c).
    Monte Carlo, seeded, so the same n always gives the same figures."""
    rng = np.random.default_rng(n * 31 + k_high * 7 + k_low)
    trials = max(400, 100_000 // n)
    x = np.sort(rng.standard_normal((trials, n)), axis=1)[:, k_low:n - k_high]
    return float(x.mean(axis=1).mean()), float(x.std(axis=1, ddof=1).mean())


def _tables(n_max: int, k_high: int, k_low: int) -> tuple[np.ndarray, np.ndarray]:
    """``_trim_bias`` for every n up to n_max (exact to 64, interpolated on a log grid above)."""
    grid = [n for n in range(max(MIN_FRAMES, k_high + 4), min(n_max, 64) + 1)]
    if n_max > 64:
        grid += sorted({int(round(v)) for v in np.geomspace(64, n_max, 24)} - {64})
    d = np.zeros(n_max + 1, np.float32)
    c = np.ones(n_max + 1, np.float32)
    if grid:
        vals = np.array([_trim_bias(n, k_high, k_low) for n in grid])
        ns = np.arange(n_max + 1)
        d[:] = np.interp(ns, grid, vals[:, 0])
        c[:] = np.interp(ns, grid, vals[:, 1])
    return d, c


class RejectingMerge:
    """Kappa-sigma (``winsorize=False``) or winsorized sigma clipping, incrementally.

    Parameters
    ----------
    shape : tuple
        The aligned frames' shape (HxW or HxWx3).
    dtype : numpy dtype
        The aligned frames' sample type (uint16, or float32).
    kappa : float
        Outliers lie more than ``kappa`` sigma from the mean of a pixel's other samples.
    winsorize : bool
        Replace an outlier by the bound instead of dropping it.
    """

    def __init__(self, shape: tuple[int, ...], dtype, kappa: float = 3.0, winsorize: bool = False,
                 high: int = HIGH):
        self.kappa, self.winsorize, self.k_high = float(kappa), winsorize, int(high)
        self.rule = "winsorized" if winsorize else "kappa-sigma"
        # float64: a float32 sum of squares of bright samples (50,000 squared, summed) rounds by more
        # than a low-noise pixel's variance, which the mean-of-squares formula then loses.
        self.squares = np.zeros(shape, np.float64)
        self.high = [np.zeros(shape, dtype) for _ in range(self.k_high)]  # largest first
        top = np.iinfo(dtype).max if np.dtype(dtype).kind in "ui" else np.finfo(np.float32).max
        self.low = np.full(shape, top, dtype)
        self._scratch = (np.empty(shape, dtype), np.empty(shape, dtype))
        self.frames = 0

    def add(self, aligned: np.ndarray) -> None:
        """One accepted frame, in the reference view (samples outside the frame are 0)."""
        # In strips of ~512 KB per buffer, so that the nine passes over seven buffers run from the
        # cache instead of memory (at 1304x976 RGB: 8-12 against 25 ms per frame, measured).
        rows = max(8, (1 << 19) // max(1, aligned[0].nbytes))
        for y in range(0, aligned.shape[0], rows):
            sl = slice(y, y + rows)
            a = aligned[sl]
            cv2.accumulateSquare(a, self.squares[sl])
            x = a
            for i, hi in enumerate(self.high):
                h = hi[sl]
                if i < self.k_high - 1:  # what this level gives up moves down to the next (two scratch buffers)
                    displaced = cv2.min(h, x, dst=self._scratch[i % 2][sl])
                    cv2.max(h, x, dst=h)
                    x = displaced
                else:
                    cv2.max(h, x, dst=h)
            lo = self.low[sl]
            cv2.min(lo, a, dst=lo)
        self.frames += 1

    def result(self, total: np.ndarray, count: np.ndarray, scale: float, unit: float,
               weight: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
        """The merged image (``scale`` x the kept mean) and what was rejected.

        ``total`` is the plain sum of the frames (the stacker's accumulator), ``count`` how many
        frames cover each pixel; where a frame does not reach, its sample is 0 and the smallest
        sample is not a real one, so low outliers are judged only where every frame reaches.
        ``unit`` is full scale in the samples (sets the smallest sigma: one 16-bit step). ``weight``
        (float32, as ``count``), if given, is what the kept mean divides by instead of ``count``: the
        frames' summed warp weight, which at the borders also counts the share of a sample reaching
        past its frame's edge (see ``IncrementalStacker.coverage_map``)."""
        tables = (_tables(max(self.frames, 1), self.k_high, 1), _tables(max(self.frames, 1), self.k_high, 0))
        img = np.empty(total.shape, np.float32)
        tally = np.zeros(4, np.int64)  # high, low, pixels with any, samples
        rows = max(8, (1 << 18) // max(1, total[0].nbytes))  # strips: the temporaries stay in the cache
        for y in range(0, total.shape[0], rows):
            sl = slice(y, y + rows)
            img[sl], t = self._strip(sl, total[sl], count[sl], np.float32(scale), np.float32(unit / 65535.0), tables,
                                     None if weight is None else weight[sl])
            tally += t
        least = max(MIN_FRAMES, self.k_high + 4)
        stats = {"rule": self.rule, "kappa": self.kappa, "max_high_rejected_per_pixel": self.k_high,
                 "max_low_rejected_per_pixel": 1, "min_frames": least,
                 "samples_rejected": int(tally[0] + tally[1]), "samples_rejected_high": int(tally[0]),
                 "samples_rejected_low": int(tally[1]),
                 "rejected_fraction": round(float(tally[0] + tally[1]) / max(float(tally[3]), 1.0), 6),
                 "pixels_with_rejection": int(tally[2]),
                 "pixels_not_judged": int(np.count_nonzero(count < least))}
        return img, stats

    def _strip(self, sl: slice, total: np.ndarray, count: np.ndarray, scale, floor,
               tables, weight: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`result` on rows ``sl``: the merged rows and (high, low, pixels, samples) counts."""
        colour = total.ndim == 3
        n = count.astype(np.float32)
        full = count == self.frames
        (d_full, c_full), (d_part, c_part) = tables
        idx = np.minimum(count, self.frames).astype(np.intp)
        d = np.where(full, d_full[idx], d_part[idx])
        c = np.where(full, c_full[idx], c_part[idx])
        wn = n if weight is None else weight  # what the kept mean divides by
        if colour:
            n, full, d, c, wn = n[..., None], full[..., None], d[..., None], c[..., None], wn[..., None]
        lo = self.low[sl].astype(np.float32)
        lo_w = full.astype(np.float32)  # 1 where the smallest sample is a real one
        his = [h[sl].astype(np.float32) for h in self.high]
        safe_n = np.maximum(n - self.k_high - lo_w, 2)
        # The variance in float64: mean of squares minus square of the mean cancels most digits.
        lo64, n64 = lo.astype(np.float64), safe_n.astype(np.float64)
        his64 = [h.astype(np.float64) for h in his]
        m_r = (total.astype(np.float64) - sum(his64) - lo64 * lo_w) / n64
        q_r = self.squares[sl] - sum(h * h for h in his64) - lo64 * lo64 * lo_w
        var = np.maximum(q_r / n64 - m_r * m_r, 0) * (n64 / (n64 - 1))
        m_r = m_r.astype(np.float32)
        sigma = np.maximum(np.sqrt(var).astype(np.float32) / c, floor)
        mu = m_r - d * sigma
        judged = n >= max(MIN_FRAMES, self.k_high + 4)
        upper, lower = mu + self.kappa * sigma, mu - self.kappa * sigma
        kept_sum = total.astype(np.float32, copy=True)
        rejected_high = np.zeros(total.shape, np.float32)
        for h in his:
            r = judged & (h > upper)
            kept_sum -= h * r
            rejected_high += r
        r_lo = judged & full & (lo < lower)
        kept_sum -= lo * r_lo
        if self.winsorize:
            kept_sum += rejected_high * upper + r_lo * lower
            kept_n = np.broadcast_to(wn, total.shape)
        else:
            kept_n = wn - rejected_high - r_lo
        out = np.zeros(total.shape, np.float32)
        np.divide(kept_sum, kept_n, out=out, where=(kept_n > 0) & (n > 0))
        out *= scale
        rejected = rejected_high + r_lo
        any_px = rejected.reshape(count.shape + (-1,)).any(axis=-1)
        samples = int(count.sum()) * (total.shape[2] if colour else 1)
        return out, np.array([int(rejected_high.sum()), int(r_lo.sum()), int(np.count_nonzero(any_px)), samples])


def make_merge(rule: str, shape: tuple[int, ...], dtype, kappa: float = 3.0, high: int = HIGH) -> RejectingMerge | None:
    """The merge for ``rule``; None for the plain mean (the stacker's own accumulator is it)."""
    if rule == "mean":
        return None
    if rule not in RULES:
        raise ValueError(f"merge {rule!r}: use one of {', '.join(RULES)}")
    return RejectingMerge(shape, dtype, kappa, winsorize=rule == "winsorized", high=high)
