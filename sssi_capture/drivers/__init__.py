"""Camera drivers. Each one yields :class:`sssi_capture.frames.Frame` objects.

``open_driver("fake")``, ``open_driver("gphoto")``, ``open_driver("aravis:Fake_1")``,
``open_driver("v4l2:/dev/video0")``. Hardware drivers import lazily so that a
missing optional dependency only matters when that camera is asked for.
"""
from __future__ import annotations

from typing import Any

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


def list_cameras() -> list[dict[str, Any]]:
    """Every camera the drivers find: ``id`` (what ``--camera`` takes), ``driver``, ``model``, and
    ``port`` (gphoto2), ``address`` (Aravis) or the device node (V4L2). A driver whose optional
    package is missing appears once, ``available: false``, with why."""
    found: list[dict[str, Any]] = [{"id": "fake", "driver": "fake", "model": "sssi simulated camera",
                                    "available": True}]
    for kind in ("gphoto", "aravis", "v4l2"):
        try:
            import importlib

            m = importlib.import_module(f"sssi_capture.drivers.{kind}")
            for c in m.list_cameras():
                ident = c["id"]
                extra = {k: v for k, v in c.items() if k != "id"}
                if kind == "v4l2":
                    extra.setdefault("port", ident)
                found.append({"id": f"{kind}:{ident}", "driver": kind, "available": True, **extra})
        except Exception as e:  # a missing optional dependency just means none of that kind
            # A missing package's message (ours) is its whole install command; anything else, its start.
            why = str(e) if isinstance(e, ImportError) else str(e)[:200]
            found.append({"id": kind, "driver": kind, "available": False, "why": why})
    return found


__all__ = [
    "CameraDisconnected",
    "CameraError",
    "Driver",
    "DriverStats",
    "SettingInfo",
    "UnsupportedSetting",
    "list_cameras",
    "open_driver",
]
