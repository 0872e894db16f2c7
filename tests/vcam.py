"""libgphoto2's virtual PTP camera as a test camera.

The ``vusb`` iolib in the gphoto2 wheel serves the first ``.jpg`` in ``VCAMERADIR`` on
every capture. Its size is fixed when the camera is initialised, but its bytes are read
again on every download, so ``VirtualCamFeeder`` overwrites that file in place, at a
constant size padded with zeros, before each download: each capture then delivers the
next frame of a simulated burst (JPEG or DNG bytes alike). The driver calls
``before_download(k)`` just before fetching frame k.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

SLOT = "frame.jpg"


def enable(vcam_dir: Path) -> None:
    """Switch libgphoto2 to the virtual camera; call before the first camera is opened."""
    from sssi_capture.drivers.gphoto import use_virtual_camera

    use_virtual_camera(vcam_dir)


def jpeg_bytes(rgb: np.ndarray, quality: int = 92) -> bytes:
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def with_exif(jpeg: bytes, exposure_s: float, when: str, subsec: str | None) -> bytes:
    """``jpeg`` with an EXIF block as a camera writes it: ExposureTime, DateTimeOriginal
    ("YYYY:MM:DD HH:MM:SS") and, if given, SubSecTimeOriginal (up to 3 digits)."""
    import struct

    den = round(1 / exposure_s)
    tags = [(0x829A, 5, 1, 68), (0x9003, 2, 20, 76)]
    if subsec is not None:
        tags.append((0x9291, 2, len(subsec) + 1, int.from_bytes(subsec.encode().ljust(4, b"\0"), "little")))
    ifd0 = struct.pack("<H", 1) + struct.pack("<HHII", 0x8769, 4, 1, 26) + struct.pack("<I", 0)
    exif = struct.pack("<H", len(tags)) + b"".join(struct.pack("<HHII", *t) for t in tags) + struct.pack("<I", 0)
    exif = exif.ljust(68 - 26, b"\0")
    tiff = b"II*\0" + struct.pack("<I", 8) + ifd0 + exif + struct.pack("<II", 1, den) + when.encode() + b"\0"
    body = b"Exif\0\0" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body + jpeg[2:]


class VirtualCamFeeder:
    """Serves ``payloads[k]`` for capture k through the virtual camera's one file."""

    def __init__(self, vcam_dir: Path, payloads: list[bytes], slot_bytes: int | None = None):
        self.dir = Path(vcam_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.payloads = payloads
        self.size = slot_bytes or max(len(p) for p in payloads) + 4096
        if max(len(p) for p in payloads) > self.size:
            raise ValueError("a payload is larger than the slot")
        self.served: list[int] = []
        self.write(payloads[0])

    def write(self, data: bytes) -> None:
        path = self.dir / SLOT
        mode = "r+b" if path.exists() else "wb"
        with open(path, mode) as f:  # in place: same inode, same size
            f.write(data + b"\0" * (self.size - len(data)))
            f.truncate(self.size)

    def before_download(self, k: int) -> None:
        self.served.append(k)
        self.write(self.payloads[k % len(self.payloads)])
