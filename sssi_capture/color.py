"""Decoding camera values to linear light (and back, for previews).

Everything downstream of the driver works in linear light, float32, scaled so that
the pixel format's full scale is 1.0.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from .frames import Encoding, Frame, Layout

_BAYER_TO_RGB = {
    Layout.BAYER_RGGB: cv2.COLOR_BayerRG2RGB,
    Layout.BAYER_BGGR: cv2.COLOR_BayerBG2RGB,
    Layout.BAYER_GRBG: cv2.COLOR_BayerGR2RGB,
    Layout.BAYER_GBRG: cv2.COLOR_BayerGB2RGB,
}


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """Inverse sRGB transfer function on values in [0, 1]."""
    v = np.asarray(v, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(v: np.ndarray) -> np.ndarray:
    """sRGB transfer function on linear values in [0, 1] (clipped)."""
    v = np.clip(np.asarray(v, dtype=np.float32), 0.0, 1.0)
    return np.where(v <= 0.0031308, v * 12.92, 1.055 * np.power(v, 1 / 2.4) - 0.055).astype(np.float32)


@lru_cache(maxsize=16)
def decode_lut(bit_depth: int, encoding: Encoding) -> np.ndarray:
    """Table from integer code value to linear float32 in [0, 1]."""
    n = 2**bit_depth
    # A 16-bit container may hold fewer significant bits; clamp codes above full scale.
    codes = np.minimum(np.arange(2 ** (8 if bit_depth <= 8 else 16)), n - 1)
    v = (codes / (n - 1)).astype(np.float32)
    return srgb_to_linear(v) if encoding == Encoding.SRGB else v


@lru_cache(maxsize=16)
def decode_lut_u16(bit_depth: int, encoding: Encoding) -> np.ndarray:
    """Table from code value to linear light as uint16 (65535 = full scale).

    16 linear bits keep sRGB's darkest steps apart (code 1 -> 20) at half the
    memory and bandwidth of float32, which matters for 24 MP frames. Linear codes are scaled in
    float64, so that each is the nearest step (float32 put 3 of 4096 12-bit codes one step off).
    """
    if encoding == Encoding.LINEAR:
        n = 2**bit_depth
        codes = np.minimum(np.arange(2 ** (8 if bit_depth <= 8 else 16)), n - 1)
        return np.round(codes * (65535.0 / (n - 1))).astype(np.uint16)
    return np.round(decode_lut(bit_depth, encoding) * 65535.0).astype(np.uint16)


def is_linear_u16(pixels: np.ndarray, bit_depth: int, encoding: Encoding) -> bool:
    """The pixels are already linear uint16 at full scale 65535: linearize_u16 returns them as they are."""
    return pixels.dtype == np.uint16 and bit_depth == 16 and encoding == Encoding.LINEAR


def linearize_u16(pixels: np.ndarray, bit_depth: int, encoding: Encoding, out: np.ndarray | None = None) -> np.ndarray:
    """Code values to linear uint16 (65535 = full scale); a no-op for 16-bit linear data."""
    if is_linear_u16(pixels, bit_depth, encoding):
        return pixels
    if pixels.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"pixel dtype {pixels.dtype} has no integer linear form; use linearize()")
    if encoding == Encoding.LINEAR and (out is None or out.flags.c_contiguous):
        if pixels.dtype == np.uint8 and bit_depth == 8:
            return _times_257(pixels, out)
        # Not for one pixel (OpenCV takes a 1x1 array for a scalar, and swaps the operands) nor in place
        # (the first pass would overwrite the codes the second reads): the LUT does both right.
        if pixels.dtype == np.uint16 and pixels.size > 1 and (out is None or not np.may_share_memory(pixels, out)):
            return _widen_u16(pixels, bit_depth, out)
    return _apply_lut(pixels, decode_lut_u16(bit_depth, encoding), out)


def _times_257(pixels: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    """Linear 8-bit codes to uint16, ``v * 257`` (= round(v / 255 * 65535), what the LUT holds).

    Both bytes of ``v * 257`` are ``v``, so the result is the frame interleaved with itself: one
    ``cv2.merge`` of two byte planes into the result's bytes, whatever the byte order. Measured,
    1080p mono8, one thread: 0.40 ms against 1.5 ms for ``cv2.LUT`` to uint16 (0.46 ms numpy's
    multiply), a pass the 8-bit per-frame path makes on every frame."""
    if out is None:
        out = np.empty(pixels.shape, np.uint16)
    rows = pixels.shape[0]
    plane = pixels.reshape(rows, -1)  # channels side by side: merge takes one-channel planes
    pair = out.reshape(rows, -1).view(np.uint8).reshape(rows, plane.shape[1], 2)
    done = cv2.merge([plane, plane], dst=pair)
    if done is not pair:  # OpenCV chose its own buffer: keep ours right
        pair[...] = done
    return out


def _widen_u16(pixels: np.ndarray, bit_depth: int, out: np.ndarray | None) -> np.ndarray:
    """Linear ``bit_depth``-bit codes in uint16 (Mono10/12/14) to full scale, exactly as the LUT.

    ``round(v * 65535 / (2^b - 1))`` is ``v * 2^(16-b) + round(v * r)`` with
    ``r = (2^(16-b) - 1) / (2^b - 1)``, the first term an integer. ``v * r`` is never within
    ``1 / (2 (2^b - 1))`` of a half (``2^b - 1`` is odd) and is at most ``2^(16-b)``, so
    OpenCV's float scale rounds it right; the sum is an integer below 2^16, exact in float32.
    Two vectorised passes instead of numpy's gather through a 4096-entry table: measured
    1080p Mono12, one thread, about 0.8 ms against 6.8 ms on random codes (the gather's worst
    case; on smooth frames the stacker's pipeline gained about 5 ms a frame)."""
    if out is None:
        out = np.empty(pixels.shape, np.uint16)
    k = 1 << (16 - bit_depth)
    plane = pixels.reshape(pixels.shape[0], -1)  # one channel: OpenCV's scalars fill channel 0 only
    dst = out.reshape(plane.shape)
    cv2.multiply(plane, 1, dst=dst, scale=(k - 1) / (2**bit_depth - 1))
    cv2.addWeighted(plane, float(k), dst, 1.0, 0.0, dst=dst)
    return out


def _apply_lut(pixels: np.ndarray, lut: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    """``lut[pixels]``: OpenCV's LUT for 8-bit codes, numpy's take for 16-bit ones."""
    if pixels.dtype == np.uint8:
        return cv2.LUT(pixels, lut, dst=out) if out is not None else cv2.LUT(pixels, lut)
    if out is None:
        return lut[pixels]
    np.take(lut, pixels, out=out)
    return out


def demosaic(frame: Frame) -> np.ndarray:
    """Bayer mosaic to RGB, in the integer domain (cheap bilinear, OpenCV)."""
    return cv2.cvtColor(frame.pixels, _BAYER_TO_RGB[frame.pixel_format.layout])


# Where R and B sit in each 2x2 Bayer quad, (row, col); the greens are the other two.
_BAYER_RB = {Layout.BAYER_RGGB: ((0, 0), (1, 1)), Layout.BAYER_BGGR: ((1, 1), (0, 0)),
             Layout.BAYER_GRBG: ((0, 1), (1, 0)), Layout.BAYER_GBRG: ((1, 0), (0, 1))}


def bayer_half(frame: Frame) -> np.ndarray:
    """Bayer mosaic to half-size RGB by binning each 2x2 quad (no interpolation): stacking in
    the Bayer domain, at a quarter of the samples, for cameras too fast to demosaic every frame."""
    p = frame.pixels
    h, w = p.shape[0] // 2 * 2, p.shape[1] // 2 * 2
    (ry, rx), (by, bx) = _BAYER_RB[frame.pixel_format.layout]
    g = [(y, x) for y in (0, 1) for x in (0, 1) if (y, x) not in ((ry, rx), (by, bx))]
    wide = np.uint32 if p.dtype == np.uint16 else np.uint16
    green = ((p[g[0][0]:h:2, g[0][1]:w:2].astype(wide) + p[g[1][0]:h:2, g[1][1]:w:2] + 1) >> 1).astype(p.dtype)
    return np.dstack([p[ry:h:2, rx:w:2], green, p[by:h:2, bx:w:2]])


def to_display_ready(frame: Frame) -> np.ndarray:
    """Integer (or float) pixels in RGB or mono, Bayer demosaicked; encoding unchanged."""
    return demosaic(frame) if frame.pixel_format.layout.is_bayer else frame.pixels


def linearize(pixels: np.ndarray, bit_depth: int, encoding: Encoding, out: np.ndarray | None = None) -> np.ndarray:
    """Code values to linear float32 in [0, 1], through a lookup table.

    Parameters
    ----------
    pixels : ndarray
        uint8, uint16 or float32 values.
    bit_depth : int
        Significant bits (32 for float input already in [0, 1]).
    encoding : Encoding
        ``SRGB`` values are decoded with the sRGB curve; ``LINEAR`` are only scaled.
    out : ndarray, optional
        Preallocated float32 destination of the same shape (saves an allocation per frame).
    """
    if pixels.dtype == np.float32:
        res = srgb_to_linear(pixels) if encoding == Encoding.SRGB else pixels
        if out is not None:
            np.copyto(out, res)
            return out
        return res
    if pixels.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"pixel dtype {pixels.dtype} unsupported; drivers must deliver uint8, uint16 or float32")
    return _apply_lut(pixels, decode_lut(bit_depth, encoding), out)


def frame_to_linear(frame: Frame) -> np.ndarray:
    """Full-resolution linear float32 image of a frame (demosaicked if Bayer)."""
    return linearize(to_display_ready(frame), frame.pixel_format.bit_depth, frame.encoding)
