"""The result TIFF in one pass through libtiff: pixels, ICC profile, XMP packet and an Exif IFD.

exiv2 can add EXIF to a TIFF only by rewriting the whole file (288 MB at 24 MP, float32 RGB), and
tifffile cannot write an Exif IFD; libtiff, the reference TIFF library, writes it all as the file
is made (issue 11). It is reached through ctypes (Debian's libtiff6, 4.5 or later:
``TIFFOpenExt`` hands its errors to us per file, so they become :class:`TiffWriteError` naming
the file instead of lines on stderr). Where it cannot be loaded, :func:`unavailable` says why and
``output.py`` keeps the tifffile + exiv2 path.

The tag values' types come from libtiff's own field table (``TIFFFieldWithName``), so the
Exif fields are named as exiv2 names them (``Exif.Photo.FNumber`` is libtiff's ``FNumber``).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import datetime
import logging
import threading
from fractions import Fraction
from pathlib import Path

import numpy as np

log = logging.getLogger("sssi.tiffwrite")

# Baseline tags (TIFF 6.0), set by number; every other tag is looked up by name.
_WIDTH, _LENGTH, _BITS, _COMPRESSION, _PHOTOMETRIC, _DESCRIPTION = 256, 257, 258, 259, 262, 270
_SAMPLES, _ROWS_PER_STRIP, _XRES, _YRES, _PLANAR, _RES_UNIT = 277, 278, 282, 283, 284, 296
_SOFTWARE, _DATETIME, _SAMPLE_FORMAT, _XMP, _EXIF_IFD, _ICC = 305, 306, 339, 700, 34665, 34675
_PHOTOMETRIC_MINISBLACK, _PHOTOMETRIC_RGB = 1, 2
_FORMAT_UINT, _FORMAT_IEEEFP = 1, 3
# libtiff's TIFFDataType numbers (tiff.h), for the value kinds our tags take.
_ASCII = 2
_INTEGERS = {1: np.uint8, 3: np.uint16, 4: np.uint32, 6: np.int8, 8: np.int16, 9: np.int32}
_REALS = {5, 10, 11, 12}  # RATIONAL, SRATIONAL, FLOAT, DOUBLE: passed as double (C promotes float)

STRIP_BYTES = 4 << 20  # a few MB per strip: few write calls, and readers never need a huge buffer
_CLASSIC_LIMIT = (1 << 32) - (64 << 20)  # past this, BigTIFF (the IFDs and tag data need room too)

_HANDLER = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_char_p, ctypes.c_char_p,
                            ctypes.c_void_p)
_LOCK = threading.Lock()
_STATE: list = []  # [(lib, None)] once loaded, [(None, why not)] once that failed


class TiffWriteError(OSError):
    """libtiff failed to write the TIFF (its own messages included; ``errno`` when a write to disk failed)."""

    def __init__(self, message: str, err: int | None = None):
        # With the system's words for errno (e.g. "No space left on device"): libtiff's own say only
        # that a write failed, and this text is what a user reads.
        super().__init__(*((err, f"{message}: {os.strerror(err)}") if err else (message,)))


class TiffValueError(ValueError):
    """A tag value or an image the TIFF writer cannot take: nothing was written."""


def _declare(lib: ctypes.CDLL) -> None:
    """Argument and return types of the non-variadic calls (TIFFSetField is variadic: every value
    is passed as an explicit ctypes object instead). A missing symbol raises AttributeError."""
    p, i, u32, sz = ctypes.c_void_p, ctypes.c_int, ctypes.c_uint32, ctypes.c_ssize_t
    for name, res, args in (
            ("TIFFOpenOptionsAlloc", p, []), ("TIFFOpenOptionsFree", None, [p]),
            ("TIFFOpenOptionsSetErrorHandlerExtR", None, [p, _HANDLER, p]),
            ("TIFFOpenOptionsSetWarningHandlerExtR", None, [p, _HANDLER, p]),
            ("TIFFOpenExt", p, [ctypes.c_char_p, ctypes.c_char_p, p]), ("TIFFClose", None, [p]),
            ("TIFFWriteRawStrip", sz, [p, u32, p, sz]), ("TIFFWriteDirectory", i, [p]),
            ("TIFFCreateEXIFDirectory", i, [p]), ("TIFFWriteCustomDirectory", i, [p, ctypes.POINTER(ctypes.c_uint64)]),
            ("TIFFSetDirectory", i, [p, u32]), ("TIFFFieldWithName", p, [p, ctypes.c_char_p]),
            ("TIFFFieldTag", u32, [p]), ("TIFFFieldDataType", i, [p]), ("TIFFFieldPassCount", i, [p]),
            ("TIFFFieldWriteCount", i, [p]), ("TIFFFieldSetGetSize", i, [p])):
        f = getattr(lib, name)
        f.restype, f.argtypes = res, args
    lib.TIFFSetField.restype = i


def _open_lib() -> tuple[ctypes.CDLL | None, str | None]:
    name = ctypes.util.find_library("tiff")
    if name is None:
        return None, "libtiff not found (apt-get install libtiff6)"
    try:
        lib = ctypes.CDLL(name, use_errno=True)
        _declare(lib)
    except (OSError, AttributeError) as e:
        return None, f"libtiff ({name}) cannot be used: {e}; it needs libtiff 4.5 or later (apt-get install libtiff6)"
    return lib, None


def _load() -> tuple[ctypes.CDLL | None, str | None]:
    with _LOCK:
        if not _STATE:
            _STATE.append(_open_lib())
        return _STATE[0]


def unavailable() -> str | None:
    """Why libtiff cannot write our TIFFs here (None: it can). Tried once per process."""
    return _load()[1]


_libc = ctypes.CDLL(None)
_libc.vsnprintf.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_char_p, ctypes.c_void_p]


def _format(module: bytes | None, fmt: bytes | None, ap: int | None) -> str:
    """libtiff's printf-style message, formatted by the C library (x86-64/aarch64 pass va_list by pointer)."""
    buf = ctypes.create_string_buffer(1024)
    try:
        _libc.vsnprintf(buf, len(buf), fmt or b"", ap)
        text = buf.value.decode(errors="replace")
    except Exception:  # the message unformatted rather than none
        text = (fmt or b"").decode(errors="replace")
    return f"{module.decode(errors='replace')}: {text}" if module else text


