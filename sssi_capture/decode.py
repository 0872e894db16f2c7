"""Turning files and camera downloads into pixel arrays (JPEG/PNG/TIFF via OpenCV, RAW via rawpy).

Decoders return code values plus how to linearise them; ``color.linearize`` does the rest.
"""
from __future__ import annotations

import io
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .frames import Encoding, Layout, PixelFormat
from .metadata import EMPTY_FILE, FITS_SUFFIXES, is_empty_file  # FITS suffixes: kept with the FITS header reader

RAW_SUFFIXES = {".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw"}
IMAGE_SUFFIXES = {".png", ".tif", ".tiff", ".jpg", ".jpeg"} | RAW_SUFFIXES | FITS_SUFFIXES
VIDEO_SUFFIXES = {".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v"}


class DecodeError(ValueError):
    """A file or download could not be read as an image."""


class UnsupportedImage(DecodeError):
    """An intact image of a kind we do not stack (its sample type or shape): the user's to convert,
    not a damaged frame to reject."""


@dataclass
class Decoded:
    pixels: np.ndarray
    pixel_format: PixelFormat
    encoding: Encoding
    metadata: dict[str, Any]


def _from_cv(img: np.ndarray | None, what: str, encoding: Encoding | None, bgr: bool = True) -> Decoded:
    if img is None:
        raise DecodeError(f"{what}: not a readable PNG/TIFF/JPEG image")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    if img.ndim == 3 and bgr:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.dtype == np.uint8:
        bits = 8
    elif img.dtype == np.uint16:
        bits = 16
    elif img.dtype == np.float32:
        bits = 32
        if not np.isfinite(img).all():  # dead pixels marked NaN/inf (as in FITS, read_fits): 0, else NaN everywhere
            img = np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)
    else:
        raise UnsupportedImage(f"{what}: sample type {img.dtype} unsupported (use 8/16-bit integer or float32)")
    # 8-bit files are display-encoded (sRGB); 16-bit and float are taken as linear unless told.
    enc = encoding or (Encoding.SRGB if bits == 8 else Encoding.LINEAR)
    layout = Layout.MONO if img.ndim == 2 else Layout.RGB
    return Decoded(np.ascontiguousarray(img), PixelFormat(layout, bits), enc, {})


def require_rawpy():
    """rawpy, else an ImportError naming the pip that installs it (a camera's RAW files need it)."""
    from .install import require

    return require("rawpy", "to read RAW files (DNG, NEF, CR2, CR3, ARW, ...)")


def decode_raw(data: bytes | str | Path, half_size: bool = True, name: str | None = None) -> Decoded:
    """RAW (DNG, CR2, NEF, ...) to linear 16-bit RGB with rawpy.

    Black and white levels are applied by LibRaw; no gamma, no auto-brightening, so
    the values are linear in scene light. ``half_size`` demosaics by 2x2 binning,
    which is fast and avoids interpolation.
    """
    rawpy = require_rawpy()
    what = name or (Path(data).name if isinstance(data, (str, Path)) else "RAW data")
    try:
        raw = rawpy.imread(io.BytesIO(data)) if isinstance(data, (bytes, bytearray, memoryview)) else rawpy.imread(str(data))
    except Exception as e:  # rawpy raises several LibRaw error types
        raise DecodeError(f"{what}: not a readable RAW file ({e})") from e
    with raw:
        try:  # LibRaw reads a truncated file's header and fails only here, unpacking its pixels
            rgb = raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=True,
                                  half_size=half_size, user_flip=0)
        except Exception as e:
            raise DecodeError(f"{what}: not a readable RAW file: its image data is damaged or cut short "
                              f"({e}); copy it from the card again") from e
        meta = {"black_level": [int(v) for v in raw.black_level_per_channel], "white_level": int(raw.white_level)}
    return Decoded(np.ascontiguousarray(rgb), PixelFormat(Layout.RGB, 16), Encoding.LINEAR, meta)


