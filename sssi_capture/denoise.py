"""Low light past the plain sum: a final filter set by the noise the burst itself measured.

For a static scene the plain mean of aligned frames is already the best temporal merge (every
frame is an equally good look at the same pixel), so what is left is spatial: the mean still
carries noise of variance sigma^2(mu) / n, and in low light that is large against the
scene's fine detail. Here:

1. :class:`NoiseMeter` watches the first 16 aligned frames as they are stacked (an observer
   beside the blur fill) and keeps the sum and sum of squares of a fixed sparse sample of pixels
   (at most 65 k, whatever the frame size: one strided view per frame, ~1-2 ms at 1080p RGB).
2. At shutter close :func:`fit_noise_model` fits the sensor's noise model, per channel,
   var(mu) = gain * mu + read_var (photon plus read noise, 1.0 = full scale), from those
   pixels' temporal means and variances: binned lower quartiles, so pixels that moved (huge
   variance) count for almost nothing.
3. :func:`wiener_dct` filters the final image: overlapping 8x8 DCT tiles (two grids), each
   coefficient kept by the empirical Wiener gain max(c^2 - s^2, 0) / c^2, where s^2 is the
   tile's noise variance from the model at the tile's mean, divided by how many frames
   covered it. The strength ramps with the tile's signal-to-noise ratio: full below
   ``snr_full``, nothing above ``snr_none``, so a well-lit scene is left as it was.
   Two things on top of the coefficient-wise gain, both worked out per tile before it:

   - a *flat-tile gate*: a coefficient-wise Wiener keeps about a third of pure noise's
     coefficients (those that happen to exceed s^2), which is what is left in a page's blank
     paper. A tile whose AC energy is at most ``gate_flat`` (1.3) times what noise alone gives
     loses all its AC; from there to ``gate_open`` (2.5) times, the noise taken off is divided
     by a 0-1 ramp; above it the tile is filtered as before.
   - *weighted aggregation* of the two grids (BM3D's weights, 1 / the tile's sum of squared
     gains), so a pixel next to a stroke takes most from the tile that kept least noise. The sum
     is estimated from the tile's energy (all its AC coefficients at their mean energy), which
     lets the weight go into the gains at no extra pass.

   Against the plain mean (``bench/bench_denoise.py --quick``, 480x360, 10 frames): dim text page
   (40 e- full scale) +0.98 -> +1.87 dB, dim static rich texture (150 e-) +2.56 -> +2.58 dB, bright
   textured scene 0.00 dB (untouched). Tried and not kept (same bench, on top of the gate and
   weights unless said): a second Wiener pass from a pilot estimate (BM3D's step 2) +0.35 dB on
   the static scene but -0.1 dB on the text page, ~1.5x the time; 4 grid shifts +0.1-0.15 dB
   for 2x the time; a Kaiser window on aggregation +0.1 dB static, 0 text; a per-frequency noise
   spectrum (the warp's interpolation colours the noise), without the gate: -0.3 dB static, 0 text.
   The columns' DCT is one batched 8 x 8 product per row of tiles (no transposes), which pays for
   the additions: the close time is about what it was before them (``bench_denoise.py``).

``off`` (the default) builds nothing: no observer, no filter, no cost.
"""
from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .frames import AlignedFrame

