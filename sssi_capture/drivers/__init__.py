"""Camera drivers. Each one yields :class:`sssi_capture.frames.Frame` objects.

``open_driver("fake")``, ``open_driver("gphoto")``, ``open_driver("aravis:Fake_1")``,
``open_driver("v4l2:/dev/video0")``. Hardware drivers import lazily so that a
missing optional dependency only matters when that camera is asked for.
"""
from __future__ import annotations

from .base import CameraDisconnected, CameraError, Driver, DriverStats, SettingInfo, UnsupportedSetting


def open_driver(spec: str, **options) -> Driver:
    """Make a driver from a ``kind[:id]`` spec; the caller opens it (``with drv:``)."""
    kind, _, ident = spec.partition(":")
    if kind == "fake":
        from ..sim.camera import SyntheticCamera

        return SyntheticCamera(**options)
    if kind == "replay":
        from .fake import ReplayCamera

        return ReplayCamera(ident, **options)
    if kind == "gphoto":
        from .gphoto import GPhotoCamera

        return GPhotoCamera(ident or None, **options)
    if kind == "aravis":
        from .aravis import AravisCamera

        return AravisCamera(ident or None, **options)
    if kind == "v4l2":
        from .v4l2 import V4L2Camera

        return V4L2Camera(ident or "/dev/video0", **options)
    raise CameraError(f"unknown camera kind {kind!r}; use fake, replay:DIR, gphoto[:MODEL], aravis[:ID] or v4l2[:/dev/videoN]")


__all__ = [
    "CameraDisconnected",
    "CameraError",
    "Driver",
    "DriverStats",
    "SettingInfo",
    "UnsupportedSetting",
    "open_driver",
]
