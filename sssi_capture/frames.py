"""The types passed between the pipeline's stages: the ``Frame`` every driver produces, the
stacker's ``FrameReport`` and ``AlignedFrame`` (to the blur fill), its ``StackResult`` at
shutter close, and the ``StopReason`` of an exposure."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np


class Layout(str, Enum):
    MONO = "mono"
    RGB = "rgb"
    BAYER_RGGB = "bayer_rggb"
    BAYER_BGGR = "bayer_bggr"
    BAYER_GRBG = "bayer_grbg"
    BAYER_GBRG = "bayer_gbrg"

    @property
    def is_bayer(self) -> bool:
        return self.value.startswith("bayer")


class Encoding(str, Enum):
    LINEAR = "linear"
    SRGB = "srgb"


@dataclass(frozen=True)
class PixelFormat:
    """How to read ``Frame.pixels``: layout plus significant bits per sample."""

    layout: Layout
    bit_depth: int  # significant bits, e.g. 8, 12, 16; 32 means float32 in [0, 1]

    def __post_init__(self) -> None:
        if self.bit_depth not in (8, 10, 12, 14, 16, 32):
            raise ValueError(f"bit_depth {self.bit_depth} unsupported; use 8, 10, 12, 14, 16 or 32")

    @property
    def full_scale(self) -> float:
        return 1.0 if self.bit_depth == 32 else float(2**self.bit_depth - 1)

    def __str__(self) -> str:
        return f"{self.layout.value}{self.bit_depth}"


MONO8 = PixelFormat(Layout.MONO, 8)
RGB8 = PixelFormat(Layout.RGB, 8)
MONO16 = PixelFormat(Layout.MONO, 16)
RGB16 = PixelFormat(Layout.RGB, 16)


@dataclass
class Frame:
    """One short exposure as it left the camera.

    ``pixels`` is HxW (mono, Bayer) or HxWx3 (RGB order), uint8/uint16 or float32.
    """

    pixels: np.ndarray
    seq: int
    t_start_s: float
    exposure_s: float
    pixel_format: PixelFormat
    encoding: Encoding = Encoding.LINEAR
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.pixels.shape[0], self.pixels.shape[1]

    def replace(self, **changes: Any) -> "Frame":
        return dataclasses.replace(self, **changes)

    @classmethod
    def damaged(cls, seq: int, t_start_s: float, exposure_s: float, why: str, **metadata: Any) -> "Frame":
        """A placeholder for a frame that could not be decoded: the stacker rejects it as ``corrupt``
        (reported, never blended) and the burst goes on."""
        return cls(pixels=np.zeros((1, 1), np.uint8), seq=seq, t_start_s=t_start_s, exposure_s=exposure_s,
                   pixel_format=MONO8, metadata={**metadata, "corrupt": why})


# --- what the stages hand each other after the driver ------------------------------------
@dataclass
class FrameReport:
    """What happened to one frame in the stacker; goes to the sidecar and the event stream."""

    seq: int
    t_start_s: float
    exposure_s: float
    accepted: bool
    reason: str | None = None
    detail: str | None = None
    file: str | None = None  # the frame's file (a folder's, a camera's download), where it came from one
    matrix: list[list[float]] | None = None
    shift_px: float | None = None
    shift_xy_px: list[float] | None = None  # the shift as x, y (its length is shift_px)
    rotation_deg: float | None = None
    correlation: float | None = None
    iterations: int | None = None
    model: str | None = None  # motion model of ``matrix`` (2x3 euclidean/affine, 3x3 homography)
    downweighted_fraction: float | None = None  # registration points given robust weight < 0.5
    outlier_fraction: float | None = None  # registration points inside blobs of outliers (moving content)
    subject: dict[str, Any] | None = None  # align_to subject: the tracked box in this frame, its match
    # Star fields (stars.py): the frame's quality and how it was registered.
    stars: int | None = None  # stars detected above the threshold
    fwhm_px: float | None = None  # their median FWHM
    background: float | None = None  # sky level, fraction of full scale
    star_matches: int | None = None  # stars paired with the reference's
    star_rms_px: float | None = None  # their RMS misfit
    registered_by: str | None = None  # "gradient", "stars" or "stars+gradient" (star seed, gradient refined)
    timings_ms: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v is not None}


@dataclass
class AlignedFrame:
    """What the stacker hands the blur fill for each accepted frame, already in the reference view."""

    index: int
    t_mid_s: float
    exposure_s: float
    image: np.ndarray  # full resolution, linear; may be a buffer the stacker reuses: copy what you keep
    unit: float  # value of full scale in ``image``
    grey_small: np.ndarray  # aligned grey copy at the stacker's working scale (code values)
    factor: int  # full-resolution pixels per working pixel


@dataclass
class StackResult:
    """The stacker's answer at shutter close: the plain aligned mean and what went into it.

    ``image`` and ``count`` are None when no frame was accepted.
    """

    image: np.ndarray | None  # linear float32, gain x mean, in the reference view
    count: np.ndarray | None  # frames contributing per pixel (uint16)
    reports: list[FrameReport]
    reference_seq: int | None
    integrated_exposure_s: float  # sum of the accepted frames' exposures
    gain: float = 1.0
    registration: dict[str, Any] = field(default_factory=dict)  # model asked and used, auto's trial
    merge: dict[str, Any] = field(default_factory=lambda: {"rule": "mean"})  # rule, samples rejected
    calibration: dict[str, Any] | None = None  # masters applied, dark scale, hot pixels corrected

    @property
    def accepted(self) -> int:
        return sum(1 for r in self.reports if r.accepted)

    @property
    def rejected(self) -> int:
        return len(self.reports) - self.accepted

    def summary(self) -> dict[str, Any]:
        """The stacking part of an exposure's summary (sidecar, ``result``)."""
        by_reason: dict[str, int] = {}
        for r in self.reports:
            if not r.accepted:
                by_reason[r.reason or "?"] = by_reason.get(r.reason or "?", 0) + 1
        down = [r.downweighted_fraction for r in self.reports if r.accepted and r.downweighted_fraction is not None]
        blobs = [r.outlier_fraction for r in self.reports if r.accepted and r.outlier_fraction is not None]
        reg = {**self.registration,
               "downweighted_fraction_mean": round(float(np.mean(down)), 4) if down else None,
               "downweighted_fraction_max": round(float(np.max(down)), 4) if down else None,
               "outlier_fraction_mean": round(float(np.mean(blobs)), 4) if blobs else None,
               "frames_reweighted": sum(1 for d in down if d > 0)}
        return {"frames_accepted": self.accepted, "frames_rejected": self.rejected,
                "rejected_by_reason": by_reason, "integrated_exposure_s": round(self.integrated_exposure_s, 6),
                "registration": reg, "merge": self.merge,
                **({"calibration": self.calibration} if self.calibration is not None else {})}


