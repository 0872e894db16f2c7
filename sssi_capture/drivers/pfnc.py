"""Unpacking GenICam's packed pixel formats (PFNC and GigE Vision's own) to one uint16 a pixel.

Two bit layouts, both of them a continuous stream of pixels with no padding at the end of a line:

- the PFNC ``p`` formats (``Mono10p``, ``Mono12p``, ``BayerRG12p`` ...): pixels packed least significant
  bit first, pixel k in bits ``k*bits`` onwards of the little-endian byte stream (Mono12p: byte 0 is
  p0[7:0], byte 1 p0[11:8] in its low nibble and p1[3:0] in its high one, byte 2 p1[11:4]);
- GigE Vision's ``Packed`` formats (``Mono10Packed``, ``Mono12Packed``, ``BayerRG12Packed`` ...): two
  pixels in three bytes, each pixel's high bits in a byte of its own and the low bits of both in the
  middle byte (Mono12Packed: byte 0 is p0[11:4], byte 1 p0[3:0] in its low nibble and p1[3:0] in its
  high one, byte 2 p1[11:4]; Mono10Packed the same with 2 low bits at bits 0-1 and 4-5).
"""
from __future__ import annotations

import cv2
import numpy as np

_BAYER = ("BayerRG", "BayerBG", "BayerGR", "BayerGB")

#: format name -> (significant bits, "p" for PFNC's LSB-first stream or "gv" for GigE Vision's Packed)
PACKED: dict[str, tuple[int, str]] = {
    **{f"{base}{bits}p": (bits, "p") for base in ("Mono", *_BAYER) for bits in (10, 12)},
    **{f"{base}{bits}Packed": (bits, "gv") for base in ("Mono", *_BAYER) for bits in (10, 12)},
}

# pixels and bytes in one group of each layout
_GROUP = {(10, "p"): (4, 5), (12, "p"): (2, 3), (10, "gv"): (2, 3), (12, "gv"): (2, 3)}


def packed_size(name: str, n_pixels: int) -> int:
    """Bytes that ``n_pixels`` pixels of the packed format ``name`` take (the last group may be partial)."""
    bits, scheme = PACKED[name]
    px, nb = _GROUP[(bits, scheme)]
    whole, part = divmod(n_pixels, px)
    return whole * nb + (-(-part * bits // 8) if part else 0)


def unpack(data, name: str, n_pixels: int) -> np.ndarray:
    """The first ``n_pixels`` pixels of ``data`` (bytes-like, at least :func:`packed_size` long) in the
    packed format ``name``, one uint16 each, in the order the camera sent them.

    Each pixel of a group lies within a 16-bit window of the group's bytes, so a pixel position is
    one strided little-endian uint16 view of the buffer, shifted and masked, and ``cv2.merge``
    interleaves the positions: no per-byte widening. Measured, 1080p Mono12p, one thread, under
    load, with the stacker's allocator setting (``_malloc.py``): 2.6 ms against 7.9 ms for
    widening every byte to uint16 first.

    Raises
    ------
    ValueError
        When ``data`` is shorter than ``n_pixels`` need.
    """
    bits, scheme = PACKED[name]
    px, nb = _GROUP[(bits, scheme)]
    need = packed_size(name, n_pixels)
    raw = np.frombuffer(data, np.uint8)
    if raw.size < need:
        raise ValueError(f"{name}: {n_pixels} pixels take {need} bytes, got {raw.size}")
    whole, part = divmod(n_pixels, px)
    out = np.empty(n_pixels, np.uint16)
    if whole:
        planes = [p.reshape(1, -1) for p in _positions(raw, whole, bits, scheme, px, nb)]
        dst = out[:whole * px].reshape(1, whole, px)
        done = cv2.merge(planes, dst=dst)
        if done is not dst:  # OpenCV chose its own buffer
            dst[...] = done.reshape(dst.shape)
    if part:  # the last, partial group: padded with zeros to a whole one
        tail = np.zeros(nb, np.uint8)
        tail[:need - whole * nb] = raw[whole * nb:need]
        out[whole * px:] = np.concatenate(_positions(tail, 1, bits, scheme, px, nb))[:part]
    return out


def _positions(raw: np.ndarray, groups: int, bits: int, scheme: str, px: int, nb: int) -> list[np.ndarray]:
    """Pixel k of each of ``groups`` whole groups at the start of ``raw``, for k < ``px`` (uint16 each)."""
    def window(offset: int) -> np.ndarray:  # bytes offset and offset+1 of each group, little-endian
        return np.ndarray((groups,), np.dtype("<u2"), raw, offset, (nb,))

    mask = np.uint16((1 << bits) - 1)
    if scheme == "p":  # pixel k starts at bit k * bits of the group
        out = []
        for k in range(px):
            p = np.right_shift(window(k * bits // 8), k * bits % 8)
            out.append(np.bitwise_and(p, mask, out=p))
        return out
    # GigE Vision: high bits in bytes 0 and 2, both pixels' low bits in byte 1 (p0's at 0, p1's at 4)
    hi, lo = bits - 8, np.uint16((1 << (bits - 8)) - 1)
    w0, w1 = window(0), window(1)
    p0 = np.left_shift(np.bitwise_and(w0, np.uint16(0xFF)), hi)
    p0 |= np.right_shift(w0, 8) & lo
    p1 = np.left_shift(np.right_shift(w1, 8), hi)
    p1 |= np.right_shift(w1, 4) & lo
    return [p0, p1]