class DenoiseConfig(BaseModel):
    """Tuning of the final noise-aware filter (``--denoise auto``)."""

    model_config = ConfigDict(extra="forbid")

    snr_full: float = Field(20.0, gt=0, description="tile SNR of the mean (mean / noise std) at or below which "
                            "the filter works at full strength")
    snr_none: float = Field(60.0, gt=0, description="tile SNR at or above which the tile is left unchanged")
    sample_px: int = Field(65536, ge=1024, le=4_000_000, description="pixels sampled per frame to measure the noise")
    meter_frames: int = Field(16, ge=2, le=100_000, description="frames measured (the first ones); after them the "
                              "meter costs nothing per frame")
    min_frames: int = Field(3, ge=2, description="fewer frames measured: not applied (no noise estimate)")
    over_subtract: float = Field(1.0, gt=0, le=4, description="noise power taken off each DCT coefficient, "
                                 "in units of the measured noise")
    gate_flat: float = Field(1.3, ge=0, description="a tile whose AC energy is at most this many times what "
                             "noise alone gives is flat: all its AC goes")
    gate_open: float = Field(2.5, gt=0, description="a tile with at least this many times the noise's AC energy "
                             "is filtered coefficient by coefficient only; between the two, a ramp")
    weighted: bool = Field(True, description="aggregate the tile grids with weights 1 / (the tile's sum of "
                           "squared gains), as BM3D does; false: their plain average")
    threads: int = Field(2, ge=1, le=64, description="threads filtering bands at close")
    band_px: int = Field(1_000_000, ge=4096, description="pixels filtered at a time, in bands of whole rows (a "
                         "band's temporaries stay in cache; 24 MP in one piece is ~1.6x slower)")

    @model_validator(mode="after")
    def _check(self) -> "DenoiseConfig":
        if self.snr_none <= self.snr_full:
            raise ValueError(f"snr_none ({self.snr_none}) must be above snr_full ({self.snr_full})")
        if self.gate_open <= self.gate_flat:
            raise ValueError(f"gate_open ({self.gate_open}) must be above gate_flat ({self.gate_flat})")
        return self


