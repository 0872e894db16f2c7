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

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..frames import Encoding, Frame, Layout, PixelFormat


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
    texture: str = Field("rich", pattern="^(rich|flat)$")
    seed: int = 0
    subsamples: int = Field(3, ge=1, le=64, description="time samples inside one exposure")

    @model_validator(mode="after")
    def _check(self) -> "SimConfig":
        if self.bit_depth not in (8, 12, 16):
            raise ValueError("bit_depth must be 8, 12 or 16")
        if self.exposure_s > self.interval_s:
            raise ValueError("exposure_s must not exceed interval_s (the frame period)")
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
        self.sprite_start = np.array([self.margin + cfg.width * 0.15, self.margin + cfg.height * 0.35])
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

    # --- camera pose -------------------------------------------------------
    def pose(self, t: float) -> tuple[float, ...]:
        """Tremor (tx, ty, theta) at time t, and (pitch, yaw) in radians after them when the camera tilts."""
        out = []
        for (freqs, phases, weights), amp in zip(self._waves, (self.cfg.shake_px, self.cfg.shake_px, math.radians(self.cfg.shake_deg))):
            out.append(float(amp * np.sum(weights * np.sin(2 * math.pi * freqs * t + phases))))
        if self.cfg.shake_tilt_deg:
            amp = math.radians(self.cfg.shake_tilt_deg)
            out += [float(amp * np.sum(w * np.sin(2 * math.pi * f * t + p))) for f, p, w in self._tilt_waves]
        return tuple(out)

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

    def _composite_water(self, img: np.ndarray, cam: np.ndarray, t: float) -> np.ndarray:
        """Fast non-rigid motion: the patch's texture churns under a time-varying displacement."""
        x0, y0, w, h = self.water_box
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        dx = np.zeros_like(xx)
        dy = np.zeros_like(yy)
        for (k, amp, ph, om) in self._water_waves:
            arg = k[0] * xx + k[1] * yy + om * 2 * math.pi * t + ph
            dx += amp * np.sin(arg)
            dy += amp * np.cos(1.3 * arg)
        patch = cv2.remap(self.water_tex, xx + 20 + dx, yy + 20 + dy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        local = _affine(np.eye(2), np.array([-x0, -y0], float)) @ cam
        warped = self._warp(patch, local, cv2.BORDER_CONSTANT)
        box = np.zeros((h, w), np.float32)
        box[2:-2, 2:-2] = 1
        return self._over(img, warped, self._warp(box, local, cv2.BORDER_CONSTANT))

    def expose(self, k: int) -> np.ndarray:
        """Noise-free linear image integrated over frame k's exposure (hand-held)."""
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
        pix = self.encode(self.add_noise(self.expose(k)))
        return Frame(pixels=pix, seq=k, t_start_s=k * cfg.interval_s, exposure_s=cfg.exposure_s,
                     pixel_format=cfg.pixel_format, encoding=cfg.resolved_encoding,
                     metadata={"camera": "sssi-fake",
                               "shake_true": self.true_transform(k)[:3 if self.projective else 2].tolist()})

    def _truth(self, fixed_pose: bool, samples_per_s: float | None) -> np.ndarray:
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
            im = self.render(t, ref if fixed_pose else self.pose(t))
            acc = im if acc is None else acc + im
        return (acc / n).astype(np.float32)

    def tripod_truth(self, samples_per_s: float | None = None) -> np.ndarray:
        """The long exposure a tripod at the first frame's viewpoint would have given."""
        return self._truth(True, samples_per_s)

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