def decode_bytes(data: bytes, name: str, encoding: Encoding | None = None, raw_half_size: bool = True) -> Decoded:
    """Decode a downloaded file by its content (JPEG, TIFF-based RAW/DNG), else by its name's suffix."""
    suffix = Path(name).suffix.lower()
    if data[:2] != b"\xff\xd8" and (suffix in RAW_SUFFIXES or data[:4] in (b"II*\x00", b"MM\x00*")):
        try:
            return decode_raw(data, raw_half_size, Path(name).name)
        except DecodeError:
            if suffix in RAW_SUFFIXES:
                raise  # a plain TIFF falls through to OpenCV
    arr = np.frombuffer(data, np.uint8)
    comps = _jpeg_components(data)
    _check_jpeg(data, comps, name)
    turbo = _turbo() if comps in (1, 3) else None
    if turbo is not None:
        # The system's libjpeg-turbo through PyTurboJPEG: 69 against 104 ms per 24 MP frame for
        # OpenCV's bundled decoder, pixel for pixel the same (measured).
        tj, rgb, grey = turbo
        try:
            img = tj.decode(data, pixel_format=rgb if comps == 3 else grey)
        except OSError as e:
            raise DecodeError(f"{name}: not a readable JPEG ({e})") from None
        return _from_cv(img if comps == 3 else img[..., 0], name, encoding, bgr=False)
    if comps == 3:
        # Decoded straight to RGB: 106 against 128 ms per 24 MP frame with a BGR->RGB pass after
        # (measured). Orientation is left alone, as with every other file.
        img = cv2.imdecode(arr, cv2.IMREAD_COLOR_RGB | cv2.IMREAD_IGNORE_ORIENTATION)
        return _from_cv(img, name, encoding, bgr=False)
    return _from_cv(_imdecode_tiff_as_stored(data), name, encoding)


def _quarter_turn_tag(f: io.BufferedIOBase) -> tuple[int, str] | None:
    """Where a TIFF's (or BigTIFF's) IFD0 Orientation value is (file offset, byte order), when it is
    5-8 (the picture stored turned a quarter: a camera held in portrait); else None."""
    head = f.read(16)
    order = {b"II": "<", b"MM": ">"}.get(head[:2])
    if order is None or len(head) < 8:
        return None
    magic = struct.unpack(order + "H", head[2:4])[0]
    if magic == 42:  # classic: 4-byte offsets, 12-byte entries of tag, type, count (4), value (4)
        ifd, count_fmt, entry, at_count = struct.unpack(order + "I", head[4:8])[0], "H", 12, "I"
    elif magic == 43 and len(head) == 16:  # BigTIFF: 8-byte offsets, 20-byte entries
        ifd, count_fmt, entry, at_count = struct.unpack(order + "Q", head[8:16])[0], "Q", 20, "Q"
    else:
        return None
    end = f.seek(0, io.SEEK_END)
    size = struct.calcsize(order + count_fmt)
    if ifd + size > end:  # an IFD past the end (a file cut short, or a garbage offset): for the decoder to refuse
        return None
    f.seek(ifd)
    n_entries = struct.unpack(order + count_fmt, f.read(size))[0]
    if n_entries * entry > end - ifd - size:  # more entries than the file holds: damaged, the decoder's to refuse
        return None
    entries = f.read(entry * n_entries)
    value_at = 4 + struct.calcsize(order + at_count)
    for at in range(0, len(entries) - entry + 1, entry):
        tag, kind = struct.unpack(order + "HH", entries[at:at + 4])
        n = struct.unpack(order + at_count, entries[at + 4:value_at + at])[0]
        if tag == 274 and kind == 3 and n == 1:
            value = struct.unpack(order + "H", entries[at + value_at:at + value_at + 2])[0]
            return (ifd + size + at + value_at, order) if 5 <= value <= 8 else None
    return None


