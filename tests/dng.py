"""Tiny DNG writer for tests (pidng): a linear RGB image -> RGGB Bayer mosaic -> DNG bytes."""
from __future__ import annotations

import numpy as np

BLACK = 256
WHITE = 4095


def mosaic_rggb(rgb_linear: np.ndarray, bits: int = 12) -> np.ndarray:
    h, w = rgb_linear.shape[0] // 2 * 2, rgb_linear.shape[1] // 2 * 2
    x = rgb_linear[:h, :w]
    m = np.empty((h, w), np.float32)
    m[0::2, 0::2] = x[0::2, 0::2, 0]
    m[0::2, 1::2] = x[0::2, 1::2, 1]
    m[1::2, 0::2] = x[1::2, 0::2, 1]
    m[1::2, 1::2] = x[1::2, 1::2, 2]
    return np.round(BLACK + np.clip(m, 0, 1) * (WHITE - BLACK)).astype(np.uint16)


def dng_tags(bayer: np.ndarray, bits: int = 12):
    """pidng's tags for a 12-bit RGGB mosaic (add capture time and exposure to taste)."""
    from pidng.core import DNGTags, Tag
    from pidng.defs import CFAPattern, DNGVersion, PhotometricInterpretation

    h, w = bayer.shape
    t = DNGTags()
    t.set(Tag.ImageWidth, w)
    t.set(Tag.ImageLength, h)
    t.set(Tag.TileWidth, w)
    t.set(Tag.TileLength, h)
    t.set(Tag.Orientation, 1)
    t.set(Tag.PhotometricInterpretation, PhotometricInterpretation.Color_Filter_Array)
    t.set(Tag.SamplesPerPixel, 1)
    t.set(Tag.BitsPerSample, bits)
    t.set(Tag.CFARepeatPatternDim, [2, 2])
    t.set(Tag.CFAPattern, CFAPattern.RGGB)
    t.set(Tag.BlackLevel, BLACK)
    t.set(Tag.WhiteLevel, WHITE)
    # XYZ (D65) -> camera RGB; the "camera" here sees linear sRGB primaries, so this is XYZ -> sRGB.
    xyz_to_srgb = [3.2406, -1.5372, -0.4986, -0.9689, 1.8758, 0.0415, 0.0557, -0.2040, 1.0570]
    t.set(Tag.ColorMatrix1, [[int(round(v * 10000)), 10000] for v in xyz_to_srgb])
    t.set(Tag.CalibrationIlluminant1, 21)
    t.set(Tag.AsShotNeutral, [[1, 1], [1, 1], [1, 1]])
    t.set(Tag.BaselineExposure, [[0, 1]])
    t.set(Tag.Make, "sssi")
    t.set(Tag.Model, "test")
    t.set(Tag.DNGVersion, DNGVersion.V1_4)
    t.set(Tag.DNGBackwardVersion, DNGVersion.V1_2)
    t.set(Tag.PreviewColorSpace, 1)
    return t


def dng_bytes(bayer: np.ndarray, bits: int = 12) -> bytes:
    from pidng.core import RAW2DNG

    t = dng_tags(bayer, bits)
    r = RAW2DNG()
    r.options(t, path="", compress=False)
    return bytes(r.convert(bayer))
