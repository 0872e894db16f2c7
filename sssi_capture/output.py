"""Writing results: linear TIFF (ICC profile, EXIF, XMP) or FITS, sRGB preview, JSON sidecar.
Every write is atomic, and a result that fails to write leaves none of its files behind."""
from __future__ import annotations

import datetime
import json
import logging
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Any, BinaryIO, Callable

import cv2
import numpy as np

from .color import linear_to_srgb

_UMASK = os.umask(0o022)
os.umask(_UMASK)
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
log = logging.getLogger("sssi.output")
_SAID_FALLBACK: list[str] = []


class OutputError(ValueError):
    """An output path or name that must not be used."""


def atomic_write_path(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` makes a temporary file in the same folder (by name), fsync, then rename over ``path``.

    A crash leaves either the old file or the new one, never half of one.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600; results should be as readable as any file
        os.close(fd)
        write(Path(tmp))
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        _fsync_dir(path.parent)  # the rename itself survives a power cut only once its folder is synced
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:  # a platform or file system without directory handles: the rename stands as it is
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


#: A temporary file of an atomic write older than this was left by a process killed while writing.
STALE_PART_S = 3600.0


def sweep_stale_parts(folder: Path, older_than_s: float = STALE_PART_S) -> list[Path]:
    """Remove the temporary files (``.NAME.*.part``) that atomic writes killed mid-write (SIGKILL,
    power) left in ``folder``, if older than ``older_than_s``: a 24 MP result's is 288 MB, and
    nothing else ever removes it. A recent one may be another process's write in progress, and
    is left. Returns the files removed."""
    now, gone = time.time(), []
    for p in Path(folder).glob(".*.part"):
        try:
            if p.is_file() and now - p.stat().st_mtime > older_than_s:
                p.unlink()
                gone.append(p)
        except OSError:  # gone meanwhile, or not ours to remove: left as it is
            continue
    return gone


def atomic_write_with(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """``write(file)`` into a temporary file in the same folder, fsync, then rename over ``path``
    (:func:`atomic_write_path`)."""
    def by_file(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # by name: tifffile wants a file object with a path
            write(f)

    atomic_write_path(path, by_file)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """``data`` to ``path`` atomically (:func:`atomic_write_with`)."""
    atomic_write_with(path, lambda f: f.write(data))


def safe_output_base(out_dir: Path, name: str, overwrite: bool = False, source: Path | str | None = None) -> Path:
    """``out_dir/name`` (without suffix), refusing anything that escapes ``out_dir``.

    Names are plain file names: letters, digits, ``.``, ``_`` and ``-``; no
    separators, no ``..``, not absolute. An existing result is kept unless ``overwrite``.
    ``source``: the frames being stacked; ``out_dir/name.burst`` itself is no conflict (its
    result made again from the kept frames, after its write failed).
    """
    if not isinstance(name, str) or not _NAME_RE.match(name) or ".." in name:
        raise OutputError(f"output name {name!r} is not allowed: use 1-128 ASCII letters (A-Z, a-z), digits, '.', "
                          "'_' or '-' (no spaces or accents), "
                          "starting with a letter or digit (no folders, no '..')")
    out_dir = Path(out_dir).resolve()
    base = (out_dir / name).resolve()
    if base.parent != out_dir:
        raise OutputError(f"output name {name!r} leaves the output folder {out_dir}")
    # Any case: `-o R.TIF` is written as asked, so R.TIF (or r.tif's R.TIF) is this name's too.
    suffixes = (".tiff", ".tif", ".fits", ".fit", ".fts", ".json", ".jpg", ".burst")
    try:
        with os.scandir(out_dir) as entries:
            found = {e.name[len(name):].lower() for e in entries if e.name[:len(name)] == name}
    except OSError:  # (a folder that is not there: the writer says so)
        found = set()
    taken = [s for s in suffixes if s in found]
    if source is not None and Path(source).resolve() == out_dir / f"{name}.burst":
        taken = [s for s in taken if s != ".burst"]
    if not overwrite and taken == [".burst"]:  # kept frames and no result: its write failed (a full disk, a kill)
        raise OutputError(f"the frames of {name!r} are kept in {out_dir / (name + '.burst')} but there is no result "
                          f"(its write did not finish): make it with `sssi stack {out_dir / (name + '.burst')} -o "
                          f"{out_dir / (name + '.tiff')}`, or choose another name")
    if not overwrite and taken:
        raise OutputError(f"a result named {name!r} exists in {out_dir}; choose another name or ask to overwrite "
                          "(--overwrite, or overwrite=true)")
    return base