class StopReason(str, Enum):
    """Why an exposure ended; shared by the pipeline, the daemon and the wire protocol."""

    COMPLETE = "complete"
    ABORTED = "aborted"  # asked to stop (abort command, SIGTERM)
    INTERRUPTED = "interrupted"  # Ctrl-C at the command line
    DISCONNECTED = "disconnected"  # the camera went away
    CAMERA_ERROR = "camera_error"  # the driver failed
    STALL = "stall"  # the camera stopped delivering frames
    FAILED = "failed"  # a pipeline stage failed; the error names it

    @property
    def camera_lost(self) -> bool:
        """The camera must be closed and opened again before the next exposure."""
        return self in (StopReason.DISCONNECTED, StopReason.CAMERA_ERROR, StopReason.STALL)


class InputRefused(ValueError):
    """What was asked cannot be done on these frames (a subject box outside them, say), found once
    the first frame is seen; the message names the fix and is shown as it is, not as a crash."""


class StageFailed(RuntimeError):
    """A pipeline stage raised; ``stage`` names it (one of ``sssi_capture.faults.POINTS``)."""

    def __init__(self, stage: str, cause: BaseException):
        from .faults import STAGE_NAMES
        from .install import MissingPackage

        self.stage = stage
        self.cause = cause
        # Bad usage, or a package to install: the message is the fix, not a stage's crash.
        super().__init__(str(cause) if isinstance(cause, (InputRefused, MissingPackage)) else
                         f"{STAGE_NAMES.get(stage, stage)} failed: {type(cause).__name__}: {cause}")
