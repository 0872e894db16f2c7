"""Calibration frames: building master bias, dark and flat frames from a folder, and applying
them to every raw frame before registration, in the camera's own domain (a Bayer mosaic before
demosaicking).

A light frame L (fraction of full scale) becomes ``(L - D) / F``: D is the master bias, or the
master dark (scaled to the frame's exposure when the two differ: ``bias + (dark - bias) *
t_frame / t_dark``, which needs the bias), F the master flat normalised to 1 per colour (per
Bayer site, so that the flat does not tint the image). Pixels the dark shows as hot are
replaced by the median of their nearest neighbours of the same colour (cosmetic correction).
The calibrated frame is linear 16-bit (65535 = full scale); what falls below the dark is
clipped at 0. Masters are FITS float32 in fractions of full scale, with IMAGETYP, EXPTIME,
NCOMBINE, BAYERPAT and XBINNING/YBINNING as the frames had them.
"""
from __future__ import annotations

import functools
import json
import os
import shlex
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .drivers.fake import kept_pixel_format
from .frames import Encoding, Frame, Layout, PixelFormat

KINDS = ("bias", "dark", "flat")
#: A dark taken this much warmer or colder than the lights (CCD-TEMP, degC) is named in a warning:
#: dark current doubles every ~6 degC, so at 3 degC it is already ~40 % off.
DARK_TEMP_TOL_C = 3.0
RULES = ("median", "kappa-sigma")


class CalibrationError(ValueError):
    """Masters that cannot be used together, or with these frames; the message names the files."""


def _missing(kind: str, path: str | Path) -> str:
    """The error for a master given that is not there (or is the folder of frames to make it from)."""
    if Path(path).is_dir():
        from .drivers.cardfolder import master_command

        return (f"{kind} {path} is a folder: --{kind} takes a master; make one from its frames with "
                f"`{master_command(kind, Path(path))}` and give --{kind} {kind}.fits")
    return f"{kind} {path} does not exist; make one with `sssi master {kind} FOLDER -o {path}`"


class CalibrationConfig(BaseModel):
    """Master frames applied to every frame before registration (``[calibration]``, ``--dark`` ...)."""

    model_config = ConfigDict(extra="forbid")

    bias: Path | None = Field(None, description="master bias (FITS/TIFF/PNG), subtracted when there is no dark")
    dark: Path | None = Field(None, description="master dark; scaled by exposure when the frames' differs (needs bias)")
    flat: Path | None = Field(None, description="master flat (bias- or dark-subtracted); normalised per colour, "
                              "divided")
    hot_pixels: bool = Field(True, description="replace the dark's hot pixels by their same-colour neighbours")
    hot_sigma: float = Field(8.0, ge=3, le=1000, description="hot: dark current this many robust sigma above the "
                             "median")

    @model_validator(mode="after")
    def _files_exist(self) -> "CalibrationConfig":
        for kind in KINDS:
            p = getattr(self, kind)
            if p is not None and not Path(p).is_file():
                raise ValueError(_missing(kind, p))
        return self

    @property
    def any(self) -> bool:
        return any(getattr(self, k) is not None for k in KINDS)


@dataclass
class Master:
    """One master frame, in fractions of full scale (HxW, or HxWx3)."""

    kind: str
    path: Path
    data: np.ndarray
    layout: Layout
    exposure_s: float | None
    binning: tuple[int, int] | None = None
    header: dict[str, Any] = field(default_factory=dict)


def is_master_file(path: Path) -> bool:
    """A FITS master (ours or another program's: IMAGETYP "Master ...", NCOMBINE above 1, our
    SSSIRULE), not a frame to combine."""
    x = _fits_extras(Path(path))
    ncombine = x.get("NCOMBINE")
    return (str(x.get("IMAGETYP", "")).strip().lower().startswith("master") or "SSSIRULE" in x
            or isinstance(ncombine, int) and ncombine > 1)


