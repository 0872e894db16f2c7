"""The simulated camera's sensor: what an astronomer calibrates away and rejects.

Applies to any scene's noise-free linear exposure (1.0 = full scale, in the frame's own pixel
grid): vignetting (the true flat), a satellite or plane trail in chosen frames, cosmic-ray hits,
photon noise, dark current scaled by the exposure, a fixed set of hot pixels (fixed to the
sensor, so that they wander across the scene with the shake), a bias offset, read noise, and an
optional Bayer mosaic. Its truths are the true dark (``true_dark``) and the true flat
(``true_flat``); the scene's clean frame is the scene's own ``expose``.

The sensor draws from random streams of its own, so that a burst with and without these effects
(same scene seed) has the same photon noise: a test can compare the two pixel for pixel.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..frames import Encoding, Layout

BAYER = ("RGGB", "BGGR", "GRBG", "GBRG")


class SensorConfig(BaseModel):
    """Sensor effects of the simulated camera; every one off by default."""

    model_config = ConfigDict(extra="forbid")

    bias: float = Field(0.0, ge=0, le=0.5, description="offset added to every pixel, fraction of full scale")
    dark_e_per_s: float = Field(0.0, ge=0, description="dark current, electrons per second per pixel (mean)")
    dark_spread: float = Field(0.3, ge=0, le=2, description="pixel-to-pixel spread of the dark current (fraction)")
    hot_pixels: int = Field(0, ge=0, le=100_000, description="how many hot pixels (fixed to the sensor)")
    hot_e_per_s: float = Field(2e5, ge=0, description="dark current of a hot pixel, electrons per second")
    vignetting: float = Field(0.0, ge=0, lt=1, description="light lost at the corners (cos^4-like falloff)")
    trail_frames: tuple[int, ...] = Field((), description="frames crossed by a satellite or plane trail")
    trail_level: float = Field(0.5, gt=0, le=1, description="trail brightness, fraction of full scale")
    trail_width_px: float = Field(2.0, gt=0, le=50)
    cosmic_rays: int = Field(0, ge=0, le=10_000, description="cosmic-ray hits per frame")
    bayer: str | None = Field(None, pattern="^(RGGB|BGGR|GRBG|GBRG)$",
                              description="mosaic a colour scene through this colour filter array")
    seed: int = 0

    @property
    def layout(self) -> Layout | None:
        return Layout(f"bayer_{self.bayer.lower()}") if self.bayer else None


class Sensor:
    """One sensor of ``width`` x ``height`` pixels; ``photons_full`` electrons at full scale."""

    def __init__(self, cfg: SensorConfig, width: int, height: int, photons_full: float, read_noise_e: float):
        self.cfg, self.width, self.height = cfg, width, height
        self.photons_full, self.read_noise_e = photons_full, read_noise_e
        rng = np.random.default_rng(cfg.seed + 1000)
        # Pixel-to-pixel dark non-uniformity (fixed pattern), mean 1.
        spread = cfg.dark_spread * rng.standard_normal((height, width))
        self._dark_pattern = np.clip(1 + spread, 0, None).astype(np.float32)
        idx = rng.choice(width * height, size=min(cfg.hot_pixels, width * height), replace=False)
        self.hot_index = np.sort(idx)
        self._hot_rate = rng.uniform(0.5, 1.0, idx.size).astype(np.float32) * cfg.hot_e_per_s
        self._trail_rng_seed = cfg.seed + 2000
        self._noise = np.random.default_rng(cfg.seed + 3000)

    # --- truths ------------------------------------------------------------
    def true_flat(self) -> np.ndarray:
        """The light falloff (1 at the centre), HxW float32."""
        yy, xx = np.mgrid[0:self.height, 0:self.width].astype(np.float32)
        r2 = ((xx - (self.width - 1) / 2) ** 2 + (yy - (self.height - 1) / 2) ** 2) / (
            ((self.width - 1) / 2) ** 2 + ((self.height - 1) / 2) ** 2)
        return (1 - self.cfg.vignetting * r2 ** 1.5).astype(np.float32)  # corners lose `vignetting`

    def dark_rate_e(self) -> np.ndarray:
        """Dark current per pixel, electrons per second (hot pixels included), HxW float32."""
        rate = self._dark_pattern * np.float32(self.cfg.dark_e_per_s)
        rate.ravel()[self.hot_index] += self._hot_rate
        return rate

    def true_dark(self, exposure_s: float) -> np.ndarray:
        """Mean dark frame at ``exposure_s`` (bias plus dark current), fraction of full scale."""
        return np.float32(self.cfg.bias) + self.dark_rate_e() * np.float32(exposure_s / self.photons_full)

    def trail_mask(self, k: int) -> np.ndarray | None:
        """Frame k's trail (0..1 per pixel), or None when k has none."""
        if k not in self.cfg.trail_frames:
            return None
        rng = np.random.default_rng(self._trail_rng_seed + k)
        w, h = self.width, self.height
        ang = rng.uniform(0.15, 0.6) * math.pi * (1 if rng.random() < 0.5 else -1)
        cx, cy = rng.uniform(0.35, 0.65) * w, rng.uniform(0.35, 0.65) * h
        d = 2 * (w + h)
        p1 = (cx - d * math.cos(ang), cy - d * math.sin(ang))
        p2 = (cx + d * math.cos(ang), cy + d * math.sin(ang))
        mask = np.zeros((h, w), np.float32)
        sh = 4  # 1/16 px, for a smooth anti-aliased line
        cv2.line(mask, tuple(int(round(v * 16)) for v in p1), tuple(int(round(v * 16)) for v in p2), 1.0,
                 max(1, int(round(self.cfg.trail_width_px))), lineType=cv2.LINE_AA, shift=sh)
        return mask

    # --- a frame -----------------------------------------------------------
    def expose(self, linear: np.ndarray, k: int, exposure_s: float, scene_rng: np.random.Generator,
               light: bool = True) -> np.ndarray:
        """Sensor reading of frame k in electrons-at-full-scale units (fraction of full scale,
        unclipped) from the noise-free linear exposure. ``scene_rng`` draws the photon and read
        noise of the scene light (the scene's own stream, so that bursts with and without sensor
        effects share it); the dark current, trail and hits use the sensor's streams."""
        cfg, pf = self.cfg, self.photons_full
        img = np.clip(linear, 0, None).astype(np.float32)
        trail = self.trail_mask(k) if light else None
        if light:
            flat = self.true_flat()
            img = img * (flat[..., None] if img.ndim == 3 else flat)
        if cfg.bayer:
            img = self.mosaic(img)
        e = scene_rng.poisson(img * pf).astype(np.float32)
        if self.read_noise_e:
            e += scene_rng.normal(0, self.read_noise_e, e.shape).astype(np.float32)
        if trail is not None:  # its own photons, from the sensor's stream (a sum of Poissons is one)
            t = cfg.trail_level * pf * trail
            e += self._noise.poisson(t if e.ndim == 2 else np.repeat(t[..., None], e.shape[2], 2)).astype(np.float32)
        rate = self.dark_rate_e()
        if rate.any():
            dark = self._noise.poisson(rate * exposure_s).astype(np.float32)
            e += dark if e.ndim == 2 else dark[..., None]
        out = e / np.float32(pf) + np.float32(cfg.bias)
        if cfg.cosmic_rays:
            flat_out = out.reshape(-1) if out.ndim == 2 else out.reshape(-1, out.shape[2])
            hits = self._noise.choice(self.width * self.height, cfg.cosmic_rays, replace=False)
            flat_out[hits] += self._noise.uniform(0.3, 1.0, (hits.size,) + flat_out.shape[1:]).astype(np.float32)
        return out

    def frame_pixels(self, linear: np.ndarray, k: int, exposure_s: float, scene_rng: np.random.Generator,
                     bit_depth: int, light: bool = True) -> np.ndarray:
        """:meth:`expose`, clipped and quantised to the sensor's linear code values."""
        v = self.expose(linear, k, exposure_s, scene_rng, light)
        full = 2**bit_depth - 1
        return np.round(np.clip(v, 0, 1) * full).astype(np.uint8 if bit_depth == 8 else np.uint16)

    def mosaic(self, rgb: np.ndarray) -> np.ndarray:
        """A colour image through the colour filter array: HxW, one colour per pixel."""
        if rgb.ndim != 3:
            raise ValueError("bayer needs a colour scene (SimConfig color=True)")
        pat = self.cfg.bayer
        out = np.empty(rgb.shape[:2], np.float32)
        for i, ch in enumerate(pat):
            y, x = divmod(i, 2)
            out[y::2, x::2] = rgb[y::2, x::2, "RGB".index(ch)]
        return out