class _Tiff:
    """One open libtiff handle: its messages collected, every call checked."""

    def __init__(self, lib: ctypes.CDLL, path: Path, mode: str, label: str):
        self.lib, self.label, self.errors, self.warnings = lib, label, [], []
        # The callbacks live as long as the handle: libtiff calls them until TIFFClose.
        self._on_error = _HANDLER(lambda tif, ud, module, fmt, ap: self._note(self.errors, module, fmt, ap))
        self._on_warning = _HANDLER(lambda tif, ud, module, fmt, ap: self._note(self.warnings, module, fmt, ap))
        opts = lib.TIFFOpenOptionsAlloc()
        if not opts:
            raise MemoryError("libtiff could not allocate its open options")
        try:
            lib.TIFFOpenOptionsSetErrorHandlerExtR(opts, self._on_error, None)
            lib.TIFFOpenOptionsSetWarningHandlerExtR(opts, self._on_warning, None)
            ctypes.set_errno(0)
            self.tif = lib.TIFFOpenExt(str(path).encode(), mode.encode(), opts)
        finally:
            lib.TIFFOpenOptionsFree(opts)
        if not self.tif:
            raise self.failure("opening it")

    @staticmethod
    def _note(into: list, module, fmt, ap) -> int:
        into.append(_format(module, fmt, ap))
        return 1  # handled: not passed on to libtiff's global handlers (stderr)

    def failure(self, what: str) -> TiffWriteError:
        err = ctypes.get_errno()  # of the failed write(2), if that was it (zeroed before each call)
        said = "; ".join(self.errors[-3:]) or "no message"
        return TiffWriteError(f"libtiff could not write {self.label}: {what} failed ({said})", err)

    def call(self, what: str, fn, *args, ok=lambda r: r == 1):
        ctypes.set_errno(0)
        r = fn(*args)
        if not ok(r) or self.errors:
            raise self.failure(what)
        return r

    def field(self, name: str) -> int:
        fip = self.lib.TIFFFieldWithName(self.tif, name.encode())
        if not fip:
            self.errors.clear()  # libtiff's "unknown tag" message: ours says it better
            raise TiffValueError(f"libtiff has no tag named {name!r} for {self.label}; leave it out or use "
                                 "one libtiff 4.5 knows (tif_dirinfo.c)")
        return fip

    def set(self, tag: int, *values) -> None:
        self.call(f"setting tag {tag}", self.lib.TIFFSetField, ctypes.c_void_p(self.tif), ctypes.c_uint32(tag), *values)

    def set_named(self, name: str, value: str) -> None:
        """``value`` (as exiv2 takes it: "28/5", "400", text) for libtiff's tag ``name``, in the type
        libtiff's field table gives it."""
        lib, fip = self.lib, self.field(name)
        tag, kind = lib.TIFFFieldTag(fip), lib.TIFFFieldDataType(fip)
        try:
            if kind == _ASCII:
                text = str(value).encode()
                if b"\0" in text:
                    raise ValueError("it holds a NUL character")
                self.set(tag, ctypes.c_char_p(text))
            elif lib.TIFFFieldPassCount(fip):  # a counted array (ISOSpeedRatings): count, then a pointer
                if kind not in _INTEGERS:
                    raise ValueError(f"libtiff type {kind} arrays are not handled")
                size = lib.TIFFFieldSetGetSize(fip)
                items = np.array([int(v) for v in str(value).split()],
                                 {1: np.uint8, 2: np.uint16, 4: np.uint32}[size])
                self.set(tag, ctypes.c_uint32(items.size), items.ctypes.data_as(ctypes.c_void_p))
            elif lib.TIFFFieldWriteCount(fip) == 1 and kind in _INTEGERS:
                v = int(value)
                np.array(v, _INTEGERS[kind])  # out of the tag's range raises here, not in libtiff
                self.set(tag, ctypes.c_int32(v) if v < 0 else ctypes.c_uint32(v))  # C promotes SHORT to int
            elif lib.TIFFFieldWriteCount(fip) == 1 and kind in _REALS:
                self.set(tag, ctypes.c_double(float(Fraction(str(value)))))
            else:
                raise ValueError(f"libtiff type {kind} with count {lib.TIFFFieldWriteCount(fip)} is not handled")
        except (ValueError, OverflowError, ZeroDivisionError) as e:
            raise TiffValueError(f"cannot write {name} = {value!r} into {self.label}: {e}") from None

    def close(self) -> None:
        self.lib.TIFFClose(self.tif)
        self.tif = None
        for w in self.warnings:
            log.warning("libtiff, writing %s: %s", self.label, w)