def _imdecode_tiff_as_stored(data: bytes | bytearray) -> np.ndarray | None:
    """OpenCV's decode of an image file, a TIFF with Orientation 5-8 too: OpenCV (5.1) reads none of
    those, so it reads a copy whose tag says 1. The pixels are kept as stored, as a JPEG's are: the
    orientation goes on in the metadata (read by exiv2) to the result's own tag."""
    where = _quarter_turn_tag(io.BytesIO(data))
    if where is not None:
        data = bytearray(data)
        data[where[0]:where[0] + 2] = struct.pack(where[1] + "H", 1)
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def _imread(p: Path) -> np.ndarray | None:
    """``cv2.imread`` as stored; a TIFF turned a quarter through :func:`_imdecode_tiff_as_stored`."""
    if p.suffix.lower() in (".tif", ".tiff"):
        try:
            with open(p, "rb") as f:
                turned = _quarter_turn_tag(f) is not None
        except OSError:
            turned = False
        if turned:
            return _imdecode_tiff_as_stored(p.read_bytes())
    return cv2.imread(str(p), cv2.IMREAD_UNCHANGED)


_TURBO: tuple | bool | None = None


def _turbo():
    """PyTurboJPEG on the system's libjpeg-turbo, if both are there (optional), else None."""
    global _TURBO
    if _TURBO is None:
        try:
            from turbojpeg import TJPF_GRAY, TJPF_RGB, TurboJPEG

            _TURBO = (TurboJPEG(), TJPF_RGB, TJPF_GRAY)  # decode() is per-call state: thread-safe
        except (ImportError, RuntimeError, OSError):
            _TURBO = False
    return _TURBO or None


def _jpeg_components(data: bytes) -> int | None:
    """Colour components of a baseline/progressive JPEG (from its SOF header), else None."""
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, min(len(data), 1 << 20)
    while i + 4 <= n and data[i] == 0xFF:
        marker, seg = data[i + 1], int.from_bytes(data[i + 2:i + 4], "big")
        if marker in (0xC0, 0xC1, 0xC2):
            return data[i + 9] if i + 9 < n else None
        if marker in (0xD9, 0xDA):  # end, or start of scan before any frame header
            return None
        i += 2 + seg
    return None


def _first_scan(data: bytes) -> int:
    """Offset of a JPEG's first start-of-scan marker, walking the marker segments (0 if not found)."""
    i = 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        if data[i + 1] == 0xDA:
            return i
        if data[i + 1] == 0xFF:  # fill byte
            i += 1
            continue
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    return 0


def _check_jpeg(data: bytes, comps: int | None, name: str) -> None:
    """Refuse what libjpeg would decode without complaint but wrongly: a JPEG cut short (it greys
    the missing rows and only warns) and a CMYK one (its inks taken for RGB)."""
    if data[:2] != b"\xff\xd8":
        return
    if comps == 4:
        raise UnsupportedImage(f"{Path(name).name}: a CMYK JPEG (a print separation): convert it to RGB (sRGB) "
                               "first, e.g. with GIMP, darktable or `convert IN.jpg -colorspace sRGB OUT.jpg`")
    # The end-of-image marker after the image's first scan (entropy-coded data never holds 0xFFD9; the
    # EXIF thumbnail's scan is inside APP1, skipped); bytes after it (padding, a phone's video) are allowed.
    if not data.rstrip(b"\0").endswith(b"\xff\xd9") and data.rfind(b"\xff\xd9") < _first_scan(data):
        raise DecodeError(f"{Path(name).name}: JPEG truncated (no end-of-image marker after its last scan: cut "
                          "short on the card or in the copy); copy it from the card again")


def read_image(path: str | Path, encoding: Encoding | None = None, raw_half_size: bool = True) -> Decoded:
    p = Path(path)
    if is_empty_file(p):  # any kind: a file the camera is still writing
        raise DecodeError(f"{p}: {EMPTY_FILE}")
    if p.suffix.lower() in RAW_SUFFIXES:
        return decode_raw(p, raw_half_size)
    if p.suffix.lower() in FITS_SUFFIXES:
        return read_fits(p)
    if p.suffix.lower() in (".jpg", ".jpeg"):  # read whole: the truncation check needs the bytes anyway
        try:
            data = p.read_bytes()
        except OSError as e:
            raise DecodeError(f"{p}: not readable ({e.strerror})") from e
        if not data:  # (cv2.imdecode raises on an empty buffer)
            raise DecodeError(f"{p}: {EMPTY_FILE}")
        return decode_bytes(data, str(p), encoding, raw_half_size)  # the downloads' decoder: libjpeg-turbo when there
    return _from_cv(_imread(p), str(p), encoding)