def _fits_extras(path: Path) -> dict[str, Any]:
    """Binning and our own keys from a FITS header ({} for other files)."""
    from .metadata import FITS_SUFFIXES, fits_binning_temp, require_fits

    if path.suffix.lower() not in FITS_SUFFIXES:
        return {}
    fits = require_fits()

    try:
        h = fits.getheader(str(path), 0)
    except Exception:
        return {}
    out: dict[str, Any] = {k: h[k] for k in ("IMAGETYP", "NCOMBINE", "SSSIRULE", "ROWORDER") if k in h}
    if str(h.get("FILTER", "")).strip():
        out["filter"] = str(h["FILTER"]).strip()  # a flat is of one filter (each has its own dust and vignetting)
    binning, out["temperature_c"] = fits_binning_temp(h)  # a damaged or blank card: not known, not an error
    if binning is not None:
        out["binning"] = binning
    return out


@functools.lru_cache(maxsize=8)
def _kept_burst(folder: str, mtime_ns: int) -> dict[str, Any]:
    """A kept burst's burst.json (``keep_raw``), or {}; cached per folder and version."""
    del mtime_ns  # the key: a rewritten burst.json is read again
    try:
        meta = json.loads((Path(folder) / "burst.json").read_text())
    except (OSError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}


def _kept_record(p: Path, pixels: np.ndarray) -> tuple[PixelFormat, float | None] | None:
    """What a kept burst's burst.json says of this file, read as `sssi stack` reads it
    (``drivers/fake.kept_pixel_format``): its pixel format (a 2-D 16-bit TIFF of a mono or Bayer
    camera holds its counts at its own bit depth: 12-bit, full scale 4095, not 65535) and its
    exposure (a TIFF of a buffer says none itself). None: not such a file."""
    j = p.parent / "burst.json"
    if pixels.ndim != 2 or pixels.dtype != np.uint16 or not j.is_file():
        return None
    meta = _kept_burst(str(p.parent), j.stat().st_mtime_ns)
    files = meta.get("files") or []
    fmt = kept_pixel_format(meta, pixels) if p.name in files else None
    if fmt is None:
        return None
    i, exps = files.index(p.name), meta.get("exposures_s") or []
    return fmt, float(exps[i]) if i < len(exps) else meta.get("exposure_s")


def read_frame_file(path: str | Path, raw_half_size: bool = True,
                    what: str = "calibration frames") -> tuple[np.ndarray, Layout, float | None, dict]:
    """A calibration (or light) file as linear fractions of full scale, its layout, exposure and
    FITS extras. 8-bit display-encoded files are refused: calibration is done in linear light;
    ``what`` the file is, in that error."""
    from .decode import DecodeError, read_image
    from .metadata import read_meta

    p = Path(path)
    try:
        dec = read_image(p, raw_half_size=raw_half_size)
    except DecodeError as e:
        raise CalibrationError(str(e) if str(p) in str(e) else f"{p}: {e}") from None
    if dec.encoding != Encoding.LINEAR:
        raise CalibrationError(f"{p} is 8-bit display-encoded (sRGB); {what} must be linear: "
                               "16-bit TIFF/PNG, FITS or RAW")
    kept = _kept_record(p, dec.pixels)  # a kept burst's frames: its camera's bit depth and exposures
    fmt = kept[0] if kept else dec.pixel_format
    data = dec.pixels.astype(np.float32) / np.float32(fmt.full_scale)
    exposure = read_meta(p).exposure_s
    if exposure is None and kept is not None:  # a TIFF of a buffer says none: burst.json does
        exposure = kept[1]
    return data, fmt.layout, exposure, _fits_extras(p)


def _check_kind(path: Path, kind: str, image_type: Any) -> None:
    """A frame whose FITS IMAGETYP names another kind than the master's (the flats' folder given to
    ``master dark``): one error naming the command its frames are for. A flat-dark is a dark (at
    the flats' exposure); a frame that does not say is taken as asked."""
    from .drivers.cardfolder import frame_kind, master_command

    if image_type is None or not str(image_type).strip():
        return
    said = frame_kind(str(image_type))
    if said == kind or (said == "flat-dark" and kind == "dark"):
        return
    fix = (f"stack the lights with `sssi stack {shlex.quote(str(path.parent))} -o result.fits`" if said == "light"
           else f"combine them with `{master_command(said, path.parent)}`")
    raise CalibrationError(f"{path} is a {said} frame by its FITS IMAGETYP ({str(image_type).strip()!r}), not a "
                           f"{kind}: give the folder of {kind} frames, or {fix}")


