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
    groups = -(-n_pixels // px)
    g = np.zeros((groups, nb), np.uint16)
    g.reshape(-1)[:need] = raw[:need]  # a partial last group padded with zeros
    b = [g[:, i] for i in range(nb)]
    if scheme == "gv":
        low = (b[1] & 0x0F, b[1] >> 4) if bits == 12 else (b[1] & 0x03, (b[1] >> 4) & 0x03)
        shift = bits - 8
        cols = ((b[0] << shift) | low[0], (b[2] << shift) | low[1])
    elif bits == 12:
        cols = (b[0] | (b[1] & 0x0F) << 8, b[1] >> 4 | b[2] << 4)
    else:  # 10p: four pixels in five bytes
        cols = (b[0] | (b[1] & 0x03) << 8, b[1] >> 2 | (b[2] & 0x0F) << 6, b[2] >> 4 | (b[3] & 0x3F) << 4,
                b[3] >> 6 | b[4] << 2)
    return np.stack(cols, axis=1).reshape(-1)[:n_pixels]