def calibration_frame(scene, kind: str, i: int, exposure_s: float | None = None, level: float = 0.5):
    """Calibration frame ``i`` of ``kind`` ("dark", "bias" or "flat") from ``scene``'s sensor, as
    a :class:`~sssi_capture.frames.Frame`: a dark is the sensor with the cap on at ``exposure_s``
    (default the burst's), a bias the same at the shortest exposure (no dark current), a flat a
    uniform light of ``level`` (fraction of full scale) through the vignetting. Each kind and
    index has its own random stream: the burst's frames are not changed by making these."""
    from ..frames import Frame

    cfg = scene.cfg
    if kind not in ("dark", "bias", "flat"):
        raise ValueError(f"kind {kind!r}: use dark, bias or flat")
    t = 0.0 if kind == "bias" else (cfg.exposure_s if exposure_s is None else exposure_s)
    shape = (cfg.height, cfg.width) + ((3,) if cfg.color else ())
    linear = np.full(shape, level if kind == "flat" else 0.0, np.float32)
    rng = np.random.default_rng(cfg.seed * 7919 + 100_000 * ("dark", "bias", "flat").index(kind) + i + 17)
    sensor = scene.sensor
    saved, sensor._noise = sensor._noise, np.random.default_rng(rng.integers(2**63))
    try:
        pix = sensor.frame_pixels(linear, -1 - i, t, rng, cfg.bit_depth, light=kind == "flat")
    finally:
        sensor._noise = saved
    return Frame(pixels=pix, seq=i, t_start_s=float(i), exposure_s=t or 1e-6, pixel_format=cfg.pixel_format,
                 encoding=Encoding.LINEAR, metadata={"camera": "sssi-fake", "imagetyp": kind})