def check_writable(out_dir: Path) -> None:
    """Raise ``OSError`` unless a file can be made in ``out_dir``: asked before a burst is taken, so
    a read-only or foreign folder is refused at once rather than after the capture."""
    import tempfile

    fd, probe = tempfile.mkstemp(prefix=".sssi-probe-", dir=out_dir)
    os.close(fd)
    os.unlink(probe)


def _tiff_args(img: np.ndarray, bits: int, description: dict[str, Any] | None) -> tuple[np.ndarray, dict[str, Any]]:
    from .metadata import linear_icc

    if bits == 32:
        data = np.ascontiguousarray(img, dtype=np.float32)
    elif bits == 16:
        data = np.round(np.clip(img, 0, 1) * 65535).astype(np.uint16)
    else:
        raise OutputError("TIFF bit depth must be 16 or 32")
    return data, {"photometric": "rgb" if data.ndim == 3 else "minisblack", "metadata": None,
                  "description": json.dumps(description or {}, separators=(",", ":")), "software": "sssi-capture",
                  "iccprofile": linear_icc(mono=data.ndim == 2)}


def _write_tiff_to(f: BinaryIO, img: np.ndarray, bits: int, description: dict[str, Any] | None,
                   exif: dict[str, str] | None, xmp: dict[str, str] | None) -> None:
    import mmap

    import tifffile

    from .metadata import embed_to

    data, kw = _tiff_args(img, bits, description)
    if not exif and not xmp:
        tifffile.imwrite(f, data, **kw)
        return
    # tifffile writes the pixels and the ICC profile into memory (a memfd), exiv2 adds the EXIF
    # and XMP, and its result is written out once.
    try:
        fd = os.memfd_create("sssi-tiff", os.MFD_CLOEXEC)
        try:
            mem = open(f"/proc/self/fd/{fd}", "w+b")  # by name: tifffile wants a file object with a path
        finally:
            os.close(fd)
    except (AttributeError, OSError):
        mem = tempfile.NamedTemporaryFile()
    with mem:
        tifffile.imwrite(mem, data, **kw)
        mem.flush()
        # A private (copy-on-write) map: exiv2 may write into its input buffer (a read-only map crashes it).
        mm = mmap.mmap(mem.fileno(), 0, access=mmap.ACCESS_COPY)
        try:
            embed_to(mm, exif or {}, xmp, f)
        finally:
            mm.close()


def tiff_writer() -> str:
    """What writes our TIFFs here: ``"libtiff"`` (one pass, ``tiffwrite.py``), or where libtiff
    cannot be loaded ``"tifffile+exiv2"`` (said once in the log: exiv2 rewrites the whole file)."""
    from .tiffwrite import unavailable

    why = unavailable()
    if why is None:
        return "libtiff"
    if not _SAID_FALLBACK:
        _SAID_FALLBACK.append(why)
        log.warning("%s: TIFFs are written by tifffile and their EXIF/XMP added by exiv2, which rewrites the "
                    "whole file (slow for large images)", why)
    return "tifffile+exiv2"