def _compatible(a_shape, a_layout: Layout, a_bin, a_name, b_shape, b_layout: Layout, b_bin, b_name) -> None:
    """Same size, same Bayer pattern (a file that cannot say, e.g. a TIFF, is taken as matching),
    same binning (where both say); else one error naming both files."""
    if tuple(a_shape) != tuple(b_shape):
        def size(s):
            return f"{s[1]}x{s[0]}" + (f"x{s[2]}" if len(s) == 3 else "")
        raise CalibrationError(f"{b_name} is {size(b_shape)} but {a_name} is {size(a_shape)}: calibration frames "
                               "must match the frames in size (same camera, same ROI and binning)")
    if a_layout != b_layout and a_layout.is_bayer and b_layout.is_bayer:
        raise CalibrationError(f"{b_name} has Bayer pattern {b_layout.value[6:].upper()} but {a_name} has "
                               f"{a_layout.value[6:].upper()}: use masters taken with the same camera and flip")
    if a_bin and b_bin and tuple(a_bin) != tuple(b_bin):
        raise CalibrationError(f"{b_name} is binned {b_bin[0]}x{b_bin[1]} but {a_name} {a_bin[0]}x{a_bin[1]}: "
                               "take the masters at the frames' binning")


def load_master(path: str | Path, kind: str) -> Master:
    """A master file (ours, or another program's FITS/TIFF/PNG), in fractions of full scale."""
    p = Path(path)
    data, layout, exposure, extras = read_frame_file(p)
    return Master(kind, p, data, layout, exposure, extras.get("binning"), extras)


# --------------------------------------------------------------------------- building masters
def _combine(stack: np.ndarray, rule: str, kappa: float, rows: int = 64) -> tuple[np.ndarray, int]:
    """Per-pixel median, or kappa-sigma clipped mean (iterated to convergence, at most 5
    passes), of ``stack`` (N x ...), in strips of rows to bound the temporaries. Returns the
    master and the number of samples rejected."""
    out = np.empty(stack.shape[1:], np.float32)
    rejected = 0
    for y in range(0, stack.shape[1], rows):
        x = stack[:, y:y + rows]
        if rule == "median":
            out[y:y + rows] = np.median(x, axis=0)
            continue
        keep = np.ones(x.shape, bool)
        for _ in range(5):
            n = keep.sum(axis=0)
            m = np.where(keep, x, 0).sum(axis=0) / np.maximum(n, 1)
            s = np.sqrt(np.where(keep, (x - m) ** 2, 0).sum(axis=0) / np.maximum(n - 1, 1))
            new = np.abs(x - m) <= kappa * np.maximum(s, 1e-7)
            if np.array_equal(new, keep):
                break
            keep = new
        n = keep.sum(axis=0)
        out[y:y + rows] = np.where(n > 0, np.where(keep, x, 0).sum(axis=0) / np.maximum(n, 1), np.median(x, axis=0))
        rejected += int(keep.size - keep.sum())
    return out, rejected