class NoiseMeter:
    """Observer of the aligned frames: sum and sum of squares over a sparse pixel sample.

    Parameters
    ----------
    sample_px : int
        At most this many pixels sampled per frame (a regular strided grid).
    max_frames : int
        Frames measured; later ones are not looked at.
    """

    def __init__(self, sample_px: int = 65536, max_frames: int = 16):
        self.sample_px = sample_px
        self.max_frames = max_frames
        self.n = 0
        self._stride: int | None = None
        self._s1: np.ndarray | None = None
        self._s2: np.ndarray | None = None
        self.unit = 1.0

    def observe(self, frame: AlignedFrame) -> None:
        if self.n >= self.max_frames:
            return
        img = frame.image
        if self._stride is None:
            h, w = img.shape[:2]
            self._stride = max(1, math.ceil(math.sqrt(h * w / self.sample_px)))
            self.unit = frame.unit
        s = self._stride
        x = img[s // 2::s, s // 2::s].astype(np.float64)  # a strided view: only the sample is touched
        if self._s1 is None:
            self._s1, self._s2 = x.copy(), x * x
        else:
            self._s1 += x
            self._s2 += x * x
        self.n += 1

    def samples(self, count: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """(mean, unbiased variance) per sampled pixel and channel, in units of full scale (1.0),
        each (N, C); None with fewer than two frames. With the stack's ``count`` map, only the
        pixels every frame covered (the warped-in border holds no data)."""
        if self.n < 2:
            return None
        n = self.n
        ok = np.ones(self._s1.shape[:2], bool)
        if count is not None:
            s = self._stride
            ok = count[s // 2::s, s // 2::s] >= count.max()
        s1 = self._s1[ok].reshape(-1, 1 if self._s1.ndim == 2 else self._s1.shape[2]) / self.unit
        s2 = self._s2[ok].reshape(s1.shape) / self.unit ** 2
        mean = s1 / n
        var = np.maximum(s2 / n - mean * mean, 0.0) * (n / (n - 1))
        return mean, var


def fit_noise_model(mean: np.ndarray, var: np.ndarray, n_frames: int, bins: int = 24) -> list[tuple[float, float]]:
    """Per channel, (gain, read_var) of var(mu) = gain * mu + read_var for one frame.

    Binned by mean (equal-count bins), each bin's lower quartile of the variance, divided by the
    lower quartile of a chi-square with n - 1 degrees of freedom over its mean (Wilson-Hilferty),
    so that it estimates the mean; then a least-squares line through the bins, both terms kept
    non-negative. Pixels that moved only ever add variance, so a low quantile lets them count for
    almost nothing (15 % of them move it by ~2 %, where the median moves by ~10 %)."""
    k = max(n_frames - 1, 1)
    q = 0.25
    q_over_mean = (1 - 2 / (9 * k) - 0.6745 * math.sqrt(2 / (9 * k))) ** 3  # chi2_k(q) / k
    out = []
    for c in range(mean.shape[1]):
        m, v = mean[:, c], var[:, c]
        keep = m < 0.98  # clipped highlights have no noise
        m, v = m[keep], v[keep]
        if m.size < 4 * bins:
            out.append((0.0, float(np.quantile(v, q)) / q_over_mean if v.size else 0.0))
            continue
        per = m.size // bins
        order = np.argsort(m)[:per * bins].reshape(bins, per)  # equal-count bins along the mean
        mu_b = m[order].mean(axis=1)
        var_b = np.quantile(v[order], q, axis=1) / q_over_mean
        if mu_b.size >= 2 and np.ptp(mu_b) > 0:
            a, b0 = np.polyfit(mu_b, var_b, 1)
            if a < 0:
                a, b0 = 0.0, float(np.median(var_b))
            elif b0 < 0:
                a, b0 = float(np.sum(mu_b * var_b) / np.sum(mu_b * mu_b)), 0.0
        else:
            a, b0 = 0.0, float(np.median(var_b)) if var_b.size else 0.0
        out.append((float(a), float(b0)))
    return out


def _rows_dct(x: np.ndarray, inverse: bool = False) -> np.ndarray:
    """1-D DCT (orthonormal) of every run of 8 along the rows of ``x`` (width a multiple of 8):
    OpenCV's, about 10x faster than a (N, 8) x (8, 8) product in numpy."""
    flags = cv2.DCT_ROWS | (cv2.DCT_INVERSE if inverse else 0)
    return cv2.dct(np.ascontiguousarray(x).reshape(-1, 8), flags=flags).reshape(x.shape)


# The orthonormal 8-point DCT-II as a matrix: column j is the transform of the unit vector e_j.
_DCT8 = np.stack([cv2.dct(np.eye(8, dtype=np.float32)[:, j:j + 1]).ravel() for j in range(8)], axis=1)
_IDCT8 = np.ascontiguousarray(_DCT8.T)


def _cols_dct(x: np.ndarray, inverse: bool = False) -> np.ndarray:
    """1-D DCT of every run of 8 down the columns of ``x`` (height a multiple of 8; a strided view
    is fine): one batched 8 x 8 by 8 x w product per row of tiles, ~5x faster than transposing for
    :func:`_rows_dct` (a small product down columns is what BLAS does well, one along rows is not)."""
    h, w = x.shape
    return np.matmul(_IDCT8 if inverse else _DCT8, x.reshape(h // 8, 8, w)).reshape(h, w)


def wiener_dct(channel: np.ndarray, inv_count: np.ndarray, tile_noise: Callable[[np.ndarray, np.ndarray], np.ndarray],
               grids: tuple[tuple[int, int], ...] = ((0, 0), (4, 4)), gate: tuple[float, float] | None = None,
               weighted: bool = False) -> np.ndarray:
    """Empirical Wiener shrinkage of one channel in overlapping 8x8 DCT tiles.

    Parameters
    ----------
    channel : (h, w) float32 linear image.
    inv_count : (h, w) float32, 1 / the frames that went into each pixel.
    tile_noise : ``tile_noise(mean, inv_count)`` -> the noise power to take off each coefficient
        of a tile, given per tile its mean and 1 / its frame count (float32 maps of tiles).
    grids : (y, x) offsets of the tile grids.
    gate : (flat, open) or None. A tile's AC energy over the noise's (63 x its noise power; about
        1.0 for noise alone): at or below ``flat`` every AC coefficient of the tile goes, at or
        above ``open`` the tile is filtered as it is, between them the noise taken off is divided
        by the ramp (0 to 1).
    weighted : aggregate the grids' tiles with weights 1 / (sum of the tile's squared gains), as
        BM3D does, so a pixel takes most from the tile that kept least noise; else their average.
        The sum is the one a tile would have if all its AC coefficients held its mean energy,
        1 + 63 (1 - 1/e)^2 for e = AC energy / noise energy (after the gate): known before the
        gains, so the weight goes into them at no cost (a coefficient-exact sum is ~30 % slower
        and measured within 0.05 dB of it).

    Returns
    -------
    (h, w) float32.
    """
    h, w = channel.shape
    pad = 8
    hp, wp = h + 2 * pad, w + 2 * pad
    src = cv2.copyMakeBorder(channel, pad, pad, pad, pad, cv2.BORDER_REFLECT)
    inv = cv2.copyMakeBorder(inv_count, pad, pad, pad, pad, cv2.BORDER_REFLECT)
    # Every grid (offsets 0-8) covers the whole of the image's part, but not all of the padding:
    # zeros, so the later grids never add onto memory no grid wrote (its garbage may be NaN).
    acc = np.zeros((hp, wp), np.float32)
    wsum = np.zeros((hp, wp), np.float32) if weighted else None
    for oy, ox in grids:
        y1, x1 = oy + (hp - oy) // 8 * 8, ox + (wp - ox) // 8 * 8
        hb, wb = (y1 - oy) // 8, (x1 - ox) // 8
        full = (x1 - ox, y1 - oy)  # cv2's (width, height) of the grid's area
        c = _rows_dct(_cols_dct(src[oy:y1, ox:x1]))
        mean = c[::8, ::8] * np.float32(1 / 8)  # the orthonormal DC is 8 x the tile's mean
        inv_t = cv2.resize(inv[oy:y1, ox:x1], (wb, hb), interpolation=cv2.INTER_AREA)
        noise_t = tile_noise(mean, inv_t)
        s2_t = noise_t + np.float32(1e-30)  # never 0: the energy ratio below stays finite
        c2 = cv2.multiply(c, c)
        if gate is not None or weighted:
            # The tile's AC energy over its noise's: ~1 for noise alone. One pass over c2.
            e = cv2.resize(c2, (wb, hb), interpolation=cv2.INTER_AREA) * np.float32(64) - c2[::8, ::8]
            e /= np.float32(63) * s2_t
        if gate is not None:
            # A coefficient-wise Wiener keeps a third of pure noise's coefficients (those that
            # happen to exceed s2): a tile with no more energy than noise is flat, all its AC goes.
            ramp = np.clip((e - np.float32(gate[0])) * np.float32(1 / (gate[1] - gate[0])), 0, 1)
            # A tile with no noise to take off (above snr_none) is left as it is, whatever its energy
            # (on a smooth bright tile the float32 AC energy can cancel to 0 and read as "flat").
            ramp[noise_t <= 0] = 1
            s2_t = s2_t / np.maximum(ramp, np.float32(1e-30))  # ramp 0 -> s2 ~ inf: every AC gain 0
            e *= ramp
        if weighted:
            w_t = 1 / (1 + 63 * np.square(np.maximum(1 - 1 / np.maximum(e, np.float32(1e-30)), 0)))
            w_t = w_t.astype(np.float32)
            wt = cv2.resize(w_t, full, interpolation=cv2.INTER_NEAREST)
            s2_t = s2_t * w_t
        s2 = cv2.resize(s2_t, full, interpolation=cv2.INTER_NEAREST)
        # Gain max(1 - s2 / c^2, 0), times the tile's weight: a coefficient below the noise goes,
        # one above keeps its excess. (cv2.divide gives 0 where c = 0: gain 1 on nothing.)
        g = cv2.max(cv2.subtract(wt if weighted else 1.0, cv2.divide(s2, c2)), 0.0)
        g[::8, ::8] = w_t if weighted else 1.0  # the tile's mean is the merge's job, not the filter's
        out = _cols_dct(_rows_dct(cv2.multiply(c, g), True), True)
        acc[oy:y1, ox:x1] += out
        if weighted:
            wsum[oy:y1, ox:x1] += wt
    if weighted:
        return cv2.divide(acc[pad:pad + h, pad:pad + w], wsum[pad:pad + h, pad:pad + w])
    return acc[pad:pad + h, pad:pad + w] * np.float32(1.0 / len(grids))


class Denoiser:
    """``--denoise auto``: measures while frames are stacked, filters at close.

    Use :attr:`meter` as an observer of the stacker, then :meth:`apply` on the final image.
    """

    def __init__(self, config: DenoiseConfig | None = None):
        self.cfg = config or DenoiseConfig()
        self.meter = NoiseMeter(self.cfg.sample_px, self.cfg.meter_frames)

    def apply(self, image: np.ndarray, count: np.ndarray, gain: float = 1.0) -> tuple[np.ndarray, dict[str, Any]]:
        """Filter ``image`` (linear float32, gain x mean of ``count`` frames per pixel); returns the
        image (a new array, or ``image`` itself when not applied) and what was done, for the sidecar."""
        t0 = time.perf_counter()
        cfg = self.cfg
        n = self.meter.n
        stats: dict[str, Any] = {"mode": "auto", "frames_measured": n}
        samples = self.meter.samples(count) if n >= cfg.min_frames else None
        if samples is None:
            stats.update(applied=False, why=f"too few frames to measure the noise ({n}; needs {cfg.min_frames})")
            return image, stats
        model = fit_noise_model(*samples, n_frames=n)
        stats["noise_model"] = {"var_per_frame": "gain * mean + read_var, 1.0 = full scale",
                                "per_channel": [{"gain": float(f"{a:.4g}"), "read_var": float(f"{b:.4g}")} for a, b in model],
                                "pixels_sampled": int(samples[0].shape[0])}
        out = np.empty(image.shape, image.dtype)  # C order: a band of rows is one contiguous block
        h = image.shape[0]
        ch_n = 1 if image.ndim == 2 else image.shape[2]
        strength_sum, snr_samples = np.zeros(ch_n), [[] for _ in range(ch_n)]
        # Bands of rows, each read with an 8-row halo: the tile grids stay aligned to the image's,
        # so the result is the same as in one piece, with temporaries a band's size (24 MP).
        band_rows = max(16, cfg.band_px // image.shape[1] // 8 * 8)  # a multiple of 8: the tile grid
        n_bands = -(-h // band_rows)
        n_bands = -(-n_bands // cfg.threads) * cfg.threads  # a whole number of bands per thread, even sizes
        band_rows = -(-h // (8 * n_bands)) * 8

        def job(r0: int) -> list[tuple[float, np.ndarray]]:
            """One band of rows, every channel (the band's 1 / count is made once for them)."""
            r1 = min(h, r0 + band_rows)
            h0, h1 = max(0, r0 - 8), min(h, r1 + 8)
            inv_count = 1.0 / np.maximum(count[h0:h1], 1).astype(np.float32)
            band = image[h0:h1]
            if image.ndim == 2:
                chans = [np.ascontiguousarray(band, np.float32)]
            elif band.dtype == np.float32 and band.flags.c_contiguous:
                chans = list(cv2.split(band))
            else:
                chans = [np.ascontiguousarray(band[:, :, c], np.float32) for c in range(ch_n)]
            done, per_channel = [], []
            for c, ch in enumerate(chans):
                res, s_sum, snr = self._band(ch, inv_count, *model[c], gain)
                done.append(res[r0 - h0:r1 - h0])
                per_channel.append((s_sum * (r1 - r0) / (h1 - h0), snr.ravel()))
            if image.ndim == 2:
                out[r0:r1] = done[0]
            elif out.dtype == np.float32:
                cv2.merge(done, dst=out[r0:r1])  # the band's rows are contiguous: written in place
            else:
                for c in range(ch_n):
                    out[r0:r1, :, c] = done[c]
            empty = count[r0:r1] == 0
            if empty.any():
                out[r0:r1][empty] = 0  # no frame covered these: they stay empty
            return per_channel

        # Jobs write disjoint bands of ``out``; OpenCV releases the GIL, so two threads use both cores.
        bands = list(range(0, h, band_rows))
        with ThreadPoolExecutor(max_workers=min(cfg.threads, len(bands)), thread_name_prefix="sssi-denoise") as pool:
            for per_channel in pool.map(job, bands):
                for c, (s_sum, snr) in enumerate(per_channel):
                    strength_sum[c] += s_sum
                    snr_samples[c].append(snr)
        strengths = [float(x) / (h * image.shape[1]) for x in strength_sum]
        snrs = [float(np.median(np.concatenate(x))) for x in snr_samples]
        stats["median_snr_of_mean"] = [round(s, 2) for s in snrs]
        stats["mean_strength"] = [round(s, 4) for s in strengths]
        if max(strengths) == 0.0:
            stats.update(applied=False, why=f"the light is good: signal-to-noise of the mean is at least "
                         f"{cfg.snr_none:g} everywhere, nothing to gain", time_s=round(time.perf_counter() - t0, 4))
            return image, stats
        stats.update(applied=True, time_s=round(time.perf_counter() - t0, 4))
        return out, stats

    def _tile_noise(self, a: float, b: float, gain: float) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """Per tile: the model's noise of the mean at the tile's mean, times the strength its SNR asks for."""
        cfg = self.cfg

        def noise(mean: np.ndarray, inv: np.ndarray) -> np.ndarray:
            var, strength = self._var_strength(mean, inv, a, b, gain)
            return cv2.multiply(var, strength) * np.float32(cfg.over_subtract)

        return noise

    def _var_strength(self, mean: np.ndarray, inv: np.ndarray, a: float, b: float,
                      gain: float) -> tuple[np.ndarray, np.ndarray]:
        """Noise variance of the mean (the model at the signal, in one frame's scale, over the
        frames) and the filter's strength: full at ``snr_full``, none at ``snr_none``, linear between."""
        cfg = self.cfg
        span = cfg.snr_none - cfg.snr_full
        mu = cv2.max(mean, 0)
        var = cv2.multiply(cv2.add(mu * np.float32(a * gain), float(b * gain * gain)), inv)
        snr = cv2.divide(mu, cv2.sqrt(cv2.max(var, 1e-20)))
        strength = cv2.min(cv2.max(snr * np.float32(-1.0 / span) + np.float32(cfg.snr_none / span), 0.0), 1.0)
        return var, strength

    def _band(self, ch: np.ndarray, inv_count: np.ndarray, a: float, b: float,
              gain: float) -> tuple[np.ndarray, float, np.ndarray]:
        """One channel of one band: the filtered band (or the band itself where every tile's SNR
        is at least ``snr_none``), the sum of its strengths (per pixel) and the tiles' SNR."""
        hb, wb = max(1, ch.shape[0] // 8), max(1, ch.shape[1] // 8)
        mean = cv2.resize(ch, (wb, hb), interpolation=cv2.INTER_AREA)
        inv = cv2.resize(inv_count, (wb, hb), interpolation=cv2.INTER_AREA)
        var, strength = self._var_strength(mean, inv, a, b, gain)
        snr = cv2.divide(cv2.max(mean, 0), cv2.sqrt(cv2.max(var, 1e-20)))
        s_sum = float(cv2.sumElems(strength)[0]) * ch.size / strength.size
        if s_sum == 0.0:
            return ch, 0.0, snr
        return wiener_dct(ch, inv_count, self._tile_noise(a, b, gain), gate=(self.cfg.gate_flat, self.cfg.gate_open),
                          weighted=self.cfg.weighted), s_sum, snr
