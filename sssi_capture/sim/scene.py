"""A simulated hand-held burst with known truth.

Renders a textured world seen through a shaking camera, with optional moving
things (sprites on lines, a rotating disc like the paper's rotation stage, a
patch of fast non-rigid "water"; each can be made large, so that a test can cover
half the frame with motion), photon and read noise, and real gaps between
exposures. The camera shakes in translation and roll and, with ``shake_tilt_deg``,
also pitches and yaws about its centre of projection (a pinhole of focal length
``focal_length_px``): a wide-angle hand-held burst, whose true motion is a homography. It also renders the truths a test compares against: the tripod long
exposure over the whole span (first frame's viewpoint) and the hand-held one.

All images here are linear light, float32, 1.0 = full scale.
"""
from __future__ import annotations

import math
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..frames import Encoding, Frame, Layout, PixelFormat
from .sensor import SensorConfig


class SimConfig(BaseModel):
    """Everything that defines a simulated burst. Seeded: same config, same pixels."""

    model_config = ConfigDict(extra="forbid")

    width: int = Field(640, ge=64, le=8192)
    height: int = Field(480, ge=64, le=8192)
    color: bool = False
    bit_depth: int = Field(8, description="8, 12 or 16")
    encoding: Encoding | None = Field(None, description="default: sRGB for 8-bit, linear otherwise")
    n_frames: int = Field(12, ge=1, le=100_000)
    exposure_s: float = Field(0.01, gt=0, le=60)
    interval_s: float = Field(0.04, gt=0, le=600)
    shake_px: float = Field(6.0, ge=0, le=500, description="peak tremor translation")
    shake_deg: float = Field(0.3, ge=0, le=20, description="peak tremor rotation")
    shake_hz: tuple[float, float] = (1.0, 8.0)
    photons_full: float = Field(4000.0, gt=0, description="electrons at full scale (light level)")
    read_noise_e: float = Field(3.0, ge=0)
    brightness: float = Field(0.6, gt=0, le=1.0, description="scene peak as a fraction of full scale")
    sprite: bool = False
    sprite_speed_px_s: float = 400.0
    sprite_radius_px: float = 0.0  # 0: size from the frame
    sprites: int = Field(1, ge=1, le=8, description="how many sprites, when sprite is on")
    rotator: bool = False
    rotator_dps: float = 90.0
    rotator_radius_px: float = Field(0.0, ge=0, description="0: a sixth of the short side")
    water: bool = False
    water_box: tuple[float, float, float, float] = Field(
        (0.05, 0.6, 0.3, 0.3), description="water patch (x, y, width, height) as fractions of the frame")
    shake_tilt_deg: float = Field(0.0, ge=0, le=10, description="peak pitch and yaw tremor (each axis)")
    focal_length_px: float | None = Field(None, gt=0, description="pinhole focal length for pitch/yaw; "
                                          "default the frame width (53 degrees across)")
    texture: str = Field("rich", pattern="^(rich|flat|text)$", description="text: a printed page (dark lines of "
                         "letters on paper)")
    pan: bool = Field(False, description="the camera follows the (first) sprite, plus the shake: a panning shot; "
                      "its truth is tracking_truth (subject sharp, background streaked)")
    seed: int = 0
    subsamples: int = Field(3, ge=1, le=64, description="time samples inside one exposure")
    sensor: SensorConfig | None = Field(None, description="sensor effects (sim/sensor.py): dark current, hot "
                                        "pixels, bias, vignetting, trails, cosmic rays, Bayer mosaic; none by default")
    # A star field instead of the textured world (sim/stars.py); the mount's motion replaces the tremor.
    stars: Literal["dim", "bright"] | None = Field(None, description="render a star field at this light level")
    star_fwhm_px: float = Field(3.0, ge=1.0, le=30, description="star PSF (Gaussian) FWHM")
    star_drift_px_s: tuple[float, float] = Field((0.0, 0.0), description="field drift (x, y), as a "
                                                 "polar-misaligned mount gives")
    star_rotation_dps: float = Field(0.0, ge=-10, le=10, description="field rotation (alt-az mount)")
    star_rotation_center: tuple[float, float] = Field((0.5, 0.5), description="rotation centre, fractions "
                                                      "of the frame (x, y)")
    star_slew_frame: int | None = Field(None, ge=1, description="from this frame on, a different field")
    star_cloud_frames: tuple[int, ...] = Field((), description="frames with clouds: no stars, brighter sky")
    star_blur_frames: tuple[int, ...] = Field((), description="frames with bad seeing: FWHM x 2.5")

    @model_validator(mode="after")
    def _check(self) -> "SimConfig":
        if self.bit_depth not in (8, 12, 16):
            raise ValueError("bit_depth must be 8, 12 or 16")
        if self.exposure_s > self.interval_s:
            raise ValueError("exposure_s must not exceed interval_s (the frame period)")
        if self.pan and not self.sprite:
            raise ValueError("pan follows the sprite: set sprite = true too")
        if self.sensor is not None and self.resolved_encoding != Encoding.LINEAR:
            raise ValueError("sensor effects need linear frames: use bit_depth 12 or 16, or encoding linear")
        if self.sensor is not None and self.sensor.bayer and not self.color:
            raise ValueError("sensor.bayer needs a colour scene: set color=True")
        x, y, w, h = self.water_box
        if not (0 <= x and 0 <= y and w > 0 and h > 0 and x + w <= 1 and y + h <= 1):
            raise ValueError(f"water_box {self.water_box} must lie inside the frame: fractions with x + width <= 1 "
                             "and y + height <= 1")
        return self

    @property
    def focal_px(self) -> float:
        return float(self.focal_length_px or self.width)

    @property
    def resolved_encoding(self) -> Encoding:
        if self.encoding is not None:
            return self.encoding
        return Encoding.SRGB if self.bit_depth == 8 else Encoding.LINEAR

    @property
    def pixel_format(self) -> PixelFormat:
        if self.sensor is not None and self.sensor.bayer:
            return PixelFormat(self.sensor.layout, self.bit_depth)
        return PixelFormat(Layout.RGB if self.color else Layout.MONO, self.bit_depth)

    @property
    def span_s(self) -> float:
        return (self.n_frames - 1) * self.interval_s + self.exposure_s