def build_master(files: Sequence[str | Path], kind: str, rule: str = "median", kappa: float = 3.0,
                 bias: str | Path | None = None, dark: str | Path | None = None,
                 raw_half_size: bool = True) -> tuple[np.ndarray, dict[str, Any]]:
    """Combine calibration frames into a master.

    Parameters
    ----------
    files : sequence of paths
        The frames (FITS, RAW, 16-bit TIFF/PNG), all of one size, pattern and binning.
    kind : {"bias", "dark", "flat"}
    rule : {"median", "kappa-sigma"}
        Per-pixel combination; kappa-sigma clips samples beyond ``kappa`` sigma and averages the rest.
    bias, dark : path, optional
        Flats only: the master subtracted from each flat before it is normalised (a dark taken at
        the flats' exposure, else the bias).

    Returns
    -------
    master : ndarray
        float32, fractions of full scale (a flat keeps its frames' median level).
    info : dict
        What the FITS header and the caller need (layout, exposure, binning, count, rule...).
    """
    if kind not in KINDS:
        raise CalibrationError(f"kind {kind!r}: use one of {', '.join(KINDS)}")
    if rule not in RULES:
        raise CalibrationError(f"rule {rule!r}: use median or kappa-sigma")
    files = [Path(f) for f in files]
    if len(files) < 3:
        raise CalibrationError(f"{len(files)} {kind} frame(s): a master needs at least 3 (10-50 is usual)")
    if kind != "flat" and (bias or dark):
        raise CalibrationError("--bias/--dark are for flats only (darks keep their bias: the light's dark is "
                               "subtracted whole)")
    for sub_kind, sub in (("bias", bias), ("dark", dark)):
        if sub is not None and not Path(sub).is_file():  # before the frames are read, not after
            raise CalibrationError(_missing(sub_kind, sub))
    first = None
    stack = None
    exposures = []
    temps = []
    filters = []
    for i, f in enumerate(files):
        data, layout, exp, extras = read_frame_file(f, raw_half_size)
        _check_kind(f, kind, extras.get("IMAGETYP"))
        if first is None:
            first = (data.shape, layout, extras.get("binning"), f, extras)
            stack = np.empty((len(files),) + data.shape, np.float32)  # N frames in memory: the median needs them
        else:
            _compatible(first[0], first[1], first[2], first[3].name, data.shape, layout, extras.get("binning"), f.name)
            if layout != first[1]:
                raise CalibrationError(f"{f.name} is {layout.value} but {first[3].name} is {first[1].value}: "
                                       "one kind of frame per master")
        stack[i] = data
        exposures.append(exp)
        filters.append(extras.get("filter"))
        if extras.get("temperature_c") is not None:
            temps.append(extras["temperature_c"])
    shape, layout, binning, first_file, extras = first
    if kind == "flat":
        from .drivers.base import CameraError
        from .drivers.cardfolder import check_one_filter

        try:  # as lights are (drivers/cardfolder.py)
            check_one_filter(files, filters, "a master flat is of one filter (each filter has its own dust and "
                                             "vignetting): make one master flat per filter")
        except CameraError as e:
            raise CalibrationError(str(e)) from None
    known = [e for e in exposures if e is not None]
    exposure = float(np.median(known)) if known else None
    if kind == "dark" and known and (max(known) - min(known)) > 0.01 * max(known):
        odd = files[int(np.argmax(np.abs(np.array([e if e is not None else exposure for e in exposures]) - exposure)))]
        raise CalibrationError(f"{odd.name} has exposure {exposures[files.index(odd)]:g} s but the darks' median is "
                               f"{exposure:g} s: a master dark needs one exposure")
    info: dict[str, Any] = {"kind": kind, "rule": rule, "kappa": kappa if rule == "kappa-sigma" else None,
                            "frames": len(files), "layout": layout.value, "exposure_s": exposure,
                            "binning": binning, "row_order": extras.get("ROWORDER"),
                            "temperature_c": float(np.median(temps)) if temps else None}
    level = None
    if kind == "flat":
        sub = bias if dark is None else dark
        if sub is not None:
            m = load_master(sub, "dark" if dark is not None else "bias")
            _compatible(shape, layout, binning, first_file.name, m.data.shape, m.layout, m.binning, m.path.name)
            stack -= m.data
            info["subtracted"] = str(m.path)
        else:  # the bias then stays in the flat: it divides the lights' bias-free signal too weakly where dim
            info["subtracted"] = None
            info["warning"] = ("no --bias or --dark: the flats' bias stays in the master flat, so it under-corrects "
                               "vignetting and dust by the bias's share of the flat's level; give --bias BIAS.fits "
                               "(`sssi master bias`) or --dark FLATDARK.fits (`sssi master dark` of darks at the "
                               "flats' exposure)")
        if filters and filters[0]:
            info["filter"] = filters[0]
        levels = np.array([np.median(s) for s in stack], np.float32)
        if np.any(levels <= 0):
            bad = files[int(np.argmin(levels))]
            raise CalibrationError(f"{bad.name}: no light in this flat (median {levels.min():.4g} after subtraction)")
        stack /= levels.reshape((-1,) + (1,) * (stack.ndim - 1))  # frames of different brightness combine
        level = float(np.median(levels))
        info["level"] = round(level, 6)
    master, rejected = _combine(stack, rule, kappa)
    if level is not None:
        master *= np.float32(level)
    info["samples_rejected"] = rejected
    return master, info


