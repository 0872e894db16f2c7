"""The replay camera: a folder of frames or a video, delivered as a burst like a real driver's.

The simulated camera (synthetic bursts with truth and injectable faults) is in
``sssi_capture.sim.camera``; ``open_driver("fake")`` gives it.
"""
from __future__ import annotations

import json
import re
import time
from contextlib import closing
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from ..decode import IMAGE_SUFFIXES, RAW_SUFFIXES, VIDEO_SUFFIXES, DecodeError, UnsupportedImage, read_image
from ..frames import Encoding, Frame, Layout, PixelFormat
from .base import Burst, CameraError, DriverBase, SettingInfo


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


# A file this far from its neighbours in capture time is not of the burst: more than 2 minutes and
# 100 frame periods (an astro session's pauses of tens of minutes between 30 s frames pass).
MAX_GAP_S, MAX_GAP_PERIODS = 120.0, 100.0


def _duration(s: float) -> str:
    return f"{s / 3600:.1f} h" if s >= 5400 else f"{s / 60:.0f} min" if s >= 90 else f"{s:.0f} s"


def _natural_key(p: Path) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def list_burst_files(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
                   and not p.name.startswith(("truth", "."))), key=_natural_key)


def _is_result(f: Path) -> bool:
    """An sssi result or its preview: a sidecar ``STEM.json`` of ours beside it."""
    side = f.with_suffix(".json")
    if not side.is_file():
        return False
    try:
        meta = json.loads(side.read_text())
    except (ValueError, OSError, UnicodeDecodeError):
        return False
    return isinstance(meta, dict) and "stack_config" in meta and "frames" in meta


def raw_twins(files: list[Path]) -> tuple[list[Path], list[Path]]:
    """A RAW+JPEG card folder: the files to stack (a shot's RAW where it has one, so each shot is one
    frame) and the other copies of those shots (same name but for the suffix, any case)."""
    raws = {p.stem.lower() for p in files if p.suffix.lower() in RAW_SUFFIXES}
    twins = [p for p in files if p.suffix.lower() not in RAW_SUFFIXES and p.stem.lower() in raws]
    if not twins:
        return files, []
    dropped = set(twins)
    return [p for p in files if p not in dropped], twins