def write_tiff(path: Path, img: np.ndarray, bits: int = 32, description: dict[str, Any] | None = None,
               exif: dict[str, str] | None = None, xmp: dict[str, str] | None = None) -> Path:
    """Linear image to a TIFF: float32 (bits=32) or uint16 scaled so 1.0 = 65535 (bits=16).

    With the linear ICC profile (:func:`metadata.linear_icc`), the ImageDescription (JSON),
    Software, and ``exif`` and ``xmp`` (exiv2 keys). libtiff writes it all in one pass
    (:mod:`tiffwrite`); without libtiff (:func:`tiff_writer`), tifffile writes the file and exiv2
    adds the EXIF and XMP."""
    path = Path(path)
    if tiff_writer() == "tifffile+exiv2":
        atomic_write_with(path, lambda f: _write_tiff_to(f, img, bits, description, exif, xmp))
        return path
    from . import tiffwrite
    from .metadata import xmp_packet

    data, kw = _tiff_args(img, bits, description)
    packet = xmp_packet(xmp) if xmp else None
    atomic_write_path(path, lambda tmp: tiffwrite.write(tmp, data, description=kw["description"],
                                                        software=kw["software"], icc=kw["iccprofile"], xmp=packet,
                                                        tags=exif, label=str(path)))
    return path


#: What a viewer does to a picture of each EXIF Orientation to show it upright (1: nothing).
_TURN_TO_VIEW = {2: "mirror it left to right", 3: "turn it 180 deg", 4: "mirror it top to bottom",
                 5: "mirror it left to right and turn it 90 deg counter-clockwise", 6: "turn it 90 deg clockwise",
                 7: "mirror it left to right and turn it 90 deg clockwise", 8: "turn it 90 deg counter-clockwise"}