def write_master(path: str | Path, master: np.ndarray, info: dict[str, Any], overwrite: bool = False) -> Path:
    """The master as FITS float32 (colour as 3 planes), written atomically."""
    from .metadata import require_fits

    fits = require_fits()

    p = Path(path)
    if p.exists() and not overwrite:
        raise CalibrationError(f"{p} exists; give --overwrite to replace it")
    data = np.moveaxis(master, -1, 0) if master.ndim == 3 else master
    hdu = fits.PrimaryHDU(np.ascontiguousarray(data, dtype=np.float32))
    h = hdu.header
    h["IMAGETYP"] = f"Master {info['kind'].capitalize()}"
    if info.get("exposure_s") is not None:
        h["EXPTIME"] = (info["exposure_s"], "exposure of the frames, s")
    h["NCOMBINE"] = (info["frames"], "frames combined")
    h["SSSIRULE"] = (info["rule"], "per-pixel combination")
    if info.get("kappa") is not None:
        h["SSSIKAPP"] = (info["kappa"], "kappa-sigma clip")
    if info["layout"].startswith("bayer"):
        h["BAYERPAT"] = info["layout"][6:].upper()
    if info.get("binning"):
        h["XBINNING"], h["YBINNING"] = info["binning"]
    if info.get("temperature_c") is not None:  # kept so that lights of another temperature can be told
        h["CCD-TEMP"] = (round(info["temperature_c"], 2), "[degC] median sensor temperature of the frames")
    if info.get("row_order"):
        h["ROWORDER"] = info["row_order"]  # rows as the frames stored them: lights read the same way match
    if info.get("filter"):
        h["FILTER"] = info["filter"]
    if info["kind"] == "flat":  # what was taken off the flats before they were normalised
        sub = info.get("subtracted")
        h["SSSISUB"] = (Path(sub).name, "subtracted from each flat") if sub else \
            ("none", "nothing subtracted: the bias stays in")
    h["BUNIT"] = ("fraction of full scale", "data units")
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=str(p.parent))
    os.close(fd)
    try:
        hdu.writeto(tmp, overwrite=True)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, p)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return p


# --------------------------------------------------------------------------- applying masters
def _sites(layout: Layout, shape: tuple[int, ...]) -> list[tuple[slice, ...]]:
    """The pixel sets normalised separately: each Bayer site, each colour plane, or all."""
    if layout.is_bayer:
        return [(slice(y, None, 2), slice(x, None, 2)) for y in (0, 1) for x in (0, 1)]
    if len(shape) == 3:
        return [(slice(None), slice(None), c) for c in range(shape[2])]
    return [(slice(None), slice(None))]


def _neighbours(index: np.ndarray, shape: tuple[int, ...], step: int) -> np.ndarray:
    """Flat indices of the 8 same-colour neighbours (``step`` apart, mirrored at the edges) of
    flat ``index`` into ``shape``."""
    coords = np.unravel_index(index, shape)
    y, x = coords[0], coords[1]
    out = []
    for dy in (-step, 0, step):
        for dx in (-step, 0, step):
            if dy or dx:
                # across an edge, the mirrored neighbour: it stays on the same colour site
                yy, xx = y + dy, x + dx
                yy = np.clip(np.where((yy < 0) | (yy >= shape[0]), y - dy, yy), 0, shape[0] - 1)
                xx = np.clip(np.where((xx < 0) | (xx >= shape[1]), x - dx, xx), 0, shape[1] - 1)
                out.append(np.ravel_multi_index((yy, xx) + tuple(coords[2:]), shape))
    return np.stack(out, axis=1)


