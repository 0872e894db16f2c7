"""Dense optical flow for the gap fill and the timing estimate: OpenCV's DIS, on images of any size.

OpenCV's DIS (5.1) kills the process with a segfault on short, wide images (measured, presets
FAST and ULTRAFAST: heights 12-14 px at widths 40-1024, heights 16-31 px at most widths from 128
(16 x 512 did not); none from 32 px up, at widths 32-4096 and with MEDIUM too, nor on tall narrow
images). A moving region's box at flow scale can be that shape (56 x 332 px at 1080p, 28 x 166 at
flow scale, crashed `sssi stack`), and so can a machine-vision camera's strip of rows, so every
DIS call goes through :func:`dis_flow`.
"""
from __future__ import annotations

import cv2
import numpy as np

#: Images are padded to at least this many rows and columns before DIS sees them.
MIN_SIDE_PX = 32


def dis_flow(dis: cv2.DISOpticalFlow, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Flow from ``a`` to ``b`` (8-bit grey, same size), HxWx2 float32, as ``dis.calc(a, b, None)``.

    An image under ``MIN_SIDE_PX`` in either direction is padded to it by reflection (on its
    bottom and right), and the flow of the padding dropped: the flow of the image itself is
    what DIS gives with that much more context, instead of a crash."""
    h, w = a.shape[:2]
    if h >= MIN_SIDE_PX and w >= MIN_SIDE_PX:
        return dis.calc(a, b, None)
    pad_y, pad_x = max(0, MIN_SIDE_PX - h), max(0, MIN_SIDE_PX - w)
    pa = cv2.copyMakeBorder(a, 0, pad_y, 0, pad_x, cv2.BORDER_REFLECT)
    pb = cv2.copyMakeBorder(b, 0, pad_y, 0, pad_x, cv2.BORDER_REFLECT)
    return np.ascontiguousarray(dis.calc(pa, pb, None)[:h, :w])