def encode_fits(img: np.ndarray, sidecar: dict[str, Any], camera: dict[str, Any], start_utc: str | None,
                row_order: str | None = None, bits: int = 32) -> bytes:
    """The result as FITS (astropy): a float32 primary HDU (``bits`` 16: unsigned 16-bit, 1.0 → 65535,
    stored the FITS way, BITPIX 16 with BZERO 32768; colour as 3 planes, NAXIS3 = 3) with
    EXPTIME/LIVETIME (integrated exposure), DATE-OBS (first frame, UTC), STACKCNT, INSTRUME,
    XBINNING/YBINNING (``camera["binning"]``) and CCD-TEMP (the mean of ``camera["ccd_temps_c"]``,
    the stacked frames', its range in the comment) where the frames said them, the first frame's
    target, optics, pointing and site (``camera["fits_cards"]``, pixel sizes times
    ``camera["stack_binning"]``), and the per-frame table as a binary-table extension.

    ``row_order`` is the input's FITS ROWORDER ("" for FITS input that does not say, None for
    camera files). FITS input keeps its rows as stored (and its ROWORDER), so Siril, KStars and
    DS9 show the result the same way up as its frames. Camera files have their top row first;
    FITS readers put the first row at the bottom, so those rows are written bottom-up
    (ROWORDER = BOTTOM-UP) and the picture shows upright (checked with Siril 1.0.6)."""
    import io

    from .metadata import camera_name, require_fits

    fits = require_fits()

    if bits == 32:
        data = np.asarray(img, dtype=np.float32)
    elif bits == 16:
        data = np.round(np.clip(img, 0, 1) * 65535).astype(np.uint16)  # the TIFF's scale
    else:
        raise OutputError("FITS bit depth must be 16 or 32")
    if row_order is None:
        data = data[::-1]
    if data.ndim == 3:
        data = np.moveaxis(data, -1, 0)
    data = np.ascontiguousarray(data)
    hdu = fits.PrimaryHDU(data)
    h = hdu.header
    exp = float(sidecar.get("integrated_exposure_s") or 0.0)
    h["EXPTIME"] = (exp, "[s] integrated exposure of the stacked frames")
    h["LIVETIME"] = (exp, "[s] integrated exposure of the stacked frames")
    if start_utc:
        h["DATE-OBS"] = (start_utc, "UTC start of the first frame")
    h["STACKCNT"] = (int(sidecar.get("frames_accepted") or 0), "frames stacked")
    instrument = camera_name(camera.get("make"), camera.get("model")) or ""
    if instrument:
        h["INSTRUME"] = (instrument, "camera of the first frame")
    if camera.get("lens_model"):
        h["TELESCOP"] = str(camera["lens_model"])
    if camera.get("iso"):
        h["ISOSPEED"] = int(camera["iso"])
    if camera.get("binning"):  # only as the frames stated it (the stacker's own 2x2 binning included)
        h["XBINNING"] = (int(camera["binning"][0]), "binning of the stacked frames, x")
        h["YBINNING"] = (int(camera["binning"][1]), "binning of the stacked frames, y")
    temps = camera.get("ccd_temps_c")
    if temps:
        h["CCD-TEMP"] = (round(float(np.mean(temps)), 3),
                         f"[degC] mean of {len(temps)} frames, {min(temps):g} to {max(temps):g}")
    k = int(camera.get("stack_binning") or 1)
    for key, value in (camera.get("fits_cards") or {}).items():  # the first frame's (metadata.FITS_KEPT)
        if key not in h:
            h[key] = value * k if key in ("XPIXSZ", "YPIXSZ") and isinstance(value, (int, float)) else value
    turn = _TURN_TO_VIEW.get(int(camera.get("orientation") or 1))
    if turn:  # FITS has no orientation of its own: the pixels are as the sensor saw them, as in Siril
        h["COMMENT"] = f"camera held at EXIF Orientation {int(camera['orientation'])}: {turn} to see it upright"
    if row_order is None:
        h["ROWORDER"] = ("BOTTOM-UP", "first row is the bottom of the picture")
    elif row_order:
        h["ROWORDER"] = (row_order, "the input frames' row order, kept")
    h["BUNIT"] = ("", "linear, 1.0 = one input frame's full scale" if bits == 32 else
                  "linear, 65535 = one input frame's full scale")
    h["PARTIAL"] = (bool(sidecar.get("partial")), "the burst ended early or frames are missing")
    h["CREATOR"] = "sssi-capture"
    rows = sidecar.get("frames") or []
    cols = [fits.Column(name="SEQ", format="J", array=np.array([r["seq"] for r in rows], np.int32)),
            fits.Column(name="T_START", format="D", unit="s", array=np.array([r["t_start_s"] for r in rows], float)),
            fits.Column(name="EXPOSURE", format="D", unit="s", array=np.array([r["exposure_s"] for r in rows], float)),
            fits.Column(name="ACCEPTED", format="L", array=np.array([bool(r["accepted"]) for r in rows])),
            fits.Column(name="REASON", format="16A", array=np.array([r.get("reason") or "" for r in rows])),
            fits.Column(name="SHIFT_PX", format="E", array=np.array([r.get("shift_px") or np.nan for r in rows])),
            fits.Column(name="ROT_DEG", format="E", array=np.array([r.get("rotation_deg") or np.nan for r in rows])),
            fits.Column(name="CORR", format="E", array=np.array([r.get("correlation") or np.nan for r in rows]))]
    table = fits.BinTableHDU.from_columns(cols, name="FRAMES")
    buf = io.BytesIO()
    fits.HDUList([hdu, table]).writeto(buf)
    return buf.getvalue()


def preview_image(img: np.ndarray, max_side: int = 1600, auto_exposure: bool = True) -> np.ndarray:
    """8-bit sRGB (RGB order) preview of a linear image, shrunk to ``max_side``.

    With ``auto_exposure`` the 99.5th percentile maps to white, so a dim exposure is
    still visible; the TIFF keeps the true values.
    """
    h, w = img.shape[:2]
    s = min(1.0, max_side / max(h, w))
    small = cv2.resize(img, (max(1, int(w * s)), max(1, int(h * s))), interpolation=cv2.INTER_AREA) if s < 1 else img
    if auto_exposure:
        hi = float(np.percentile(small, 99.5)) or 1.0
        small = small / max(hi, 1e-6)
    return np.round(linear_to_srgb(small) * 255).astype(np.uint8)