class Calibration:
    """Masters checked against each other and applied to raw frames.

    Use :meth:`load` with a :class:`CalibrationConfig`; :meth:`apply` calibrates one frame (the
    stacker calls it first thing, on its registration thread) and :meth:`record` says what was
    done, for the sidecar.
    """

    def __init__(self, bias: Master | None = None, dark: Master | None = None, flat: Master | None = None,
                 hot_pixels: bool = True, hot_sigma: float = 8.0):
        masters = [m for m in (bias, dark, flat) if m is not None]
        if not masters:
            raise CalibrationError("no master given: set bias, dark or flat")
        ref = masters[0]
        for m in masters[1:]:
            _compatible(ref.data.shape, ref.layout, ref.binning, str(ref.path), m.data.shape, m.layout, m.binning,
                        str(m.path))
        self.bias, self.dark, self.flat = bias, dark, flat
        self.shape = ref.data.shape
        self.layout = next((m.layout for m in masters if m.layout.is_bayer or m.layout == Layout.RGB), ref.layout)
        self.binning = next((m.binning for m in masters if m.binning), None)
        self.hot_pixels, self.hot_sigma = hot_pixels, hot_sigma
        self._derive(self.layout)
        self._coeffs: dict[tuple[float, float], tuple[np.ndarray, np.ndarray, float | None]] = {}
        self.frames_calibrated = 0
        self.frames_refused = 0
        self.dark_scales: dict[str, float] = {}

    def _derive(self, layout: Layout) -> None:
        """The normalised flat and the hot-pixel map, for frames of ``layout`` (per Bayer site when
        it is a mosaic: a master from a TIFF cannot say it is one, so the first Bayer frame says)."""
        flat, dark, bias = self.flat, self.dark, self.bias
        self.layout = layout
        self._inv_flat = None
        self.flat_levels: list[float] = []
        if flat is not None:
            f = flat.data.astype(np.float32, copy=True)
            for site in _sites(layout, f.shape):
                med = float(np.median(f[site]))
                if med <= 0:
                    raise CalibrationError(f"{flat.path}: the flat has no light at one colour site (median {med:.3g})")
                f[site] /= med
                self.flat_levels.append(round(med, 6))
            self.flat_floor_pixels = int(np.count_nonzero(f < 0.05))
            self._inv_flat = 1.0 / np.maximum(f, 0.05)  # dust-dead pixels: bounded gain, not infinity
        self.hot_index = np.zeros(0, np.intp)
        self._hot_neighbours = None
        if dark is not None and self.hot_pixels:
            current = dark.data - (bias.data if bias is not None else 0)
            hot = np.zeros(current.shape, bool)
            for site in _sites(layout, current.shape):
                v = current[site]
                med = float(np.median(v))
                mad = float(np.median(np.abs(v - med))) * 1.4826
                hot[site] = v > med + self.hot_sigma * max(mad, 1.0 / 65535)
            self.hot_index = np.flatnonzero(hot)
            self._hot_neighbours = _neighbours(self.hot_index, current.shape, 2 if layout.is_bayer else 1)
        self._coeffs = {}

    @classmethod
    def load(cls, cfg: CalibrationConfig) -> "Calibration":
        """The masters named in ``cfg``, read and checked against each other."""
        m = {k: load_master(getattr(cfg, k), k) if getattr(cfg, k) is not None else None for k in KINDS}
        return cls(m["bias"], m["dark"], m["flat"], cfg.hot_pixels, cfg.hot_sigma)

    # --- checks -------------------------------------------------------------
    def _master_name(self) -> str:
        return str(next(m.path for m in (self.bias, self.dark, self.flat) if m is not None))

    def mismatch(self, shape: tuple[int, ...], layout: Layout, what: str, binning=None) -> str | None:
        """Why frames of this shape and layout cannot be calibrated with these masters (None: they can)."""
        try:
            _compatible(self.shape, self.layout, self.binning, self._master_name(), shape, layout, binning, what)
        except CalibrationError as e:
            return str(e)
        if layout == Layout.RGB and self.layout.is_bayer:
            return (f"{what} is RGB but {self._master_name()} is a Bayer mosaic: take masters the way the frames "
                    "are read")
        return None

    def check_file(self, path: str | Path, raw_half_size: bool = True) -> list[str]:
        """Raise :class:`CalibrationError` (naming both files) if this light file does not match;
        return the warnings (a dark of another sensor temperature) to tell the user."""
        data, layout, _exp, extras = read_frame_file(path, raw_half_size, "frames to calibrate (lights given "
                                                     "--dark, --bias or --flat)")
        why = self.mismatch(data.shape, layout, str(path), extras.get("binning"))
        if why:
            raise CalibrationError(why + self._raw_size_hint(path, data.shape, raw_half_size))
        return self.temperature_warnings(path, extras.get("temperature_c"))

    def _raw_size_hint(self, path: str | Path, shape: tuple[int, ...], raw_half_size: bool) -> str:
        """For a RAW light twice (or half) the master's size: it was decoded at the other --raw."""
        from .decode import RAW_SUFFIXES

        (h, w), (mh, mw) = shape[:2], self.shape[:2]
        if Path(path).suffix.lower() not in RAW_SUFFIXES or (h, w) not in ((2 * mh, 2 * mw), (mh // 2, mw // 2)):
            return ""
        used, other = ("half", "full") if raw_half_size else ("full", "half")
        return (f"; RAW frames and their masters must be decoded alike, and these frames are at --raw {used}, "
                f"the master at {other} size: make the master from its frames with `sssi master KIND FOLDER -o "
                f"MASTER.fits --raw {used}`, or stack with --raw {other}")

    def temperature_warnings(self, path: str | Path, temperature_c: float | None) -> list[str]:
        """A warning naming the dark and its temperature when the light ``path`` was taken at
        another (CCD-TEMP more than DARK_TEMP_TOL_C apart); [] when they agree or either does not say."""
        t_dark = self.dark.header.get("temperature_c") if self.dark is not None else None
        if t_dark is None or temperature_c is None or abs(t_dark - temperature_c) <= DARK_TEMP_TOL_C:
            return []
        return [f"{self.dark.path} was taken at {t_dark:g} degC but {path} at {temperature_c:g} degC (CCD-TEMP): "
                "dark current doubles every ~6 degC, so it will be over- or under-subtracted; take darks at the "
                "lights' temperature"]

    # --- per frame ----------------------------------------------------------
    def _dark_for(self, exposure_s: float) -> tuple[np.ndarray | float, float | None]:
        """The signal to subtract at ``exposure_s``, and the dark's scale (None: not scaled)."""
        if self.dark is None:
            return (self.bias.data if self.bias is not None else 0.0), None
        t_dark = self.dark.exposure_s
        if t_dark is not None and t_dark <= 0:  # EXPTIME 0 (a bias given as the dark): nothing to scale by
            t_dark = None
        if t_dark is None or abs(exposure_s - t_dark) <= 0.01 * t_dark:
            return self.dark.data, (None if t_dark is None else 1.0)
        if self.bias is None:
            raise CalibrationError(f"{self.dark.path} is a {t_dark:g} s dark but the frames are {exposure_s:g} s: "
                                   "scaling the dark needs a master bias (--bias / [calibration] bias), or take "
                                   "darks at the frames' exposure")
        scale = exposure_s / t_dark
        return self.bias.data + (self.dark.data - self.bias.data) * np.float32(scale), scale

    def _coefficients(self, exposure_s: float, full_scale: float) -> tuple[np.ndarray, np.ndarray]:
        """``out = pixels * a - b``, rounded and saturated, is the calibrated frame in 16-bit units."""
        key = (round(exposure_s, 9), full_scale)
        hit = self._coeffs.get(key)
        if hit is None:
            sub, scale = self._dark_for(exposure_s)
            inv = self._inv_flat if self._inv_flat is not None else np.float32(1.0)
            a = (np.float32(65535.0 / full_scale) * inv) * np.ones(self.shape, np.float32)
            b = (np.float32(65535.0) * np.asarray(sub, np.float32) * inv) * np.ones(self.shape, np.float32)
            if len(self._coeffs) >= 4:  # frames of many exposures: two frame-sized arrays each, so bounded
                self._coeffs.pop(next(iter(self._coeffs)))
            hit = self._coeffs[key] = (a, b, scale)
            if scale is not None:
                self.dark_scales[f"{exposure_s:g}"] = round(scale, 6)
        return hit[0], hit[1]

    def apply(self, frame: Frame) -> Frame:
        """The calibrated frame (linear 16-bit, 65535 = full scale), or the frame unchanged with
        ``metadata["calibration_error"]`` saying why it cannot be (the stacker refuses it)."""
        what = str(frame.metadata.get("file") or f"frame {frame.seq}")
        why = self.mismatch(frame.pixels.shape, frame.pixel_format.layout, what)
        if why is None and frame.pixel_format.layout.is_bayer and not self.layout.is_bayer:
            self._derive(frame.pixel_format.layout)  # masters that could not say they are a mosaic
        if why is None and frame.encoding != Encoding.LINEAR:
            why = (f"{what} is display-encoded (sRGB): calibration needs linear frames (RAW, FITS, 16-bit, "
                   "Mono16/Bayer16)")
        if why is None:
            try:
                a, b = self._coefficients(frame.exposure_s, frame.pixel_format.full_scale)
            except CalibrationError as e:
                why = str(e)
        if why is not None:
            self.frames_refused += 1
            return frame.replace(metadata={**frame.metadata, "calibration_error": why})
        # Two OpenCV passes, the second rounding and saturating to 0..65535 (half the time of numpy's four)
        out = cv2.subtract(cv2.multiply(frame.pixels, a, dtype=cv2.CV_32F), b, dtype=cv2.CV_16U)
        if self.hot_index.size:
            flat = out.reshape(-1)
            flat[self.hot_index] = np.median(flat[self._hot_neighbours], axis=1).astype(np.uint16)
        self.frames_calibrated += 1
        layout = frame.pixel_format.layout
        return frame.replace(pixels=out, pixel_format=PixelFormat(layout, 16), encoding=Encoding.LINEAR,
                             metadata={**frame.metadata, "calibrated": True})

    def record(self) -> dict[str, Any]:
        """What was applied, for the sidecar."""
        rec: dict[str, Any] = {k: (str(getattr(self, k).path) if getattr(self, k) is not None else None) for k in KINDS}
        if self.dark is not None:
            rec["dark_exposure_s"] = self.dark.exposure_s
            rec["dark_temperature_c"] = self.dark.header.get("temperature_c")
            rec["dark_scale"] = dict(self.dark_scales)  # frame exposure -> scale applied to (dark - bias)
        if self.flat is not None:
            rec["flat_levels"] = self.flat_levels
            rec["flat_pixels_floored"] = self.flat_floor_pixels
        rec["hot_pixels"] = int(self.hot_index.size)
        rec["hot_pixels_corrected"] = int(self.hot_index.size) * self.frames_calibrated
        rec["frames_calibrated"] = self.frames_calibrated
        rec["frames_refused"] = self.frames_refused
        rec["domain"] = "bayer mosaic" if self.layout.is_bayer else self.layout.value
        return rec


def calibration_for(cfg: CalibrationConfig | None) -> Calibration | None:
    """``Calibration.load(cfg)`` when it names any master, else None."""
    return Calibration.load(cfg) if cfg is not None and cfg.any else None