class ReplayCamera(DriverBase):
    """Replays a folder of images or a video file as a burst, in order.

    Timing, first found first: ``fps`` / ``exposure_s`` as given (flags), ``burst.json`` in the
    folder (written by ``sssi simulate`` and kept raw bursts), the files' own metadata (EXIF
    DateTimeOriginal + SubSecTimeOriginal and ExposureTime; FITS DATE-OBS and EXPTIME), the
    video container's rate, else 30 fps with no gaps. :attr:`timing` says which gave what;
    :attr:`warnings` what was odd (a file whose metadata is damaged, names that disagree with
    capture times, whole-second times). Frames with metadata times are taken in capture order.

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

    def open(self) -> None:
        p = self.path
        self.warnings = []  # opened again to run the burst (the CLI opens it first to check): said once
        if not p.exists():
            raise CameraError(f"input {p} does not exist; give a folder of frames or a video file")
        if p.is_dir():
            self.files = list_burst_files(p)
            if not self.files:
                # A card's DCIM folder holds its frames one level down (100CANON, 101NIKON...): name them.
                subs = [(q, len(list_burst_files(q))) for q in sorted(p.iterdir(), key=_natural_key)
                        if q.is_dir() and not q.name.startswith(".")]
                subs = [(q, n) for q, n in subs if n]
                if len(subs) == 1:
                    hint = f"; its subfolder {subs[0][0].name} holds {subs[0][1]} frames: give that folder ({subs[0][0]})"
                elif subs:
                    hint = ("; its subfolders " + ", ".join(f"{q.name} ({n} frames)" for q, n in subs[:4])
                            + f" hold frames: give one of them (e.g. {subs[0][0]})")
                else:
                    kinds: dict[str, int] = {}
                    for q in p.iterdir():
                        if q.is_file() and not q.name.startswith(".") and q.suffix \
                                and q.suffix.lower() not in IMAGE_SUFFIXES:  # (truth images are skipped by name)
                            kinds[q.suffix.lower()] = kinds.get(q.suffix.lower(), 0) + 1
                    top = max(kinds.items(), key=lambda kv: kv[1], default=None)
                    hint = (f"; it has {top[1]} {top[0]} file{'s' if top[1] > 1 else ''}, which sssi does not read: "
                            "convert them to JPEG, 16-bit TIFF or PNG first" if top else "")
                raise CameraError(f"input folder {p} has no frames ({', '.join(sorted(IMAGE_SUFFIXES))}){hint}")
            if (p / "burst.json").exists():
                try:
                    self.meta = json.loads((p / "burst.json").read_text())
                except (ValueError, OSError) as e:
                    raise CameraError(f"{p / 'burst.json'} is not readable JSON ({e}); fix or remove it") from None
            listed = self.meta.get("files")
            if isinstance(listed, list) and listed and all((p / str(f)).is_file() for f in listed):
                self.files = [p / str(f) for f in listed]  # a kept burst: its own order
            else:
                results = [f for f in self.files if _is_result(f)]
                if results:  # `-o` into the input folder, then run again
                    self.files = [f for f in self.files if f not in results]
                    self.warnings.append(f"{', '.join(f.name for f in results[:4])}{' ...' if len(results) > 4 else ''} "
                                         f"{'is an earlier result' if len(results) == 1 else 'are earlier results'} "
                                         "of sssi (with its sidecar .json beside it), not frames: skipped")
                    if not self.files:
                        raise CameraError(f"input folder {p} holds only earlier sssi results, no frames")
                self.files, twins = raw_twins(self.files)
                if twins:
                    more = f" and {len(twins) - 1} more" if len(twins) > 1 else ""
                    self.warnings.append(f"{twins[0].name}{more} are the camera's copies of RAW files beside them "
                                         f"(RAW+JPEG): each shot is stacked once, from its RAW file; to stack the "
                                         f"JPEGs instead, move the RAW files out of the folder")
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

    def _file_timing(self) -> None:
        """Decide where a folder's timing comes from (flags > burst.json > files > default), check
        that the files are one camera's, and order them by capture time where they have one."""
        from ..metadata import read_meta

        self.file_meta = [read_meta(f) for f in self.files]
        warn = self.warnings
        for f, m in zip(self.files, self.file_meta):
            if m.unreadable:
                warn.append(f"{m.error}; timing from the other files (the frame is rejected if it cannot be read)")
            elif m.error:
                warn.append(f"{m.error}; its timing falls back to the frame rate")
        odd_icc = next(((f, m) for f, m in zip(self.files, self.file_meta)
                        if m.icc_not_srgb and f.suffix.lower() not in RAW_SUFFIXES), None)
        if odd_icc:
            f, m = odd_icc
            warn.append(f"{f.name} is in the colour space '{m.icc_profile or 'unnamed ICC profile'}' ({m.icc_not_srgb}): "
                        "files are decoded as sRGB and the result is labelled linear sRGB, so its colours are off; "
                        "set the camera's colour space to sRGB, or convert the files to sRGB before stacking")
        encoded = next(((f, m) for f, m in zip(self.files, self.file_meta) if m.icc_linear is False
                        and m.bits_per_sample == 16 and f.suffix.lower() in (".tif", ".tiff", ".png")), None)
        if encoded and self.encoding is None:
            f, m = encoded
            warn.append(f"{f.name} is 16-bit with the ICC profile '{m.icc_profile or 'unnamed'}', whose tone curve is not "
                        "linear, but 16-bit files are taken as linear: give --encoding srgb if they are sRGB-encoded "
                        "(a raw converter's export), or export them linear")
        self._check_one_camera()
        # A file that cannot be opened at all is a damaged frame, rejected when read: its timing is
        # the other files' (its place between them), so it costs the burst no more than that frame.
        ok = [m for m in self.file_meta if not m.unreadable]
        have = [m for m in ok if m.time_s is not None]
        # One clock: in UTC when every file gives its offset, else local times as written (a file whose
        # editor dropped the offset would sit an hour from the rest).
        utc = bool(have) and all(m.offset_original for m in have)
        clock = [m.time_utc_s if utc else m.time_s for m in self.file_meta]
        sub = [m for m in have if m.subsec]
        times_src = "flags" if self._fps else "burst.json" if any(
            k in self.meta for k in ("t_start_s", "fps", "interval_s")) else None
        if times_src is None and sub and len(sub) == len(ok):
            times_src = "metadata"
            times = self._capture_order(_between_known(clock))
            tie = next((k for k in range(1, len(times)) if times[k] == times[k - 1]), None)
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
            # roll over at IMG_9999).
            self._capture_order(_between_known(clock), far_ok=times_src == "flags")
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
                warn.append("the files' capture times have whole seconds only (no SubSecTimeOriginal): too coarse "
                            "for a burst; frame times use 30 fps (the default; give --fps)")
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

    def _capture_order(self, times: list[float], far_ok: bool = False) -> list[float]:
        """Put the files in capture order (stable: name order on ties), saying so when the names
        disagree; refuse a file shot far from the rest (another subject on the card) unless
        ``far_ok`` (--fps: the user's word that the files are one burst). The times, reordered."""
        order = sorted(range(len(self.files)), key=lambda i: times[i])
        if order != list(range(len(self.files))):
            first_bad = next(k for k, i in enumerate(order) if i != k)
            a, b = self.files[order[first_bad]].name, self.files[first_bad].name
            self.warnings.append(f"file names disagree with capture times ({a} was taken before {b}); "
                                 "frames are stacked in capture order")
            self.files = [self.files[i] for i in order]
            self.file_meta = [self.file_meta[i] for i in order]
            times = [times[i] for i in order]
        gaps = np.diff(np.asarray(times, np.float64))
        if gaps.size and not far_ok:
            k = int(np.argmax(gaps))
            limit = max(MAX_GAP_S, MAX_GAP_PERIODS * float(np.median(gaps)))
            if gaps[k] > limit:
                later = len(times) - 1 - k <= k + 1  # name the smaller side of the gap
                odd, near = (self.files[k + 1], self.files[k]) if later else (self.files[k], self.files[k + 1])
                rest = len(times) - 1 - k if later else k + 1
                others = f" (and the {rest - 1} files {'after' if later else 'before'} it)" if rest > 1 else ""
                raise CameraError(
                    f"{odd.name} was taken {_duration(gaps[k])} {'after' if later else 'before'} {near.name}, but the "
                    f"burst's frames are {float(np.median(gaps)):.3g} s apart: it is not part of this burst; move "
                    f"{odd.name}{others} out of the folder, or give --fps to stack every file as one burst")
        return times

    def _check_one_camera(self) -> None:
        """One camera, one size, one way up: else one error naming the first file that differs."""
        turned = [(f, m.orientation) for f, m in zip(self.files, self.file_meta) if m.orientation]
        odd = next(((f, o) for f, o in turned if o != turned[0][1]), None)
        if odd:  # the camera turned mid-burst: its frames see the scene a quarter (or half) turn round
            (rf, ro), (f, o) = turned[0], odd
            raise CameraError(f"{f.name} has EXIF Orientation {o} but {rf.name} Orientation {ro}: the camera was "
                              "turned during the burst, and frames held another way up cannot be registered to "
                              f"each other; stack each orientation on its own (move {f.name} and the other files "
                              f"with Orientation {o} to another folder)")
        ref = None
        for f, m in zip(self.files, self.file_meta):
            if m.camera is None and m.width_px is None:
                continue
            if ref is None:
                ref = (f, m)
                continue
            rf, rm = ref
            if m.camera and rm.camera and m.camera != rm.camera:
                raise CameraError(f"{f.name} was taken with {m.camera} but {rf.name} with {rm.camera}: a burst "
                                  f"must come from one camera; move {f.name} out of the folder")
            same_kind = (f.suffix.lower() in RAW_SUFFIXES) == (rf.suffix.lower() in RAW_SUFFIXES)
            if same_kind and m.width_px and rm.width_px and (m.width_px, m.height_px) != (rm.width_px, rm.height_px):
                raise CameraError(f"{f.name} is {m.width_px}x{m.height_px} but {rf.name} is {rm.width_px}x"
                                  f"{rm.height_px}: all frames of a burst must have the same size; move {f.name} "
                                  "out of the folder")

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
        shape = None
        with closing(self._video_frames() if self.path.is_file() else self._file_frames()) as src:
            for i, dec in src:
                t, exp = self._timing(i)
                if burst.total_s is not None and t - t_first >= burst.total_s:
                    return
                if isinstance(dec, DecodeError):
                    yield Frame.damaged(i, t, exp, str(dec), source_index=i, file=self.files[i].name)
                    continue
                if shape is None:
                    shape, first = dec.pixels.shape, (self.files[i].name if self.files else f"frame {i}", dec.pixels.dtype)
                elif (dec.pixels.dtype.kind == "f") != (first[1].kind == "f"):
                    what = self.files[i].name if self.files else f"frame {i}"
                    raise CameraError(f"{what} has {dec.pixels.dtype} samples but {first[0]} {first[1]}: float and "
                                      "integer frames cannot be stacked as one burst; move "
                                      f"{what if dec.pixels.dtype.kind == 'f' else first[0]} out of the folder")
                elif dec.pixels.shape[:2] == shape[:2] and dec.pixels.shape != shape:
                    what = self.files[i].name if self.files else f"frame {i}"

                    def kind(sh):
                        return "greyscale" if len(sh) == 2 else "colour (RGB)"
                    raise CameraError(f"{what} is {kind(dec.pixels.shape)} but {first[0]} is {kind(shape)}: a burst's "
                                      f"frames must all be colour or all greyscale; move {what} out of the folder")
                elif dec.pixels.shape != shape:
                    what = self.files[i].name if self.files else f"frame {i}"
                    raise CameraError(f"{what} is {dec.pixels.shape[1]}x{dec.pixels.shape[0]} but the burst is "
                                      f"{shape[1]}x{shape[0]}: all frames of a burst must have the same size")
                if self.realtime and not self._sleep(t0 + (t - t_first) + exp - time.monotonic()):
                    return  # interrupted while pacing
                fmt, enc = dec.pixel_format, self.encoding or dec.encoding
                if "layout" in self.meta and dec.pixels.ndim == 2:  # kept raw bursts record Bayer mosaics
                    fmt = PixelFormat(Layout(self.meta["layout"]), int(self.meta.get("bit_depth", fmt.bit_depth)))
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
                raise CameraError(f"cannot read {self.files[i].name}: {e}") from e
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