_BAYER = {"RGGB": Layout.BAYER_RGGB, "BGGR": Layout.BAYER_BGGR, "GRBG": Layout.BAYER_GRBG, "GBRG": Layout.BAYER_GBRG}


def _float_counts(data: np.ndarray) -> bool:
    """Is this float frame in counts (0..65535) rather than fractions of full scale (0..1)? Judged
    by its bulk, not its brightest pixel: one cosmic ray or saturated core above 1 (another
    program's flat division does not clip) made a whole frame of fractions counts, and black.
    Counts have more than 1 % of their samples above 1: the sky, a bias, or the read noise of a
    bias-subtracted dark (a few counts); fractions have their clipped highlights at most."""
    if data.size == 0:
        return False
    step = max(1, int(np.sqrt(data.size / 100_000)))  # ~100k samples: ~1 ms, not a sort of the frame
    sample = data[::step, ::step] if data.ndim >= 2 else data[::step]
    return float(np.percentile(sample, 99)) > 1.0


def read_fits(path: str | Path) -> Decoded:
    """A FITS frame as INDI/Ekos, ALS and Siril write them: the primary HDU (or the first image
    extension), BZERO/BSCALE applied by astropy, a Bayer mosaic where BAYERPAT says so
    (XBAYROFF/YBAYROFF shift the pattern), rows as stored. Integer data is linear at its bit
    depth; float data in [0, 1] is kept, float data whose bulk is above 1 is taken as 16-bit counts
    (:func:`_float_counts`)."""
    from .metadata import read_fits_meta, require_fits

    fits = require_fits()

    p = Path(path)
    try:
        with fits.open(str(p), memmap=False) as hdul:
            hdu = next((h for h in hdul if getattr(h, "is_image", False) and h.data is not None), None)
            if hdu is None:
                raise UnsupportedImage(f"{p.name}: no image in this FITS file (every HDU is empty or a table)")
            header, data = hdu.header, np.asarray(hdu.data)
    except DecodeError:
        raise
    except Exception as e:  # astropy raises OSError, ValueError, VerifyError... for a broken header
        raise DecodeError(f"{p.name}: not a readable FITS image (NAXIS/BITPIX or data unreadable: {e})") from e
    meta = read_fits_meta(p, header)
    if data.ndim == 3 and data.shape[0] == 1:
        data = data[0]  # a mono frame written as a cube of one plane (NAXIS3 = 1)
    if data.ndim == 3 and data.shape[0] == 3:
        data = np.moveaxis(data, 0, -1)  # FITS colour cubes are planes (NAXIS3 = 3)
    elif data.ndim != 2:
        raise UnsupportedImage(f"{p.name}: FITS image of shape {data.shape} unsupported (use 2-D frames or 3-plane colour)")
    if data.dtype.kind == "f":
        # Non-finite samples (bad pixels some pipelines mark NaN or inf) are dead pixels: 0. An inf left
        # in (as float32's largest) ruined every frame's registration and the result.
        data = np.nan_to_num(data.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        if _float_counts(data):
            data = data / np.float32(65535.0)
        bits = 32
    elif data.dtype == np.uint8:
        bits = 8
    elif data.dtype.kind in "ui":
        data = np.clip(data, 0, 65535).astype(np.uint16)
        bits = 16
    else:
        raise UnsupportedImage(f"{p.name}: FITS sample type {data.dtype} unsupported")
    if data.ndim == 3:
        layout = Layout.RGB
    elif meta.bayer_pattern:
        layout = _BAYER[meta.bayer_pattern]
    else:
        layout = Layout.MONO
    md = {"fits_row_order": meta.row_order or ""}  # "": a FITS frame that does not say
    return Decoded(np.ascontiguousarray(data), PixelFormat(layout, bits), Encoding.LINEAR, md)