def write(path: Path, data: np.ndarray, *, description: str = "", software: str = "sssi-capture",
          icc: bytes | None = None, xmp: bytes | None = None, tags: dict[str, str] | None = None,
          label: str | None = None) -> None:
    """Write ``data`` to the new file ``path`` as an uncompressed TIFF, in one pass.

    Parameters
    ----------
    path : Path
        The file to make (a temporary name: ``output.write_tiff`` renames it into place).
    data : ndarray
        float32 or uint16, (H, W) grey or (H, W, 3) RGB; written straight from its buffer, in strips
        of about ``STRIP_BYTES``.
    description, software : str
        ImageDescription and Software (an ``Exif.Image.Software`` in ``tags`` wins).
    icc, xmp : bytes, optional
        The ICC profile (tag 34675) and the XMP packet (tag 700), as made elsewhere.
    tags : dict, optional
        EXIF fields in exiv2 keys: ``Exif.Image.NAME`` goes into the image's own IFD,
        ``Exif.Photo.NAME`` into the Exif IFD; NAME is libtiff's name for the tag.
    label : str, optional
        How errors name the file (the final path, not the temporary one).

    Raises
    ------
    TiffValueError
        A value or an image it cannot take (raised before or while writing; the caller's temporary
        file is then removed, see ``output.atomic_write_path``).
    TiffWriteError
        libtiff is missing or failed to write (with its messages; ``errno`` when a write to disk
        failed, e.g. ENOSPC).
    """
    lib, why = _load()
    label = label or str(path)
    if lib is None:
        raise TiffWriteError(f"cannot write {label} with libtiff: {why}")
    if data.dtype not in (np.float32, np.uint16) or not (data.ndim == 2 or (data.ndim == 3 and data.shape[2] == 3)):
        raise TiffValueError(f"cannot write {label}: a {data.dtype} array of shape {data.shape}; the TIFF "
                             "writer takes float32 or uint16, (H, W) or (H, W, 3)")
    data = np.ascontiguousarray(data, data.dtype.newbyteorder("<"))  # no copy for a C-ordered array here
    tags = tags or {}
    ifd0 = {k.split(".", 2)[2]: v for k, v in tags.items() if k.startswith("Exif.Image.")}
    exif = {k.split(".", 2)[2]: v for k, v in tags.items() if k.startswith("Exif.Photo.")}
    odd = sorted(set(tags) - {f"Exif.Image.{k}" for k in ifd0} - {f"Exif.Photo.{k}" for k in exif})
    if odd:
        raise TiffValueError(f"cannot write {odd} into {label}: only Exif.Image.* and Exif.Photo.* keys go in")
    h, w = data.shape[:2]
    spp = 1 if data.ndim == 2 else 3
    row_bytes = w * spp * data.itemsize
    rows = max(1, min(h, STRIP_BYTES // max(row_bytes, 1)))
    big = data.nbytes + len(icc or b"") + len(xmp or b"") > _CLASSIC_LIMIT
    t = _Tiff(lib, path, "w8l" if big else "wl", label)  # "l": little-endian, as the buffer is
    try:
        u = ctypes.c_uint32
        for tag, v in ((_WIDTH, w), (_LENGTH, h), (_BITS, data.itemsize * 8), (_SAMPLES, spp),
                       (_SAMPLE_FORMAT, _FORMAT_IEEEFP if data.dtype == np.float32 else _FORMAT_UINT),
                       (_PHOTOMETRIC, _PHOTOMETRIC_RGB if spp == 3 else _PHOTOMETRIC_MINISBLACK),
                       (_PLANAR, 1), (_COMPRESSION, 1), (_ROWS_PER_STRIP, rows), (_RES_UNIT, 1)):
            t.set(tag, u(v))
        t.set(_XRES, ctypes.c_double(1.0))
        t.set(_YRES, ctypes.c_double(1.0))  # 1 / 1 / none, as tifffile wrote them
        t.set(_DESCRIPTION, ctypes.c_char_p(description.encode()))
        t.set(_SOFTWARE, ctypes.c_char_p(software.encode()))
        t.set(_DATETIME, ctypes.c_char_p(datetime.datetime.now().strftime("%Y:%m:%d %H:%M:%S").encode()))
        for blob, tag in ((icc, _ICC), (xmp, _XMP)):
            if blob:
                t.set(tag, u(len(blob)), ctypes.c_char_p(bytes(blob)))
        for name, v in ifd0.items():
            t.set_named(name, v)
        if exif:
            t.set(_EXIF_IFD, ctypes.c_uint64(0))  # reserves the entry; its offset is known once the Exif IFD is written
        base = data.ctypes.data
        for k, y in enumerate(range(0, h, rows)):
            n = min(rows, h - y) * row_bytes
            t.call(f"writing strip {k}", lib.TIFFWriteRawStrip, t.tif, k, base + y * row_bytes, n,
                   ok=lambda r, n=n: r == n)
        t.call("writing the image's directory", lib.TIFFWriteDirectory, t.tif)
        if exif:
            # libtiff 4.5's order (TIFFCustomDirectory(3tiff), test/custom_dir_EXIF_231.c): the Exif IFD
            # as a custom directory, then back to the image's directory to point at it.
            t.call("starting the Exif IFD", lib.TIFFCreateEXIFDirectory, t.tif, ok=lambda r: r == 0)
            for name, v in exif.items():
                t.set_named(name, v)
            offset = ctypes.c_uint64(0)
            t.call("writing the Exif IFD", lib.TIFFWriteCustomDirectory, t.tif, ctypes.byref(offset))
            t.call("rereading the image's directory", lib.TIFFSetDirectory, t.tif, 0)
            t.set(_EXIF_IFD, ctypes.c_uint64(offset.value))
            t.call("rewriting the image's directory", lib.TIFFWriteDirectory, t.tif)
    finally:
        t.close()
    if t.errors:  # raised while closing (the last flush)
        raise t.failure("closing it")