def encode_preview(img: np.ndarray, fmt: str = ".jpg", max_side: int = 1600) -> bytes:
    p = preview_image(img, max_side)
    if p.ndim == 3:
        p = cv2.cvtColor(p, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(fmt, p, [cv2.IMWRITE_JPEG_QUALITY, 90] if fmt == ".jpg" else [])
    if not ok:
        raise OutputError(f"could not encode preview as {fmt}")
    return buf.tobytes()


def write_preview(path: Path, img: np.ndarray, max_side: int = 1600, orientation: int | None = None,
                  fmt: str | None = None, exif: dict[str, str] | None = None) -> Path:
    """The sRGB preview; ``orientation`` (EXIF 1..8, the camera's) is written into it, so viewers
    turn it the way the camera was held, as they do the camera's own JPEGs. A JPEG also gets
    ``exif`` (exiv2 keys: the result's camera, exposure and time, as the TIFF has them) and an sRGB
    ICC profile. ``fmt`` (``.jpg``): the encoding, default ``path``'s suffix."""
    path = Path(path)
    fmt = (fmt or path.suffix or ".jpg").lower()
    data = encode_preview(img, fmt, max_side)
    if fmt in (".jpg", ".jpeg"):
        from .metadata import embed, srgb_icc

        tags = dict(exif or {})
        if orientation and orientation != 1:
            tags["Exif.Image.Orientation"] = str(int(orientation))
        data = embed(data, tags, icc=srgb_icc(mono=img.ndim == 2))
    atomic_write_bytes(path, data)
    return path


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "value"):
        return o.value
    raise TypeError(f"not JSON-serialisable: {type(o)}")


def write_json(path: Path, obj: Any) -> Path:
    atomic_write_bytes(Path(path), json.dumps(obj, indent=2, default=_jsonable).encode())
    return Path(path)


def _summary_text(sidecar: dict[str, Any]) -> str:
    fill = sidecar.get("blur_fill") or {}
    fill_text = f"blur fill {fill.get('mode', 'off')}" + (" applied" if fill.get("applied") else
                                                         f" not applied ({fill['why']})" if fill.get("why") else "")
    return (f"sssi-capture synthetic long exposure: {sidecar.get('frames_accepted')} frames stacked, "
            f"{sidecar.get('integrated_exposure_s')} s integrated; {fill_text}"
            + ("; partial" if sidecar.get("partial") else ""))


#: The files of a result besides its sidecar (its kept ``.burst/`` folder is not one of them).
_RESULT_SUFFIXES = (".tiff", ".tif", ".fits", ".fit", ".fts", ".jpg")


def _result_files(sidecar: Path) -> set[str]:
    """The names of the files an earlier result's sidecar lists as its own (none when there is none)."""
    try:
        paths = json.loads(sidecar.read_text()).get("paths") or {}
    except (OSError, ValueError, AttributeError):
        return set()
    return {Path(p).name for p in paths.values() if isinstance(p, str)}