def _smooth_noise(rng: np.random.Generator, h: int, w: int, cell: int) -> np.ndarray:
    n = rng.random((h // cell + 3, w // cell + 3), dtype=np.float32)
    return cv2.resize(n, (w + 3 * cell, h + 3 * cell), interpolation=cv2.INTER_CUBIC)[:h, :w]


def make_texture(rng: np.random.Generator, h: int, w: int, color: bool, kind: str = "rich") -> np.ndarray:
    """Multi-scale noise plus hard-edged shapes: plenty of gradient for registration."""
    if kind == "flat":
        base = np.full((h, w), 0.5, np.float32)
    elif kind == "text":  # a page: lines of random letters, dark ink on light paper
        page = np.full((h, w), 230, np.uint8)
        letters = "abcdefghijklmnopqrstuvwxyz     "
        for y in range(20, h, 24):
            line = "".join(letters[i] for i in rng.integers(0, len(letters), w // 8))
            cv2.putText(page, line, (4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, 20, 1, cv2.LINE_AA)
        base = page.astype(np.float32) / 255
    else:
        base = np.zeros((h, w), np.float32)
        for cell, wgt in ((3, 0.25), (12, 0.35), (48, 0.4)):
            base += wgt * _smooth_noise(rng, h, w, cell)
        for _ in range(max(8, h * w // 20000)):
            x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
            sz = int(rng.integers(4, max(8, min(h, w) // 8)))
            val = float(rng.uniform(0.1, 1.0))
            if rng.random() < 0.5:
                cv2.rectangle(base, (x0, y0), (x0 + sz, y0 + sz // 2 + 2), val, -1)
            else:
                cv2.circle(base, (x0, y0), sz // 2 + 1, val, -1, lineType=cv2.LINE_AA)
        base = np.clip(base, 0, 1.2) / 1.2
    if not color:
        return base
    tint = np.stack([_smooth_noise(rng, h, w, 64) for _ in range(3)], axis=-1)
    tint = 0.55 + 0.45 * tint / tint.max()
    return (base[..., None] * tint).astype(np.float32)


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]], np.float64)


def _affine(rot: np.ndarray, t: np.ndarray) -> np.ndarray:
    m = np.eye(3)
    m[:2, :2] = rot
    m[:2, 2] = t
    return m


class Scene:
    """Renders frames and truths for one :class:`SimConfig`."""

    def __init__(self, cfg: SimConfig):
        self.cfg = cfg
        rng = np.random.default_rng(cfg.seed)
        self.margin = int(cfg.shake_px * 1.5 + max(cfg.width, cfg.height) * math.radians(cfg.shake_deg) + 8)
        if cfg.shake_tilt_deg:
            # A point at radius r moves by about tilt * (f + r^2 / f) when the camera pitches or yaws.
            f, r = cfg.focal_px, math.hypot(cfg.width, cfg.height) / 2
            self.margin += int(1.5 * math.sqrt(2) * math.radians(cfg.shake_tilt_deg) * (f + r * r / f)) + 8
        if cfg.pan:  # the camera travels with the sprite over the whole span
            self.margin += int(math.ceil(cfg.sprite_speed_px_s * cfg.span_s)) + 8
        H, W = cfg.height + 2 * self.margin, cfg.width + 2 * self.margin
        self.world = make_texture(rng, H, W, cfg.color, cfg.texture) * cfg.brightness
        self.center = np.array([(cfg.width - 1) / 2, (cfg.height - 1) / 2])
        # Tremor: three sinusoids per axis in the 1-8 Hz band, random phases.
        lo, hi = cfg.shake_hz
        self._waves = [
            (rng.uniform(lo, hi, 3), rng.uniform(0, 2 * math.pi, 3), rng.dirichlet(np.ones(3))) for _ in range(3)
        ]
        r = cfg.sprite_radius_px or max(6.0, min(cfg.width, cfg.height) / 14)
        self.sprite_r = r
        self.sprite_tex = make_texture(rng, int(2 * r + 2), int(2 * r + 2), cfg.color) * 0.3 + 0.65 * cfg.brightness
        # Panning keeps the sprite where it starts in the image: near the middle, not near the left.
        self.sprite_start = np.array([self.margin + cfg.width * (0.45 if cfg.pan else 0.15),
                                      self.margin + cfg.height * (0.4 if cfg.pan else 0.35)])
        self.sprite_dir = np.array([1.0, 0.15]) / math.hypot(1.0, 0.15)
        self.rot_r = cfg.rotator_radius_px or min(cfg.width, cfg.height) / 6
        self.rot_center = np.array([self.margin + cfg.width * 0.7, self.margin + cfg.height * 0.65])
        side = int(2 * self.rot_r + 2)
        tex = make_texture(rng, side, side, cfg.color)
        # Bold spokes so that rotation is visible.
        for a in range(0, 360, 45):
            p2 = (int(side / 2 + self.rot_r * math.cos(math.radians(a))), int(side / 2 + self.rot_r * math.sin(math.radians(a))))
            cv2.line(tex, (side // 2, side // 2), p2, (1.0, 1.0, 1.0) if cfg.color else 1.0, max(2, side // 30))
        self.rot_tex = tex * cfg.brightness
        bx, by, bw, bh = cfg.water_box
        self.water_box = (int(self.margin + cfg.width * bx), int(self.margin + cfg.height * by),
                          int(cfg.width * bw), int(cfg.height * bh))  # x, y, w, h in world
        self.water_tex = make_texture(rng, self.water_box[3] + 40, self.water_box[2] + 40, cfg.color) * cfg.brightness
        self._water_waves = [(rng.uniform(0.05, 0.25, 2), rng.uniform(8, 20), rng.uniform(0, 6.28), rng.uniform(1.5, 4))
                             for _ in range(6)]
        # Drawn after everything above, so that scenes without them render as they always did.
        self._tilt_waves = [(rng.uniform(lo, hi, 3), rng.uniform(0, 2 * math.pi, 3), rng.dirichlet(np.ones(3)))
                            for _ in range(2)]
        self.sprite_paths = [(self.sprite_start, self.sprite_dir, self.sprite_tex)]
        for i in range(1, cfg.sprites):
            # Further sprites: spread down the frame, alternating direction, each its own texture.
            start = np.array([self.margin + cfg.width * (0.2 + 0.6 * (i % 2)),
                              self.margin + cfg.height * ((0.35 + 0.29 * i) % 0.9 + 0.05)])
            d = np.array([1.0 if i % 2 == 0 else -1.0, 0.25 * (-1) ** (i // 2)])
            tex = make_texture(rng, int(2 * r + 2), int(2 * r + 2), cfg.color) * 0.3 + 0.65 * cfg.brightness
            self.sprite_paths.append((start, d / np.linalg.norm(d), tex))
        self._rng = np.random.default_rng(cfg.seed + 1)
        self.starfield = None
        if cfg.stars:
            from .stars import StarField

            self.starfield = StarField(cfg)

    # --- camera pose -------------------------------------------------------
    def pose(self, t: float) -> tuple[float, ...]:
        """Tremor (tx, ty, theta) at time t, and (pitch, yaw) in radians after them when the camera tilts."""
        out = []
        for (freqs, phases, weights), amp in zip(self._waves, (self.cfg.shake_px, self.cfg.shake_px, math.radians(self.cfg.shake_deg))):
            out.append(float(amp * np.sum(weights * np.sin(2 * math.pi * freqs * t + phases))))
        if self.cfg.pan:
            d = self.pan_offset(t)
            out[0] += float(d[0])
            out[1] += float(d[1])
        if self.cfg.shake_tilt_deg:
            amp = math.radians(self.cfg.shake_tilt_deg)
            out += [float(amp * np.sum(w * np.sin(2 * math.pi * f * t + p))) for f, p, w in self._tilt_waves]
        return tuple(out)

    def pan_offset(self, t: float) -> np.ndarray:
        """The panning camera's travel at time t (world px): the first sprite's; zero without pan."""
        if not self.cfg.pan:
            return np.zeros(2)
        return self.sprite_dir * self.cfg.sprite_speed_px_s * t

    def sprite_center(self, t: float) -> np.ndarray:
        """The first sprite's centre at time t, in world px."""
        return self.sprite_start + self.sprite_dir * self.cfg.sprite_speed_px_s * t

    def subject_transform(self, k: int) -> np.ndarray:
        """3x3 map from reference-frame pixels to frame k pixels that follows the first sprite
        (what registration to the subject estimates): the camera's map with the sprite's travel."""
        t0, tk = float(self._sample_times(0).mean()), float(self._sample_times(k).mean())
        move = np.eye(3)
        move[:2, 2] = self.sprite_center(tk) - self.sprite_center(t0)
        m = np.linalg.inv(self.camera_matrix(self.mean_pose(k))) @ move @ self.camera_matrix(self.reference_pose())
        return m / m[2, 2]

    def sprite_box(self, pad_px: float = 2.0) -> tuple[float, float, float, float]:
        """The first sprite's box (x, y, w, h) in the reference frame's pixels, ``pad_px`` around its disc."""
        c = np.linalg.inv(self.camera_matrix(self.reference_pose())) @ np.array(
            [*self.sprite_center(float(self._sample_times(0).mean())), 1.0])
        r = self.sprite_r + pad_px
        return (float(c[0] / c[2] - r), float(c[1] / c[2] - r), 2 * r, 2 * r)

    def camera_matrix(self, pose: tuple[float, ...]) -> np.ndarray:
        """3x3 map from image pixel coordinates to world coordinates.

        Translation and roll move the image in its plane (an affine map); pitch and yaw turn the
        pinhole camera about its centre, which maps the image plane to the world's (the view at
        rest) by the homography K R K^-1."""
        tx, ty, th = pose[:3]
        rot = _rot(th)
        t = self.center + np.array([tx, ty]) + self.margin - rot @ self.center
        m = _affine(rot, t)
        if len(pose) > 3 and (pose[3] or pose[4]):
            pitch, yaw = pose[3], pose[4]
            cp, sp, cy, sy = math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
            r = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
            f = self.cfg.focal_px
            k = np.array([[f, 0, self.center[0]], [0, f, self.center[1]], [0, 0, 1.0]])
            h = k @ r @ np.linalg.inv(k)
            m = m @ (h / h[2, 2])
        return m

    def _sample_times(self, k: int) -> np.ndarray:
        cfg = self.cfg
        return k * cfg.interval_s + (np.arange(cfg.subsamples) + 0.5) / cfg.subsamples * cfg.exposure_s

    def mean_pose(self, k: int) -> tuple[float, ...]:
        """Pose averaged over frame k's exposure: where its (slightly blurred) image sits."""
        p = np.mean([self.pose(t) for t in self._sample_times(k)], axis=0)
        return tuple(float(v) for v in p)

    def reference_pose(self) -> tuple[float, ...]:
        return self.mean_pose(0)

    def true_transform(self, k: int) -> np.ndarray:
        """3x3 map from reference-frame pixels to frame k pixels (what the stacker estimates);
        a homography (last row not 0, 0, 1) when the camera pitches or yaws."""
        if self.starfield is not None:
            return self.starfield.true_transform(k)
        p0 = self.camera_matrix(self.reference_pose())
        pk = self.camera_matrix(self.mean_pose(k))
        m = np.linalg.inv(pk) @ p0
        return m / m[2, 2] if self.cfg.shake_tilt_deg else m

    @property
    def projective(self) -> bool:
        """The true transforms are homographies (the camera pitches or yaws)."""
        return bool(self.cfg.shake_tilt_deg)

    # --- rendering ---------------------------------------------------------
    def _warp(self, src: np.ndarray, img_to_src: np.ndarray, border=cv2.BORDER_REFLECT) -> np.ndarray:
        if img_to_src[2, 0] or img_to_src[2, 1]:
            return cv2.warpPerspective(src, img_to_src, (self.cfg.width, self.cfg.height),
                                       flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=border)
        return cv2.warpAffine(src, img_to_src[:2].astype(np.float32), (self.cfg.width, self.cfg.height),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=border)

    def _disc_mask(self, img_to_local: np.ndarray, radius: float, side: int) -> np.ndarray:
        yy, xx = np.mgrid[0:side, 0:side].astype(np.float32)
        c = (side - 1) / 2 if side % 2 else side / 2 - 0.5
        disc = np.clip(radius - np.hypot(xx - c, yy - c) + 0.5, 0, 1).astype(np.float32)
        return self._warp(disc, img_to_local, cv2.BORDER_CONSTANT)

    def render(self, t: float, pose: tuple[float, float, float]) -> np.ndarray:
        """Noise-free linear image at time t seen from pose."""
        cam = self.camera_matrix(pose)
        img = self._warp(self.world, cam)
        cfg = self.cfg
        if cfg.water:
            img = self._composite_water(img, cam, t)
        if cfg.rotator:
            side = self.rot_tex.shape[0]
            ang = math.radians(cfg.rotator_dps) * t
            local = _affine(_rot(-ang), np.array([side / 2, side / 2]) - _rot(-ang) @ self.rot_center) @ cam
            img = self._over(img, self._warp(self.rot_tex, local, cv2.BORDER_REPLICATE), self._disc_mask(local, self.rot_r, side))
        if cfg.sprite:
            for start, direction, tex in self.sprite_paths:
                side = tex.shape[0]
                c = start + direction * cfg.sprite_speed_px_s * t
                local = _affine(np.eye(2), np.array([side / 2, side / 2]) - c) @ cam
                img = self._over(img, self._warp(tex, local, cv2.BORDER_REPLICATE), self._disc_mask(local, self.sprite_r, side))
        return img

    @staticmethod
    def _over(img: np.ndarray, fg: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        if img.ndim == 3:
            alpha = alpha[..., None]
        return img * (1 - alpha) + fg * alpha

    def _composite_water(self, img: np.ndarray, cam: np.ndarray, t: float, tex: np.ndarray | None = None) -> np.ndarray:
        """Fast non-rigid motion: the patch's texture churns under a time-varying displacement."""
        x0, y0, w, h = self.water_box
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        dx = np.zeros_like(xx)
        dy = np.zeros_like(yy)
        for (k, amp, ph, om) in self._water_waves:
            arg = k[0] * xx + k[1] * yy + om * 2 * math.pi * t + ph
            dx += amp * np.sin(arg)
            dy += amp * np.cos(1.3 * arg)
        patch = cv2.remap(self.water_tex if tex is None else tex, xx + 20 + dx, yy + 20 + dy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        local = _affine(np.eye(2), np.array([-x0, -y0], float)) @ cam
        warped = self._warp(patch, local, cv2.BORDER_CONSTANT)
        box = np.zeros((h, w), np.float32)
        box[2:-2, 2:-2] = 1
        return self._over(img, warped, self._warp(box, local, cv2.BORDER_CONSTANT))

    def expose(self, k: int) -> np.ndarray:
        """Noise-free linear image integrated over frame k's exposure (hand-held)."""
        if self.starfield is not None:
            return self.starfield.expose(k)
        return np.mean([self.render(t, self.pose(t)) for t in self._sample_times(k)], axis=0).astype(np.float32)

    def add_noise(self, linear: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        e = self._rng.poisson(np.clip(linear, 0, None) * cfg.photons_full).astype(np.float32)
        if cfg.read_noise_e:
            e += self._rng.normal(0, cfg.read_noise_e, e.shape).astype(np.float32)
        return np.clip(e / cfg.photons_full, 0, 1)

    def encode(self, linear: np.ndarray) -> np.ndarray:
        from ..color import linear_to_srgb

        cfg = self.cfg
        v = linear_to_srgb(linear) if cfg.resolved_encoding == Encoding.SRGB else linear
        full = 2**cfg.bit_depth - 1
        dtype = np.uint8 if cfg.bit_depth == 8 else np.uint16
        return np.round(v * full).astype(dtype)

    def frame(self, k: int) -> Frame:
        cfg = self.cfg
        if cfg.sensor is not None:  # dark current, hot pixels, bias, vignetting, trails (sim/sensor.py)
            pix = self.sensor.frame_pixels(self.expose(k), k, cfg.exposure_s, self._rng, cfg.bit_depth)
        else:
            pix = self.encode(self.add_noise(self.expose(k)))
        return Frame(pixels=pix, seq=k, t_start_s=k * cfg.interval_s, exposure_s=cfg.exposure_s,
                     pixel_format=cfg.pixel_format, encoding=cfg.resolved_encoding,
                     metadata={"camera": "sssi-fake",
                               "shake_true": self.true_transform(k)[:3 if self.projective else 2].tolist()})

    @property
    def sensor(self):
        """The :class:`~sssi_capture.sim.sensor.Sensor` of ``cfg.sensor`` (made once)."""
        if getattr(self, "_sensor", None) is None:
            from .sensor import Sensor

            self._sensor = Sensor(self.cfg.sensor or SensorConfig(), self.cfg.width, self.cfg.height,
                                  self.cfg.photons_full, self.cfg.read_noise_e)
        return self._sensor

    # --- the real-time camera's renderer ----------------------------------
    def fast_frame(self, k: int) -> Frame:
        """Frame k as the real-time simulated camera renders it: ~10 ms at 1080p colour, where
        :meth:`frame` takes ~0.9 s. The static layers are encoded once (the world, the disc's and
        the sprite's textures and masks); per frame the world is warped once, at the exposure's
        mean pose (the pose :meth:`true_transform` reports), the moving things are averaged over
        the exposure's time samples inside their own bounding boxes only, and the noise is a crop
        at a random offset of one pre-drawn Gaussian field with the sensor's noise at mid-grey.
        Blending and noise happen in the encoded values (sRGB or linear), not in linear light:
        frames for a camera's timing, not for comparing against the truths (use :meth:`frame`)."""
        if self.starfield is not None:  # stars render fast enough exactly
            return self.frame(k)
        cfg = self.cfg
        if cfg.sensor is not None:  # sensor effects are rendered by the exact renderer only
            return self.frame(k)
        L = self._fast_layers()
        cam = self.camera_matrix(self.mean_pose(k))
        img = cv2.warpAffine(L["world"], cam[:2].astype(np.float32), (cfg.width, cfg.height),
                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
        ts = self._sample_times(k)
        if cfg.water:
            wet = self._composite_water(img.astype(np.float32), cam, float(ts.mean()), L["water"])
            img = np.clip(np.round(wet), 0, 2**cfg.bit_depth - 1).astype(img.dtype)
        inv = np.linalg.inv(cam)
        if cfg.rotator:
            side = self.rot_tex.shape[0]
            locals_ = []
            for t in ts:
                ang = math.radians(cfg.rotator_dps) * t
                locals_.append(_affine(_rot(-ang), np.array([side / 2, side / 2]) - _rot(-ang) @ self.rot_center) @ cam)
            self._fast_object(img, L["rot"], locals_, [self.rot_center] * len(ts), self.rot_r, inv)
        if cfg.sprite:
            side = self.sprite_tex.shape[0]
            centers = [self.sprite_start + self.sprite_dir * cfg.sprite_speed_px_s * t for t in ts]
            locals_ = [_affine(np.eye(2), np.array([side / 2, side / 2]) - c) @ cam for c in centers]
            self._fast_object(img, L["sprite"], locals_, centers, self.sprite_r, inv)
        dy, dx = (int(v) for v in self._rng.integers(0, L["pad"], 2))
        cv2.add(img, L["noise_up"][dy:dy + cfg.height, dx:dx + cfg.width], dst=img)
        dy, dx = (int(v) for v in self._rng.integers(0, L["pad"], 2))
        cv2.subtract(img, L["noise_down"][dy:dy + cfg.height, dx:dx + cfg.width], dst=img)
        full = 2**cfg.bit_depth - 1
        if cfg.bit_depth not in (8, 16):
            np.minimum(img, full, out=img)
        return Frame(pixels=img, seq=k, t_start_s=k * cfg.interval_s, exposure_s=cfg.exposure_s,
                     pixel_format=cfg.pixel_format, encoding=cfg.resolved_encoding,
                     metadata={"camera": "sssi-fake", "render": "fast",
                               "shake_true": self.true_transform(k)[:2].tolist()})

    def _encoded(self, linear: np.ndarray) -> np.ndarray:
        """Noise-free encoding, rounded and clipped to the sensor's range."""
        return self.encode(np.clip(linear, 0, 1))

    def _fast_layers(self) -> dict:
        L = getattr(self, "_fast", None)
        if L is not None:
            return L
        from ..color import linear_to_srgb

        cfg = self.cfg
        L = {"world": self._encoded(self.world), "pad": 32}

        def disc(side: int, radius: float) -> np.ndarray:
            yy, xx = np.mgrid[0:side, 0:side].astype(np.float32)
            c = (side - 1) / 2 if side % 2 else side / 2 - 0.5
            return np.clip(radius - np.hypot(xx - c, yy - c) + 0.5, 0, 1).astype(np.float32)

        def premultiplied(tex: np.ndarray, radius: float) -> np.ndarray:
            """Texture times its disc mask, with the mask as the last channel: one warp moves both."""
            side = tex.shape[0]
            alpha = disc(side, radius)
            enc = self._encoded(tex).astype(np.float32)
            enc = enc if enc.ndim == 3 else enc[..., None]
            return np.ascontiguousarray(np.concatenate([enc * alpha[..., None], alpha[..., None]], axis=2))

        if cfg.rotator:
            L["rot"] = premultiplied(self.rot_tex, self.rot_r)
        if cfg.sprite:
            L["sprite"] = premultiplied(self.sprite_tex, self.sprite_r)
        if cfg.water:
            L["water"] = self._encoded(self.water_tex).astype(np.float32)
        # The sensor's noise at mid-grey (photon and read noise), in code values.
        mid = 0.5 * cfg.brightness
        sigma = math.sqrt(mid / cfg.photons_full + (cfg.read_noise_e / cfg.photons_full) ** 2)
        full = 2**cfg.bit_depth - 1
        if cfg.resolved_encoding == Encoding.SRGB:
            hi, lo = linear_to_srgb(np.array([mid + sigma, max(mid - sigma, 0.0)], np.float32))
            sigma_code = float(hi - lo) / 2 * full
        else:
            sigma_code = sigma * full
        shape = (cfg.height + L["pad"], cfg.width + L["pad"]) + ((3,) if cfg.color else ())
        rng = np.random.default_rng(cfg.seed + 2)
        noise = np.round(rng.standard_normal(shape, dtype=np.float32) * sigma_code)
        dtype = np.uint8 if cfg.bit_depth == 8 else np.uint16
        top = np.iinfo(dtype).max
        L["noise_up"] = np.clip(noise, 0, top).astype(dtype)  # added, then the other half taken away,
        L["noise_down"] = np.clip(-noise, 0, top).astype(dtype)  # both saturating: two fast passes
        self._fast = L
        return L

    def _fast_object(self, img: np.ndarray, layer: np.ndarray, locals_: list, centers: list, radius: float,
                     inv_cam: np.ndarray) -> None:
        """Composite a moving textured disc over ``img`` in place, averaged over the exposure's
        time samples (``locals_``: image -> texture maps), inside its bounding box only.
        ``layer`` is the premultiplied texture with its mask as the last channel."""
        cfg = self.cfg
        pts = np.array([(inv_cam @ np.array([c[0], c[1], 1.0]))[:2] for c in centers])
        pad = radius + 3
        x0, y0 = (int(max(0, math.floor(v))) for v in pts.min(axis=0) - pad)
        x1 = int(min(cfg.width, math.ceil(pts[:, 0].max() + pad)))
        y1 = int(min(cfg.height, math.ceil(pts[:, 1].max() + pad)))
        if x1 <= x0 or y1 <= y0:
            return
        size = (x1 - x0, y1 - y0)
        shift = _affine(np.eye(2), np.array([x0, y0], float))
        acc = None
        for loc in locals_:
            w = cv2.warpAffine(layer, (loc @ shift)[:2].astype(np.float32), size,
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT)
            acc = w if acc is None else cv2.add(acc, w, dst=acc)
        acc = acc.reshape(size[1], size[0], -1) / len(locals_)
        fg, a = acc[..., :-1], acc[..., -1:]
        roi = img[y0:y1, x0:x1]
        if roi.ndim == 2:
            fg, a = fg[..., 0], a[..., 0]
        out = roi.astype(np.float32) * (1 - a) + fg
        roi[...] = np.clip(np.round(out), 0, 2**cfg.bit_depth - 1).astype(img.dtype)

    def _truth(self, fixed_pose: bool, samples_per_s: float | None, pose_at=None) -> np.ndarray:
        cfg = self.cfg
        span = cfg.span_s
        speed = max(cfg.sprite_speed_px_s if cfg.sprite else 0.0,
                    math.radians(cfg.rotator_dps) * self.rot_r if cfg.rotator else 0.0,
                    cfg.shake_px * 2 * math.pi * cfg.shake_hz[1] if not fixed_pose else 0.0, 1.0)
        n = int(np.clip(math.ceil(span * speed / 0.5), 16, 1500)) if samples_per_s is None else int(span * samples_per_s)
        if cfg.water:
            n = max(n, 400)
        ts = (np.arange(n) + 0.5) / n * span
        ref = self.reference_pose()
        acc = None
        for t in ts:
            im = self.render(t, pose_at(t) if pose_at else ref if fixed_pose else self.pose(t))
            acc = im if acc is None else acc + im
        return (acc / n).astype(np.float32)

    def tripod_truth(self, samples_per_s: float | None = None) -> np.ndarray:
        """The long exposure a tripod at the first frame's viewpoint would have given."""
        return self._truth(True, samples_per_s)

    def tracking_truth(self, samples_per_s: float | None = None) -> np.ndarray:
        """The long exposure a camera tracking the first sprite would have given: held at the first
        frame's viewpoint, without shake, but travelling with the sprite the whole span (the sprite
        sharp where it was in the first frame, everything else streaked along the pan)."""
        ref = np.array(self.reference_pose())
        t0 = float(self._sample_times(0).mean())

        def tracking(t: float) -> tuple[float, ...]:
            p = ref.copy()
            p[:2] += self.sprite_center(t) - self.sprite_center(t0)
            return tuple(float(v) for v in p)

        return self._truth(False, samples_per_s, tracking)

    def handheld_truth(self, samples_per_s: float | None = None) -> np.ndarray:
        """The same long exposure taken hand-held: shake blur everywhere."""
        return self._truth(False, samples_per_s)

    def moving_mask(self) -> np.ndarray:
        """Where anything moves during the span, in the reference view (bool)."""
        a = self.tripod_truth(samples_per_s=None)
        cfg = self.cfg
        still = Scene(cfg.model_copy(update={"sprite": False, "rotator": False, "water": False}))
        d = np.abs(a - still.render(0, still.reference_pose()))
        if d.ndim == 3:
            d = d.max(axis=2)
        m = d > 1e-3
        return cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)


def half_moving(width: int = 1920, height: int = 1080, **overrides) -> SimConfig:
    """A burst with about half of every frame covered by moving content (measured 50-51 % at
    960x540): three large sprites, a large rotating disc and a wide patch of water, seen through
    the usual hand-held shake. For registration that must let the background decide."""
    s = min(width, height)
    cfg = dict(width=width, height=height, n_frames=8, shake_px=8 * width / 1920, shake_deg=0.4, photons_full=2000,
               seed=3, sprite=True, sprites=3, sprite_radius_px=0.15 * s, rotator=True, rotator_radius_px=0.34 * s,
               water=True, water_box=(0.02, 0.45, 0.46, 0.53))
    return SimConfig(**{**cfg, **overrides})


def moving_share(scene: Scene, k: int) -> float:
    """Share of frame k's pixels (reference view, noise-free) that moving content covers."""
    cfg = scene.cfg
    still = Scene(cfg.model_copy(update={"sprite": False, "rotator": False, "water": False}))
    a = scene.render(k * cfg.interval_s, scene.reference_pose())
    b = still.render(k * cfg.interval_s, still.reference_pose())
    d = np.abs(a - b)
    return float(np.mean((d.max(axis=2) if d.ndim == 3 else d) > 1e-3))
