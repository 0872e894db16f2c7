"""The replay camera: a folder of frames or a video, delivered as a burst like a real driver's.

The simulated camera (synthetic bursts with truth and injectable faults) is in
``sssi_capture.sim.camera``; ``open_driver("fake")`` gives it.
"""
from __future__ import annotations

import itertools
import json
import math
import time
from contextlib import closing
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from ..decode import RAW_SUFFIXES, VIDEO_SUFFIXES, DecodeError, UnsupportedImage, read_image
from ..frames import Encoding, Frame, Layout, PixelFormat
from .base import BadInput, Burst, CameraError, DriverBase, SettingInfo
from .cardfolder import (capture_clock, capture_order, check_like_first, check_one_camera, colour_warnings,
                         exif_strays, frames_of, leave_out_calibration_frames, list_burst_files, no_frames_message)


#: Whole-second capture times are used as frame times when every frame is at least this far from
#: the one before (their rounding is then under half a frame period); closer, they are too coarse.
WHOLE_SECONDS_MIN_GAP_S = 2.0


def _between_known(times: list[float | None]) -> list[float]:
    """Times with the unknown ones (damaged files) put between their known neighbours in file order,
    or a median period beyond the first or last known one."""
    idx = np.array([i for i, t in enumerate(times) if t is not None])
    val = np.array([t for t in times if t is not None], np.float64)
    steps = np.sort(np.diff(val) / np.diff(idx))
    step = float(steps[steps.size // 2]) if steps.size else 0.0
    at = np.arange(len(times))
    out = np.interp(at, idx, val)  # between known ones; np.interp holds the end values beyond them
    out[at < idx[0]] = val[0] - step * (idx[0] - at[at < idx[0]])
    out[at > idx[-1]] = val[-1] + step * (at[at > idx[-1]] - idx[-1])
    return out.tolist()



def kept_pixel_format(meta: dict[str, Any], pixels: np.ndarray) -> PixelFormat | None:
    """How a kept burst's file reads back: keep_raw writes a mono or Bayer camera's decoded buffers
    as 2-D TIFFs at the camera's own bit depth (a Mono12 camera's: 16-bit files of 0..4095) and
    records it in burst.json, with the layout for a Bayer mosaic. None: not such a file (the
    file's own format holds)."""
    if pixels.ndim != 2 or ("bit_depth" not in meta and "layout" not in meta):
        return None
    try:
        bits = int(meta.get("bit_depth", 16 if pixels.dtype == np.uint16 else 8))
        fmt = PixelFormat(Layout(meta.get("layout", Layout.MONO.value)), bits)
    except (ValueError, TypeError):
        return None
    # A file the record does not fit (an 8-bit file in a 12-bit record) keeps its own format.
    return fmt if (bits > 8) == (pixels.dtype == np.uint16) else None

class ReplayCamera(DriverBase):
    """Replays a folder of images or a video file as a burst, in order.

    Timing, first found first: ``fps`` / ``exposure_s`` as given (flags), ``burst.json`` in the
    folder (written by ``sssi simulate`` and kept raw bursts), the files' own metadata (EXIF
    DateTimeOriginal + SubSecTimeOriginal and ExposureTime; FITS DATE-OBS and EXPTIME), the
    video container's rate, else 30 fps with no gaps. :attr:`timing` says which gave what;
    :attr:`warnings` what was odd (a file whose metadata is damaged, names that disagree with
    capture times, whole-second times). Frames with metadata times are taken in capture order.
    What a card folder's files may be (RAW+JPEG twins, earlier results, a DCIM folder, a file from
    another burst, a turned camera, mixed sample types) is decided in ``cardfolder.py``.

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
    live = False  # its frames were taken before: their capture time is their files', or unknown

    def __init__(self, path: str, fps: float | None = None, exposure_s: float | None = None, step: int = 1,
                 encoding: Encoding | str | None = None, realtime: bool = False, start: int = 0,
                 max_frames: int | None = None, raw: str = "half"):
        super().__init__()
        if raw not in ("half", "full"):
            raise ValueError(f"raw={raw!r}: use 'half' or 'full'")
        self.raw = raw
        self.timing: dict[str, Any] = {}
        self.warnings: list[str] = []
        self.file_meta: list[Any] = []
        self._times: list[float] | None = None
        self._meta_fps: float | None = None
        self._exposures: list[float | None] | None = None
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

    def identity(self) -> dict[str, str]:
        """A kept burst's camera (burst.json's ``identity``: its buffers, kept as TIFF, carry no make or
        model); a card folder's frames say theirs in their own EXIF."""
        ident = self.meta.get("identity")
        if not isinstance(ident, dict):
            return {}
        return {k: v for k, v in ident.items() if k in ("make", "model") and isinstance(v, str)}

    def open(self) -> None:
        if self.is_open:  # the CLI opens it to check, then runs it `with` it: read the folder once
            return  # (again, what use_exposure set and the video's rate were taken for flags)
        p = self.path
        self.warnings = []  # opened again after a close: said once
        if not p.exists():
            raise CameraError(f"input {p} does not exist; give a folder of frames or a video file")
        if p.is_dir():
            self.files = list_burst_files(p)
            if not self.files:
                raise CameraError(no_frames_message(p))
            if (p / "burst.json").exists():
                try:
                    self.meta = json.loads((p / "burst.json").read_text())
                except (ValueError, OSError) as e:
                    raise CameraError(f"{p / 'burst.json'} is not readable JSON ({e}); fix or remove it") from None
            listed = self.meta.get("files")
            present = [k for k, f in enumerate(listed) if (p / str(f)).is_file()] if isinstance(listed, list) else []
            if present:  # a kept burst: its own order, each file at the time recorded for it
                if len(present) < len(listed):
                    self._without_deleted(listed, present)
                self.files = [p / str(listed[k]) for k in present]
            else:
                self.files = frames_of(p, self.files, self.warnings)  # a card folder's
            self._file_timing()
        elif p.suffix.lower() in VIDEO_SUFFIXES:
            cap = cv2.VideoCapture(str(p))
            if not cap.isOpened():
                raise CameraError(f"cannot open video {p}; is it a valid {p.suffix} file?")
            container = cap.get(cv2.CAP_PROP_FPS) or None
            cap.release()
            src = "flags" if self._fps else "video" if container else "default"
            self._fps = self._fps or container or 30.0
            self.timing = {"times": src, "exposure": "flags" if self._exposure_s else src, "fps": self._fps}
        else:
            raise CameraError(f"input {p} is neither a folder nor a video ({', '.join(sorted(VIDEO_SUFFIXES))})")
        super().open()

    def _without_deleted(self, listed: list, present: list[int]) -> None:
        """burst.json's per-frame lists cut to the files still there (frames deleted by hand), said."""
        gone = [str(f) for k, f in enumerate(listed) if k not in set(present)]
        for key in ("t_start_s", "exposures_s"):
            if isinstance(self.meta.get(key), list) and len(self.meta[key]) == len(listed):
                self.meta[key] = [self.meta[key][k] for k in present]
        self.warnings.append(f"{self.path / 'burst.json'} lists {len(gone)} file(s) no longer in the folder "
                             f"({', '.join(gone[:3])}{', ...' if len(gone) > 3 else ''}): stacked without them, "
                             "each frame at the time recorded for it")

    def _file_timing(self) -> None:
        """Decide where a folder's timing comes from (flags > burst.json > files > default), check
        that the files are one camera's, and order them by capture time where they have one."""
        from ..metadata import read_meta

        self.file_meta = [read_meta(f) for f in self.files]
        warn = self.warnings
        self.files, self.file_meta = leave_out_calibration_frames(self.path, self.files, self.file_meta, warn)
        for f, m in zip(self.files, self.file_meta):
            if m.unreadable:
                warn.append(f"{m.error}; timing from the other files (the frame is rejected if it cannot be read)")
            elif m.error:
                warn.append(f"{m.error}; its timing falls back to the frame rate")
        warn.extend(colour_warnings(self.files, self.file_meta, self.encoding))
        check_one_camera(self.files, self.file_meta)
        # A file that cannot be opened at all is a damaged frame, rejected when read: its timing is
        # the other files' (its place between them), so it costs the burst no more than that frame.
        # So is a file re-saved without its EXIF among files with theirs (``cardfolder.exif_strays``).
        strays = exif_strays(self.files, self.file_meta, warn)
        ok = [m for i, m in enumerate(self.file_meta) if not m.unreadable and i not in strays]
        have = [m for m in ok if m.time_s is not None]
        clock = capture_clock(self.file_meta)
        sub = [m for m in have if m.subsec]
        times_src = "flags" if self._fps else "burst.json" if any(
            k in self.meta for k in ("t_start_s", "fps", "interval_s")) else None
        if times_src is None and sub and len(sub) == len(ok):
            times_src = "metadata"
            self.files, self.file_meta, times = capture_order(self.files, self.file_meta, _between_known(clock), warn)
            ties = [k for k in range(1, len(times)) if times[k] == times[k - 1]]
            if ties and 4 * len(ties) < len(times) - 1:  # a few among times apart: a shot there twice
                a, b = self.files[ties[0] - 1].name, self.files[ties[0]].name
                raise BadInput(f"{a} and {b} have the same capture time, sub-seconds and all, while the other "
                               "frames' times are apart: the same shot twice (a copy, an edit)? move one of them "
                               "out of the folder")
            tie = ties[0] if ties else None
            if tie is not None:  # a clock that does not tell the frames apart cannot time them
                times_src = "default"
                a, b = self.files[tie - 1].name, self.files[tie].name
                warn.append(f"{a} and {b} have the same capture time, sub-seconds and all: the camera's clock does "
                            "not tell the frames apart, so capture times are not used: frame times use 30 fps "
                            "(give --fps)")
            else:
                self._times = [t - times[0] for t in times]
        elif times_src != "burst.json" and have and len(have) == len(ok):
            # Whole seconds are too coarse to time a burst but still say which file came first (names
            # roll over at IMG_9999); in whole seconds unless every file has its sub-seconds, so one
            # that lacks them keeps its name's place within its second.
            if len(sub) < len(have):
                clock = [None if t is None else math.floor(t) for t in clock]
            self.files, self.file_meta, times = capture_order(self.files, self.file_meta, _between_known(clock),
                                                              warn, far_ok=times_src == "flags")
            apart = all(b - a >= WHOLE_SECONDS_MIN_GAP_S for a, b in itertools.pairwise(times))
            if times_src is None and not sub and apart:
                # Frames seconds apart (an astro camera's DATE-OBS, a time-lapse): right to a second, so used.
                times_src, self._times = "metadata", [t - times[0] for t in times]
        if times_src is None:
            times_src = "default"
            if have and len(sub) < len(have) and sub:
                odd = next(f.name for f, m in zip(self.files, self.file_meta) if m.time_s is not None and not m.subsec)
                warn.append(f"{odd} has a capture time without sub-seconds while other frames have them; "
                            "capture times are not used: frame times use 30 fps (give --fps)")
            elif have and len(have) < len(ok):
                odd = next(f.name for f, m in zip(self.files, self.file_meta) if m.time_s is None and not m.unreadable)
                warn.append(f"{odd} has no capture time while other frames have one; capture times are not used: "
                            "frame times use 30 fps (give --fps)")
            elif have and not sub:
                warn.append("the files' capture times have whole seconds only (no SubSecTimeOriginal, or a FITS "
                            "DATE-OBS without a fraction) and some frames are under "
                            f"{WHOLE_SECONDS_MIN_GAP_S:g} s apart: too coarse for a burst; frame times use 30 fps "
                            "(the default; give --fps)")
        elif times_src == "flags" and have and not sub:
            warn.append(f"the files' capture times have whole seconds only; frame times use --fps {self._fps:g}")
        if times_src == "burst.json" and "t_start_s" in self.meta:
            self._times = [float(t) for t in self.meta["t_start_s"]]
        if self._times is not None and not self._fps:  # the rate the times say: the median frame period
            gaps = sorted(b - a for a, b in zip(self._times, self._times[1:]) if b > a)
            self._meta_fps = 1.0 / gaps[len(gaps) // 2] if gaps else None
        exps = [m.exposure_s for m in ok]  # the same files whatever their order
        if self._exposure_s:
            exp_src = "flags"
        elif isinstance(self.meta.get("exposures_s"), list) and len(self.meta["exposures_s"]) == len(self.files):
            exp_src, self._exposures = "burst.json", [float(e) for e in self.meta["exposures_s"]]
        elif self.meta.get("exposure_s"):
            exp_src = "burst.json"
        elif exps and all(e for e in exps):
            typical = sorted(exps)[len(exps) // 2]  # an unreadable file's frame is rejected: any value will do
            exp_src, self._exposures = "metadata", [m.exposure_s or typical for m in self.file_meta]
        else:
            exp_src = "default"
            if any(exps):
                odd = next(f.name for f, m in zip(self.files, self.file_meta) if not m.exposure_s and not m.unreadable)
                warn.append(f"{odd} says no exposure time while other frames do; every frame is taken as "
                            "exposed for its whole frame period (give --exposure-s)")
        self.timing = {"times": times_src, "exposure": exp_src, "fps": round(self.fps, 6)}
        if times_src == "default":
            self.timing["note"] = "timing unknown: 30 fps assumed, exposure = frame period (no gaps)"

    def reader(self) -> "ReplayCamera":
        """An open replay of the same input as read by ``open`` (files, order, timing), delivering
        every source frame from ``start`` (RAW at half size): for frames read ahead of the burst
        (the exposure estimate) without reading the folder's metadata again."""
        twin = ReplayCamera(str(self.path), fps=self._fps, encoding=self.encoding, start=self.start)
        for k in ("files", "file_meta", "meta", "timing", "warnings", "_times", "_meta_fps", "_exposures"):
            setattr(twin, k, getattr(self, k))
        DriverBase.open(twin)  # open as read: its own open would read the folder again
        return twin

    def source_info(self) -> dict[str, Any]:
        """For the sidecar: where the timing came from, what was odd, how RAW was decoded."""
        info: dict[str, Any] = {"input": str(self.path), "timing": dict(self.timing), "warnings": list(self.warnings)}
        if any(f.suffix.lower() in RAW_SUFFIXES for f in self.files):
            info["raw"] = self.raw
        return info

    @property
    def raw_half_size(self) -> bool:
        return self.raw == "half"

    @raw_half_size.setter
    def raw_half_size(self, half: bool) -> None:
        self.raw = "half" if half else "full"

    def camera_meta(self, i: int) -> dict[str, Any]:
        return self.file_meta[i].for_output() if i < len(self.file_meta) else {}

    @property
    def fps(self) -> float:
        return float(self._fps or self.meta.get("fps") or (1.0 / self.meta["interval_s"] if "interval_s" in self.meta
                                                           else self._meta_fps or 30.0))

    def known_exposure(self) -> tuple[float | None, str]:
        """The exposure as the input states it, and who said so (``flags``, ``burst.json`` or
        ``metadata``: the files' ExposureTime/EXPTIME, see :attr:`timing`); ``(None, "unknown")``
        when nothing does, and then the frames are taken as back to back unless ``use_exposure``
        is given an estimate. Call after ``open``."""
        src = self.timing.get("exposure")
        if src == "flags" and self._exposure_s:
            return float(self._exposure_s), src
        if src in ("burst.json", "metadata"):
            exps = getattr(self, "_exposures", None)
            return float(exps[self.start] if exps else self.meta["exposure_s"]), src
        return None, "unknown"

    def period_s(self) -> float:
        """Time between consecutive source frames (before ``step``); a folder's lone frame (or
        ``start`` at its last) has no next one, so the rate's period."""
        if self.files and self.start + 1 >= len(self.files):
            return 1.0 / self.fps
        return self._timing(self.start + 1)[0] - self._timing(self.start)[0]

    def use_exposure(self, exposure_s: float) -> None:
        """Deliver frames with this exposure (what ``known_exposure`` or an estimate gave)."""
        self._exposure_s = float(exposure_s)

    def settings(self) -> dict[str, SettingInfo]:
        return {"exposure_s": SettingInfo("exposure_s", "float", self._exposure_s, readonly=True)}

    def configure(self, **values: Any) -> None:
        self.check_settings(values)

    def _timing(self, i: int) -> tuple[float, float]:
        if self._times is not None and i < len(self._times):
            t = self._times[i]
        else:
            t = i / self.fps
        exp = self._exposure_s or (self._exposures[i] if self._exposures else None) or self.meta.get("exposure_s") \
            or 1.0 / self.fps
        return t, float(exp)

    # ------------------------------------------------------------------ the burst (DriverBase.frames runs it)
    def _configure_burst(self, exposure_s: float | None, interval_s: float | None) -> None:
        pass  # a recording's timing is what it is: a burst's exposure and interval are ignored

    def _begin_burst(self) -> float:
        # The shortest gap between the frames taken, so the base loop never stops a total_s
        # burst before a frame that would still start in time (kept bursts' times are uneven).
        period = self.step / self.fps
        if self.files and self._times is not None:
            ts = [self._timing(i)[0] for i in range(self.start, len(self.files), self.step)]
            period = min((b - a for a, b in zip(ts, ts[1:]) if b > a), default=period)
        return period

    def _burst_length(self, n_frames: int | None, total_s: float | None, period_s: float) -> int | None:
        # A recording ends by itself, and total_s applies to its frames' own times (in _raw_frames).
        return n_frames if n_frames is not None else self.max_frames

    def _raw_frames(self, burst: Burst) -> Iterator[Frame]:
        t_first = self._timing(self.start)[0]
        t0 = time.monotonic()
        first = None  # the first decoded frame's name, shape and sample type
        with closing(self._video_frames() if self.path.is_file() else self._file_frames()) as src:
            for i, dec in src:
                t, exp = self._timing(i)
                if burst.total_s is not None and t - t_first >= burst.total_s:
                    return
                if isinstance(dec, DecodeError):
                    yield Frame.damaged(i, t, exp, str(dec), source_index=i, file=self.files[i].name)
                    continue
                what = self.files[i].name if self.files else f"frame {i}"
                if first is None:
                    first = (what, dec.pixels.shape, dec.pixels.dtype)
                else:
                    check_like_first(what, dec.pixels, first)
                if self.realtime and not self._sleep(t0 + (t - t_first) + exp - time.monotonic()):
                    return  # interrupted while pacing
                fmt, enc = dec.pixel_format, self.encoding or dec.encoding
                fmt = kept_pixel_format(self.meta, dec.pixels) or fmt
                if self.encoding is None and "encoding" in self.meta:
                    enc = Encoding(self.meta["encoding"])
                md = {"source_index": i, **dec.metadata}
                if self.files:
                    md["file"] = self.files[i].name
                    md["camera_meta"] = self.camera_meta(i)
                yield Frame(pixels=dec.pixels, seq=i, t_start_s=t, exposure_s=exp, pixel_format=fmt,
                            encoding=enc, metadata=md)
            self.stats.source_ended = not self.interrupted

    def _file_frames(self):
        for i in range(self.start, len(self.files), self.step):
            try:
                dec = read_image(self.files[i], self.encoding, raw_half_size=self.raw == "half")
            except UnsupportedImage as e:  # intact, but not a kind we stack: the user's to convert
                raise BadInput(f"cannot read {self.files[i].name}: {e}") from e
            except DecodeError as e:  # a damaged file is one rejected frame, not the end of the stack
                dec = e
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