def write_result(base: Path, image: np.ndarray, sidecar: dict[str, Any], bits: int = 32,
                 preview: bool = True, fmt: str = "tiff", camera: dict[str, Any] | None = None,
                 start: datetime.datetime | None = None, row_order: str | None = None,
                 suffix: str | None = None) -> dict[str, str]:
    """Write ``base.tiff`` (or ``base.fits``), ``base.jpg`` and ``base.json``; the sidecar goes last,
    so its presence means the result is complete. On any failure the files already written are
    removed, so a failed result leaves nothing behind.

    ``camera``: the first frame's camera, lens and capture time (``metadata.FileMeta.for_output``);
    ``start``: when the exposure started (UTC), where the first frame has no time of its own."""
    from . import __version__
    from .metadata import exif_fields

    base = Path(base)
    camera = camera or {}
    if fmt not in ("tiff", "fits"):
        raise OutputError(f"output format {fmt!r}: use 'tiff' or 'fits'")
    paths = {fmt: f"{base}{suffix or '.' + fmt}"}  # keyed by format: .tif is a "tiff", .fit a "fits"
    # Each file is written under a hidden name beside its final one and put in place only once all
    # are written: a write that fails (disk full, overwrite or not) leaves an earlier result of this
    # name as it was (its files were replaced, then removed). The stale-file sweep knows the names.
    staged: dict[Path, Path] = {}

    def stage(final: str | Path) -> Path:
        final = Path(final)
        staged[final] = final.with_name(f".{final.name}.new.part")
        return staged[final]

    try:
        exposure = sidecar.get("integrated_exposure_s")
        exif = exif_fields(camera, exposure, start, f"sssi-capture {__version__}")  # the TIFF's and the preview's
        if fmt == "tiff":
            desc = {"sssi": "sssi-capture", "partial": sidecar.get("partial", False),
                    "frames": sidecar.get("frames_accepted")}
            xmp = {"Xmp.dc.description": _summary_text(sidecar), "Xmp.xmp.CreatorTool": f"sssi-capture {__version__}"}
            write_tiff(stage(paths["tiff"]), image, bits, desc, exif, xmp)
        else:
            start_utc = None
            if camera.get("datetime_original"):
                # The camera's clock; without OffsetTimeOriginal it is taken as this machine's zone.
                t = datetime.datetime.strptime(camera["datetime_original"], "%Y:%m:%d %H:%M:%S")
                off = camera.get("offset_original")
                t = t.replace(tzinfo=datetime.datetime.strptime(off.replace(":", ""), "%z").tzinfo) if off \
                    else t.astimezone()
                ss = camera.get("subsec_original") or ""
                if ss.isdigit():
                    t += datetime.timedelta(seconds=int(ss) / 10 ** len(ss))
                start_utc = t.astimezone(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3]
            elif start is not None:
                start_utc = start.astimezone(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3]
            atomic_write_bytes(stage(paths["fits"]), encode_fits(image, sidecar, camera, start_utc, row_order,
                                                                 bits))
        if preview:
            # The preview is the same image whatever the result's format: it keeps the camera's orientation.
            paths["preview"] = f"{base}.jpg"
            write_preview(stage(paths["preview"]), image, orientation=camera.get("orientation"), fmt=".jpg", exif=exif)
        paths["sidecar"] = f"{base}.json"
        writer = {"tiff_writer": tiff_writer()} if fmt == "tiff" else {}
        write_json(stage(paths["sidecar"]), {**sidecar, "paths": paths, "format": fmt, **writer})
        # All written: the old sidecar goes first (a sidecar says "complete", so a crash between the
        # renames leaves none describing a mix), the new one comes last.
        old_files = _result_files(Path(paths["sidecar"]))
        Path(paths["sidecar"]).unlink(missing_ok=True)
        # An overwrite in another format (or suffix, or without a preview) replaces the whole result:
        # an old result.tiff beside a new result.fits would be described by a sidecar of another run.
        # Only the old result's own files: a master dark night.fits beside night.tiff is not one.
        for old in old_files:
            if Path(old).stem == base.name and Path(old).suffix.lower() in _RESULT_SUFFIXES \
                    and base.parent / old not in staged:
                (base.parent / old).unlink(missing_ok=True)
        for final, tmp in staged.items():
            os.replace(tmp, final)
        _fsync_dir(base.parent)
    except BaseException:
        for tmp in staged.values():
            try:
                tmp.unlink()
            except OSError:
                pass
        raise
    return paths
