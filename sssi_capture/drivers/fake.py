"""The replay camera: a folder of frames or a video, delivered as a burst like a real driver's.

The simulated camera (synthetic bursts with truth and injectable faults) is in
``sssi_capture.sim.camera``; ``open_driver("fake")`` gives it.
"""
from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Any, Iterator

import cv2

from ..decode import IMAGE_SUFFIXES, VIDEO_SUFFIXES, DecodeError, read_exif, read_image
from ..frames import Encoding, Frame, Layout, PixelFormat
from .base import CameraError, DriverBase, SettingInfo


def _natural_key(p: Path) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def list_burst_files(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
                   and not p.name.startswith(("truth", "."))), key=_natural_key)


class ReplayCamera(DriverBase):
    """Replays a folder of images or a video file as a burst, in order.

    Timing comes from ``burst.json`` in the folder (written by ``sssi simulate`` and by
    kept raw bursts) when present, else from ``fps`` and ``exposure_s``.

    Parameters
    ----------
    path : str
        Folder of PNG/TIFF/JPEG/RAW frames, or a video file.
    fps : float, optional
        Source frame rate (default: the video's, or 30).
    exposure_s : float, optional
        Exposure of each frame (default: 1/fps, i.e. no gap).
    step : int
        Take every step-th frame (so the burst has real gaps).
    encoding : Encoding, optional
        Override: 8-bit files and video are sRGB by default, 16-bit are linear.
    realtime : bool
        Deliver at the source pace.
    """

    name = "replay"

    def __init__(self, path: str, fps: float | None = None, exposure_s: float | None = None, step: int = 1,
                 encoding: Encoding | str | None = None, realtime: bool = False, start: int = 0,
                 max_frames: int | None = None):
        super().__init__()
        self.path = Path(path)
        self.step = max(1, int(step))
        self.start = start
        self.max_frames = max_frames
        self.encoding = Encoding(encoding) if encoding else None
        self.realtime = realtime
        self.files: list[Path] = []
        self.meta: dict[str, Any] = {}
        self._fps = fps
        self._exposure_s = exposure_s

    def open(self) -> None:
        p = self.path
        if not p.exists():
            raise CameraError(f"input {p} does not exist; give a folder of frames or a video file")
        if p.is_dir():
            self.files = list_burst_files(p)
            if not self.files:
                raise CameraError(f"input folder {p} has no frames ({', '.join(sorted(IMAGE_SUFFIXES))})")
            if (p / "burst.json").exists():
                self.meta = json.loads((p / "burst.json").read_text())
        elif p.suffix.lower() in VIDEO_SUFFIXES:
            cap = cv2.VideoCapture(str(p))
            if not cap.isOpened():
                raise CameraError(f"cannot open video {p}; is it a valid {p.suffix} file?")
            self._fps = self._fps or cap.get(cv2.CAP_PROP_FPS) or 30.0
            cap.release()
        else:
            raise CameraError(f"input {p} is neither a folder nor a video ({', '.join(sorted(VIDEO_SUFFIXES))})")
        super().open()

    @property
    def fps(self) -> float:
        return float(self._fps or self.meta.get("fps") or (1.0 / self.meta["interval_s"] if "interval_s" in self.meta else 30.0))

    def known_exposure(self) -> tuple[float | None, str]:
        """The exposure as the input states it, and who said so: ``flag`` (``exposure_s``),
        ``burst.json``, or ``exif`` (the first file's ExposureTime); ``(None, "unknown")`` when
        nothing does, and then the frames are taken as back to back unless ``use_exposure`` is
        given an estimate. Call after ``open``."""
        if self._exposure_s:
            return float(self._exposure_s), "flag"
        if self.meta.get("exposure_s"):
            return float(self.meta["exposure_s"]), "burst.json"
        if self.files and self.start < len(self.files):
            with open(self.files[self.start], "rb") as f:
                head = f.read(1 << 20)  # EXIF sits at a JPEG's start, and near a TIFF/DNG's
            exp = read_exif(head).exposure_s
            if exp and exp > 0:
                return float(exp), "exif"
        return None, "unknown"

    def period_s(self) -> float:
        """Time between consecutive source frames (before ``step``)."""
        return self._timing(self.start + 1)[0] - self._timing(self.start)[0]

    def use_exposure(self, exposure_s: float) -> None:
        """Deliver frames with this exposure (what ``known_exposure`` or an estimate gave)."""
        self._exposure_s = float(exposure_s)

    def settings(self) -> dict[str, SettingInfo]:
        return {"exposure_s": SettingInfo("exposure_s", "float", self._exposure_s, readonly=True)}

    def configure(self, **values: Any) -> None:
        self.check_settings(values)

    def _timing(self, i: int) -> tuple[float, float]:
        if "t_start_s" in self.meta and i < len(self.meta["t_start_s"]):
            t = float(self.meta["t_start_s"][i])
        else:
            t = i / self.fps
        exp = self._exposure_s or self.meta.get("exposure_s") or 1.0 / self.fps
        return t, float(exp)

    def frames(self, n_frames: int | None = None, total_s: float | None = None,
               exposure_s: float | None = None, interval_s: float | None = None) -> Iterator[Frame]:
        self._require_open()
        src = self._video_frames() if self.path.is_file() else self._file_frames()
        limit = n_frames if n_frames is not None else self.max_frames
        t0 = time.monotonic()
        shape = None
        for seq, (i, dec) in enumerate(src):
            if limit is not None and seq >= limit:
                break
            if shape is None:
                shape = dec.pixels.shape
            elif dec.pixels.shape != shape:
                raise CameraError(f"frame {i} is {dec.pixels.shape[1]}x{dec.pixels.shape[0]} but the burst is "
                                  f"{shape[1]}x{shape[0]}: all frames of a burst must have the same size")
            t, exp = self._timing(i)
            if total_s is not None and t - self._timing(self.start)[0] >= total_s:
                break
            if self.realtime:
                delay = t0 + (t - self._timing(self.start)[0]) + exp - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            self.stats.captured += 1
            fmt, enc = dec.pixel_format, self.encoding or dec.encoding
            if "layout" in self.meta and dec.pixels.ndim == 2:  # kept raw bursts record Bayer mosaics
                fmt = PixelFormat(Layout(self.meta["layout"]), int(self.meta.get("bit_depth", fmt.bit_depth)))
            if self.encoding is None and "encoding" in self.meta:
                enc = Encoding(self.meta["encoding"])
            yield Frame(pixels=dec.pixels, seq=seq, t_start_s=t, exposure_s=exp, pixel_format=fmt,
                        encoding=enc, metadata={"source_index": i, **dec.metadata})

    def _file_frames(self):
        for i in range(self.start, len(self.files), self.step):
            try:
                dec = read_image(self.files[i], self.encoding)
            except DecodeError as e:
                raise CameraError(f"cannot read {self.files[i].name}: {e}") from e
            yield i, dec

    def _video_frames(self):
        from ..decode import Decoded

        cap = cv2.VideoCapture(str(self.path))
        try:
            i = -1
            while True:
                ok, bgr = cap.read()
                if not ok:
                    return
                i += 1
                if i < self.start or (i - self.start) % self.step:
                    continue
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                yield i, Decoded(rgb, PixelFormat(Layout.RGB, 8), Encoding.SRGB, {})
        finally:
            cap.release()
