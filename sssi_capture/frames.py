"""The frame dataclass that every driver produces and the stacker consumes."""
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
