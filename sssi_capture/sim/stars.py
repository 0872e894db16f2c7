"""A simulated star field seen through a telescope on a mount, with its truths.

Selected by ``SimConfig.stars`` (``"dim"`` or ``"bright"``); :class:`~sssi_capture.sim.scene.Scene`
then renders this instead of its textured world. What the mount does replaces the hand-held
tremor:

- **drift** (``star_drift_px_s``): the field slides steadily, as a polar-misaligned equatorial
  mount lets it (hundreds of pixels over tens of minutes);
- **field rotation** (``star_rotation_dps``, about ``star_rotation_center``): an alt-az mount
  tracks, but the field turns about the tracking point;
- **a slew** (``star_slew_frame``): from that frame on the camera sees a completely different
  field (another catalogue), with its own reference, the first frame after the slew;
- **clouds** (``star_cloud_frames``): no stars, a brighter sky; **bad seeing or focus**
  (``star_blur_frames``): the stars' FWHM is 2.5 times larger.

Stars have a realistic magnitude distribution (counts growing by 10**0.35 per magnitude, as at
mid galactic latitude), a Gaussian PSF of ``star_fwhm_px`` (FWHM) and sit on a flat sky; the
frame's photon and read noise are the scene's. The two light levels (per frame, whatever its
exposure):

- ``dim``: a light-polluted sky (3 % of full scale), the brightest stars ~30 noise sigmas, about
  40 stars per megapixel above 5 sigma (a 640x480 frame: ~12), where Siril's "not enough stars" is
  typical;
- ``bright``: a dark sky (1 %), the brightest stars near saturation, ~500 per megapixel above 5 sigma.

Truths: :meth:`StarField.true_transform` (reference pixels -> frame pixels, 3x3, for the
segment the frame belongs to), :meth:`StarField.positions` (each star's pixel position at
mid-exposure and its peak above the sky) and :meth:`StarField.n_above` (stars above k sigma).
All images are linear light, float32, 1.0 = full scale.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
#: Stars per magnitude grow by this power of ten (log N(<m) slope).
COUNT_SLOPE = 0.35
#: Seeing/focus of the ``star_blur_frames``: FWHM times this.
BLUR_FACTOR = 2.5
#: The catalogue covers at most this much sky (px^2); a session whose field moves further (a
#: live session asks for 100,000 frames) sees the sky its first frames reach, then its edge.
MAX_SKY_PX = 64e6


@dataclass(frozen=True)
class StarLevel:
    """One light level: sky, brightest star, magnitude range and density (all stars, per megapixel)."""

    sky: float  # fraction of full scale
    peak_max: float  # brightest star's peak above the sky, fraction of full scale
    mag_range: float  # faintest star this many magnitudes below the brightest
    density_per_mp: float


LEVELS = {
    "dim": StarLevel(sky=0.03, peak_max=0.08, mag_range=6.0, density_per_mp=1400.0),
    "bright": StarLevel(sky=0.01, peak_max=0.9, mag_range=8.0, density_per_mp=5000.0),
}


def _catalogue(rng: np.random.Generator, box: tuple[float, float, float, float],
               level: StarLevel) -> tuple[np.ndarray, np.ndarray]:
    """Stars uniformly in ``box`` (x0, y0, x1, y1, sky pixels): positions (N, 2) and peaks (N,)."""
    x0, y0, x1, y1 = box
    n = int(rng.poisson(level.density_per_mp * (x1 - x0) * (y1 - y0) / 1e6))
    xy = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)])
    # N(< dm) ~ 10**(COUNT_SLOPE dm): inverse of its CDF on [0, mag_range].
    top = 10 ** (COUNT_SLOPE * level.mag_range) - 1.0
    dm = np.log10(1.0 + rng.random(n) * top) / COUNT_SLOPE
    peak = level.peak_max * 10 ** (-0.4 * dm)
    return xy, peak


class StarField:
    """Renders the star-field frames of one :class:`~sssi_capture.sim.scene.SimConfig`."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        self.level = LEVELS[cfg.stars]
        w, h = cfg.width, cfg.height
        self.center = np.array([cfg.star_rotation_center[0] * (w - 1), cfg.star_rotation_center[1] * (h - 1)])
        rng = np.random.default_rng(cfg.seed + 101)
        slew = cfg.star_slew_frame
        segments = [(0, cfg.n_frames if slew is None else min(slew, cfg.n_frames))]
        if slew is not None and slew < cfg.n_frames:
            segments.append((slew, cfg.n_frames))
        self.segments = segments
        self._cats = []
        for start, end in segments:
            box = self._sky_box(start, end)
            while (box[2] - box[0]) * (box[3] - box[1]) > MAX_SKY_PX and end - start > 1:
                end = start + (end - start) // 2  # a live session's budget of frames: the sky it reaches first
                box = self._sky_box(start, end)
            self._cats.append(_catalogue(rng, box, self.level))

    # --- the mount ----------------------------------------------------------------------
    def _t_mid(self, k: int) -> float:
        return k * self.cfg.interval_s + self.cfg.exposure_s / 2

    def _pose(self, t: float) -> np.ndarray:
        """3x3 map from sky coordinates (the reference frame's pixels at t = 0) to image pixels at t."""
        cfg = self.cfg
        th = math.radians(cfg.star_rotation_dps * t)
        c, s = math.cos(th), math.sin(th)
        r = np.array([[c, -s], [s, c]])
        m = np.eye(3)
        m[:2, :2] = r
        m[:2, 2] = self.center - r @ self.center + np.asarray(cfg.star_drift_px_s, float) * t
        return m

    def segment(self, k: int) -> int:
        """Which field frame k sees (0 before the slew, 1 after)."""
        return 1 if len(self.segments) > 1 and k >= self.segments[1][0] else 0

    def reference_frame(self, k: int) -> int:
        """The first frame of frame k's field: the one a new stack after a slew registers to."""
        return self.segments[self.segment(k)][0]

    def true_transform(self, k: int) -> np.ndarray:
        """3x3 map from the reference frame's pixels (the first of k's field) to frame k's pixels."""
        ref = self.reference_frame(k)
        return self._pose(self._t_mid(k)) @ np.linalg.inv(self._pose(self._t_mid(ref)))

    def _sky_box(self, start: int, end: int) -> tuple[float, float, float, float]:
        """The sky every frame of [start, end) sees, plus a PSF's margin."""
        cfg = self.cfg
        w, h = cfg.width, cfg.height
        corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
        ks = np.unique(np.linspace(start, end - 1, min(end - start, 200)).round().astype(int))
        pts = []
        for k in ks:
            for t in (k * cfg.interval_s, k * cfg.interval_s + cfg.exposure_s):
                pts.append((np.linalg.inv(self._pose(t)) @ corners)[:2].T)
        p = np.concatenate(pts)
        pad = 4 * cfg.star_fwhm_px * BLUR_FACTOR + 2
        return (float(p[:, 0].min() - pad), float(p[:, 1].min() - pad),
                float(p[:, 0].max() + pad), float(p[:, 1].max() + pad))

    # --- truths -------------------------------------------------------------------------
    def noise_sigma(self, k: int) -> float:
        """The sky's noise in one pixel of frame k (fraction of full scale): photon and read noise."""
        cfg = self.cfg
        return math.sqrt(self.sky(k) / cfg.photons_full + (cfg.read_noise_e / cfg.photons_full) ** 2)

    def sky(self, k: int) -> float:
        return self.level.sky * (3.0 if k in self.cfg.star_cloud_frames else 1.0)

    def fwhm_px(self, k: int) -> float:
        return self.cfg.star_fwhm_px * (BLUR_FACTOR if k in self.cfg.star_blur_frames else 1.0)

    def positions(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Stars inside frame k at mid-exposure: pixel positions (N, 2) and peaks above the sky (N,).

        Peaks are those of the PSF as rendered (a wider PSF spreads the same flux); no stars
        behind clouds."""
        xy_sky, peak = self._cats[self.segment(k)]
        if k in self.cfg.star_cloud_frames:
            return np.zeros((0, 2)), np.zeros(0)
        m = self._pose(self._t_mid(k))
        xy = xy_sky @ m[:2, :2].T + m[:2, 2]
        w, h = self.cfg.width, self.cfg.height
        inside = (xy[:, 0] >= 0) & (xy[:, 0] <= w - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= h - 1)
        scale = (self.cfg.star_fwhm_px / self.fwhm_px(k)) ** 2
        return xy[inside], peak[inside] * scale

    def n_above(self, k: int, sigma: float = 5.0, border_px: float = 0.0) -> int:
        """Stars in frame k whose peak is above ``sigma`` times the sky's noise (at least
        ``border_px`` inside the frame)."""
        xy, peak = self.positions(k)
        w, h = self.cfg.width, self.cfg.height
        ok = ((xy[:, 0] >= border_px) & (xy[:, 0] <= w - 1 - border_px) & (xy[:, 1] >= border_px)
              & (xy[:, 1] <= h - 1 - border_px))
        return int(np.sum(ok & (peak > sigma * self.noise_sigma(k))))

    # --- rendering ----------------------------------------------------------------------
    def expose(self, k: int) -> np.ndarray:
        """Noise-free linear frame k: the sky plus every star, averaged over the exposure's time
        samples (the drift and rotation trail the stars a little in long exposures)."""
        cfg = self.cfg
        h, w = cfg.height, cfg.width
        img = np.full(h * w, self.sky(k), np.float64)
        if k not in cfg.star_cloud_frames:
            xy_sky, peak = self._cats[self.segment(k)]
            sig = self.fwhm_px(k) * FWHM_TO_SIGMA
            amp = peak * (cfg.star_fwhm_px / self.fwhm_px(k)) ** 2
            r = int(math.ceil(4 * sig))
            off = np.arange(-r, r + 1)
            ts = k * cfg.interval_s + (np.arange(cfg.subsamples) + 0.5) / cfg.subsamples * cfg.exposure_s
            for t in ts:
                m = self._pose(float(t))
                xy = xy_sky @ m[:2, :2].T + m[:2, 2]
                keep = (xy[:, 0] > -r) & (xy[:, 0] < w - 1 + r) & (xy[:, 1] > -r) & (xy[:, 1] < h - 1 + r)
                p, a = xy[keep], amp[keep] / len(ts)
                ix, iy = np.round(p[:, 0]).astype(int), np.round(p[:, 1]).astype(int)
                # Each star's stamp, vectorised over stars: (N, S) per axis, the PSF separable.
                gx = ix[:, None] + off[None, :]
                gy = iy[:, None] + off[None, :]
                ex = np.exp(-0.5 * ((gx - p[:, :1]) / sig) ** 2)
                ey = np.exp(-0.5 * ((gy - p[:, 1:2]) / sig) ** 2)
                val = a[:, None, None] * ey[:, :, None] * ex[:, None, :]
                yy = np.broadcast_to(gy[:, :, None], val.shape)
                xx = np.broadcast_to(gx[:, None, :], val.shape)
                ok = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
                img += np.bincount((yy[ok] * w + xx[ok]), weights=val[ok], minlength=h * w)
        img = img.reshape(h, w).astype(np.float32)
        if cfg.color:  # a neutral field in colour: the same in every channel
            img = np.repeat(img[..., None], 3, axis=2)
        return img
