"""What camera files say about themselves, and what our results say about themselves.

Reading: EXIF capture time (DateTimeOriginal + SubSecTimeOriginal + OffsetTimeOriginal),
ExposureTime and the camera's identity, through python-exiv2 (libexiv2 reads JPEG, TIFF, DNG,
PNG and the RAW formats, CR3 included); FITS headers (DATE-OBS, EXPTIME, INSTRUME, BAYERPAT)
through astropy. Writing: the EXIF and XMP of a result TIFF and preview (exiv2), and a linear
ICC profile (``linear_icc``) so that other programs do not take linear values as sRGB.
"""
from __future__ import annotations

import datetime
import math
import struct
import threading
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

FITS_SUFFIXES = {".fits", ".fit", ".fts"}
#: FITS cards of the first frame that hold for the stack too (it is in that frame's viewpoint) and
#: that plate solvers and stackers read: target, filter, optics, pixel size, pointing, site, sensor gain.
FITS_KEPT = ("OBJECT", "FILTER", "FOCALLEN", "APTDIA", "XPIXSZ", "YPIXSZ", "RA", "DEC", "OBJCTRA", "OBJCTDEC",
             "EQUINOX", "SITELAT", "SITELONG", "SITEELEV", "OBSERVER", "GAIN", "OFFSET")

_EPOCH = datetime.datetime(1970, 1, 1)
_LOCK = threading.Lock()
_exiv2 = None


def _lib():
    """python-exiv2, quietened (its warnings about odd files go to our warnings instead)."""
    global _exiv2
    if _exiv2 is None:
        with _LOCK:
            from .install import require

            exiv2 = require("exiv2", "to write every result's EXIF/XMP and to read camera files' metadata",
                            name="python-exiv2")

            exiv2.LogMsg.setLevel(exiv2.LogMsg.Level.mute)  # CR3 (BMFF) support is built into libexiv2 0.28
            exiv2.XmpParser.initialize()  # once, before any thread (gphoto decodes on a pool) reads XMP
            _exiv2 = exiv2
    return _exiv2


def require_fits():
    """astropy.io.fits, else :class:`~sssi_capture.install.MissingPackage` naming its pip (checked
    before a FITS stack starts: else its frames are stacked only to be lost at the write)."""
    from .install import require as require_package

    return require_package("astropy.io.fits", "to read and write FITS files")


def require() -> None:
    """Raise ImportError, naming the install, unless python-exiv2 loads (a daemon checks at start: else
    it would take exposures whose results it could not write)."""
    _lib()


def camera_name(make: str | None, model: str | None) -> str | None:
    """A camera named from EXIF Make and Model (FITS INSTRUME, messages): a model that already
    starts with the make's first word (Canon's "Canon EOS 80D", Nikon's "NIKON D850" beside
    "NIKON CORPORATION") stands alone; None when neither says."""
    make, model = (make or "").strip(), (model or "").strip()
    if make and model and model.lower().startswith(make.split()[0].lower()):
        return model
    return " ".join(p for p in (make, model) if p) or None


@dataclass
class FileMeta:
    """One file's own account of its capture; ``None`` where it says nothing."""

    time_s: float | None = None  # capture start on the camera's clock (naive local time, seconds)
    subsec: bool = False  # time_s has sub-second digits (a burst needs them)
    datetime_original: str | None = None  # "YYYY:MM:DD HH:MM:SS", as written
    subsec_original: str | None = None  # the digits, as written
    offset_original: str | None = None  # "+01:00", as written
    exposure_s: float | None = None
    make: str | None = None
    model: str | None = None
    lens_model: str | None = None
    iso: int | None = None
    f_number: float | None = None
    focal_length_mm: float | None = None
    orientation: int | None = None  # EXIF 1..8
    width_px: int | None = None
    height_px: int | None = None
    bayer_pattern: str | None = None  # FITS BAYERPAT (with XBAYROFF/YBAYROFF applied)
    row_order: str | None = None  # FITS ROWORDER, as written
    binning: tuple[int, int] | None = None  # FITS XBINNING, YBINNING
    ccd_temp_c: float | None = None  # FITS CCD-TEMP (degC), the sensor's temperature for this frame
    image_type: str | None = None  # FITS IMAGETYP, as written ("Light Frame", "Dark Frame", "FLAT"...)
    filter_name: str | None = None  # FITS FILTER (a filter wheel's position name: "L", "Ha"...)
    fits_cards: dict[str, Any] = field(default_factory=dict)  # FITS_KEPT cards, as written
    icc_profile: str | None = None  # the embedded ICC profile's description
    icc_not_srgb: str | None = None  # how that profile differs from sRGB (None: sRGB, or none embedded)
    icc_linear: bool | None = None  # that profile's tone curve is linear (None: none, or not told)
    bits_per_sample: int | None = None  # TIFF BitsPerSample / PNG bit depth, where the file says
    error: str | None = None  # the metadata could not be read: why
    unreadable: bool = False  # not even opened: a damaged file (its frame will be rejected when read)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def camera(self) -> str | None:
        return camera_name(self.make, self.model)

    @property
    def time_utc_s(self) -> float | None:
        """``time_s`` put in UTC by OffsetTimeOriginal where the file gives it (else as ``time_s``):
        a clock that changes zone or daylight saving mid-burst (phones do) jumps an hour otherwise."""
        off = self.offset_original or ""
        if self.time_s is None or not (len(off) == 6 and off[0] in "+-" and off[3] == ":"
                                       and (off[1:3] + off[4:]).isdigit()):
            return self.time_s
        return self.time_s - (1 if off[0] == "+" else -1) * (int(off[1:3]) * 3600 + int(off[4:]) * 60)

    def for_output(self) -> dict[str, Any]:
        """The fields a result's EXIF takes from its first frame."""
        keep = ("make", "model", "lens_model", "iso", "f_number", "focal_length_mm", "orientation",
                "datetime_original", "subsec_original", "offset_original", "binning", "ccd_temp_c", "fits_cards")
        return {k: v for k, v in asdict(self).items() if k in keep and v is not None and v != {}}


def _stamp_seconds(text: str) -> float:
    stamp = datetime.datetime.strptime(text.strip(), "%Y:%m:%d %H:%M:%S")
    return (stamp - _EPOCH).total_seconds()


_KEYS: dict[str, str | None] = {}


def _key(name: str) -> str | None:
    """The exiv2 key for ``name`` (checked once: an unknown key name aborts libexiv2 on lookup)."""
    if name not in _KEYS:
        try:
            _KEYS[name] = _lib().ExifKey(name).key()
        except Exception:
            _KEYS[name] = None
    return _KEYS[name]


def _has(ed, name: str) -> bool:
    key = _key(name)
    return key is not None and key in ed


def _ascii(ed, key: str) -> str | None:
    if not _has(ed, key):
        return None
    s = ed[key].toString().split("\x00")[0].strip()
    return s or None


def _rational(ed, key: str) -> float | None:
    if not _has(ed, key):
        return None
    num, den = ed[key].toRational()
    return num / den if den else None


#: What an empty file is, said for its metadata and its pixels alike.
EMPTY_FILE = "empty (0 bytes): still being written by the camera, or a copy cut short; copy it again once written"


def is_empty_file(path: str | Path) -> bool:
    """A file of 0 bytes (one that cannot be looked at is not said to be empty)."""
    try:
        return Path(path).stat().st_size == 0
    except OSError:
        return False


def read_meta(source: str | Path | bytes, name: str | None = None) -> FileMeta:
    """A camera file's metadata (path or downloaded bytes). Never raises: what cannot be read
    is absent, and a damaged block says why in ``error``."""
    what = name or (Path(source).name if not isinstance(source, (bytes, bytearray, memoryview)) else "data")
    if not isinstance(source, (bytes, bytearray, memoryview)) and Path(source).suffix.lower() in FITS_SUFFIXES:
        return read_fits_meta(source)
    exiv2 = _lib()
    out = FileMeta()
    try:
        img = exiv2.ImageFactory.open(bytes(source) if isinstance(source, memoryview) else
                                      source if isinstance(source, (bytes, bytearray)) else str(source))
        img.readMetadata()
        ed = img.exifData()
        try:
            out.width_px, out.height_px = int(img.pixelWidth()) or None, int(img.pixelHeight()) or None
        except Exception:
            pass
    except Exception as e:  # exiv2 raises Exiv2Error for damaged files (its args: code, message)
        out.error, out.unreadable = f"{what}: metadata unreadable ({getattr(e, 'message', None) or e})", True
        if not isinstance(source, (bytes, bytearray, memoryview)) and is_empty_file(source):
            out.error = f"{what}: {EMPTY_FILE}"
        return out
    try:
        if img.iccProfileDefined():
            out.icc_profile, out.icc_not_srgb, out.icc_linear = icc_summary(bytes(img.iccProfile().data()))
    except Exception:  # a profile we cannot read says nothing about the frames' timing
        pass
    try:  # a camera set to Adobe RGB often embeds no profile, only says so in EXIF (DCF: R03)
        if out.icc_profile is None and _has(ed, "Exif.Photo.ColorSpace") \
                and ed["Exif.Photo.ColorSpace"].toInt64() == 65535 and _ascii(ed, "Exif.Iop.InteroperabilityIndex") == "R03":
            out.icc_profile, out.icc_not_srgb = "Adobe RGB (EXIF ColorSpace uncalibrated, DCF R03)", "other primaries than sRGB's"
    except Exception:
        pass
    try:
        try:
            out.bits_per_sample = _bits(source, ed, img.mimeType())
        except Exception:  # (OSError, exiv2's own): the depth is only for a hint
            pass
        out.make = _ascii(ed, "Exif.Image.Make")
        out.model = _ascii(ed, "Exif.Image.Model")
        out.lens_model = _ascii(ed, "Exif.Photo.LensModel")
        if _has(ed, "Exif.Photo.ISOSpeedRatings"):
            out.iso = int(ed["Exif.Photo.ISOSpeedRatings"].toInt64())
        out.f_number = _rational(ed, "Exif.Photo.FNumber")
        out.focal_length_mm = _rational(ed, "Exif.Photo.FocalLength")
        if _has(ed, "Exif.Image.Orientation"):
            out.orientation = int(ed["Exif.Image.Orientation"].toInt64())
        out.exposure_s = _rational(ed, "Exif.Photo.ExposureTime") or _rational(ed, "Exif.Image.ExposureTime")
        # TIFF/EP files (some RAWs, DNGs) keep the capture time in IFD0 rather than the Exif IFD;
        # exiv2 has no name for SubSecTimeOriginal there, only its number.
        for grp, subsec in (("Exif.Photo", "Exif.Photo.SubSecTimeOriginal"), ("Exif.Image", "Exif.Image.0x9291")):
            when = _ascii(ed, f"{grp}.DateTimeOriginal")
            if when:
                out.datetime_original = when
                out.subsec_original = _ascii(ed, subsec)
                out.offset_original = _ascii(ed, "Exif.Photo.OffsetTimeOriginal")
                break
        if out.datetime_original:
            out.time_s = _stamp_seconds(out.datetime_original)
            digits = out.subsec_original or ""
            if digits.isdigit():
                out.time_s += int(digits) / 10 ** len(digits)
                out.subsec = True
    except (ValueError, OverflowError, TypeError) as e:
        out.error = f"{what}: damaged EXIF ({e})"
        out.time_s, out.subsec = None, False
    return out


def _srgb_decode(x: float) -> float:
    return x / 12.92 if x <= 0.04045 else ((x + 0.055) / 1.055) ** 2.4


def _trc(tag: bytes):
    """An ICC tone curve ('curv' or 'para') as a function on [0, 1], or None if unknown."""
    kind = tag[:4]
    if kind == b"curv":
        n = struct.unpack(">I", tag[8:12])[0]
        if n == 0:
            return lambda x: x
        if n == 1:
            g = struct.unpack(">H", tag[12:14])[0] / 256.0
            return lambda x: x ** g
        table = struct.unpack(f">{n}H", tag[12:12 + 2 * n])

        def lookup(x: float) -> float:
            i = x * (n - 1)
            lo = min(int(i), n - 2)
            return (table[lo] + (table[lo + 1] - table[lo]) * (i - lo)) / 65535.0
        return lookup
    if kind == b"para":
        ftype = struct.unpack(">H", tag[8:10])[0]
        count = {0: 1, 1: 3, 2: 4, 3: 5, 4: 7}.get(ftype)
        if count is None:
            return None
        v = [x / 65536.0 for x in struct.unpack(f">{count}i", tag[12:12 + 4 * count])] + [0.0] * 7
        g, a, b, c, d, e, f = v[:7]
        if ftype == 0:
            return lambda x: x ** g
        if ftype == 1:
            return lambda x: (a * x + b) ** g if x >= -b / a else 0.0
        if ftype == 2:
            return lambda x: (a * x + b) ** g + c if x >= -b / a else c
        if ftype == 3:
            return lambda x: (a * x + b) ** g if x >= d else c * x
        return lambda x: (a * x + b) ** g + e if x >= d else c * x + f
    return None


def _bits(source, ed, mime: str) -> int | None:
    """Bits per sample of a TIFF (its IFD0) or PNG (IHDR), else None."""
    if _has(ed, "Exif.Image.BitsPerSample") and _has(ed, "Exif.Image.PhotometricInterpretation"):
        return int(ed["Exif.Image.BitsPerSample"].toInt64(0))
    if mime != "image/png":  # exiv2 has read the file: only a PNG's depth needs its header read again
        return None
    if isinstance(source, (bytes, bytearray, memoryview)):
        head = bytes(source[:25])
    else:
        with open(source, "rb") as f:
            head = f.read(25)
    return head[24] if len(head) == 25 and head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR" else None


def icc_summary(profile: bytes) -> tuple[str | None, str | None, bool | None]:
    """An embedded ICC profile's description; when it is not sRGB, how it differs (other primaries,
    another tone curve, not RGB; None for sRGB or what cannot be told); whether its tone curve is
    linear (None when not told)."""
    n = struct.unpack(">I", profile[128:132])[0]
    tags = {}
    for k in range(min(n, 64)):
        sig, off, size = struct.unpack(">4sII", profile[132 + 12 * k:144 + 12 * k])
        tags[sig] = profile[off:off + size]
    desc = None
    d = tags.get(b"desc", b"")
    if d[:4] == b"desc":
        desc = d[12:12 + struct.unpack(">I", d[8:12])[0]].split(b"\0")[0].decode("latin-1").strip() or None
    elif d[:4] == b"mluc" and struct.unpack(">I", d[8:12])[0]:
        length, offset = struct.unpack(">II", d[20:28])
        desc = d[offset:offset + length].decode("utf-16-be", "replace").strip("\0 ") or None
    space = profile[16:20]
    curve_sig = b"kTRC" if space == b"GRAY" else b"rTRC"
    if space not in (b"RGB ", b"GRAY"):
        return desc, f"a {space.decode('latin-1').strip()} profile, not RGB", None
    why = []
    if space == b"RGB ":
        srgb = [c for col in _SRGB_D50 for c in col]
        got = []
        for sig in (b"rXYZ", b"gXYZ", b"bXYZ"):
            t = tags.get(sig, b"")
            if t[:4] != b"XYZ ":
                return desc, None, None  # a LUT-based profile: nothing we can tell cheaply
            got += [v / 65536.0 for v in struct.unpack(">3i", t[8:20])]
        if max(abs(a - b) for a, b in zip(got, srgb)) > 0.02:
            why.append("other primaries than sRGB's")
    trc = _trc(tags.get(curve_sig, b""))
    points = (0.1, 0.3, 0.5, 0.8)
    if trc is not None and max(abs(trc(x) - _srgb_decode(x)) for x in points) > 0.02:
        why.append("another tone curve than sRGB's")
    linear = None if trc is None else max(abs(trc(x) - x) for x in points) <= 0.02
    return desc, " and ".join(why) or None, linear


def read_fits_meta(path: str | Path, header=None) -> FileMeta:
    """DATE-OBS (UTC, ISO 8601; a date alone with the time in TIME-OBS), EXPTIME, INSTRUME, BAYERPAT
    (+XBAYROFF/YBAYROFF), ROWORDER, XBINNING/YBINNING, CCD-TEMP, IMAGETYP and FILTER."""
    out = FileMeta()
    if header is None:
        fits = require_fits()  # outside the try: a missing package is not an unreadable header
    try:
        if header is None:
            header = fits.getheader(str(path), 0)
    except Exception as e:
        out.error, out.unreadable = f"{Path(path).name}: FITS header unreadable ({e})", True
        return out
    try:
        exp = header.get("EXPTIME", header.get("EXPOSURE"))
        out.exposure_s = float(exp) if exp is not None else None
        out.model = str(header["INSTRUME"]).strip() if "INSTRUME" in header else None
        out.lens_model = str(header["TELESCOP"]).strip() if "TELESCOP" in header else None
        if "GAIN" in header:
            out.extra["gain"] = header["GAIN"]
        out.width_px, out.height_px = int(header.get("NAXIS1", 0)) or None, int(header.get("NAXIS2", 0)) or None
        out.row_order = str(header["ROWORDER"]).strip().upper() if "ROWORDER" in header else None
        out.binning, out.ccd_temp_c = fits_binning_temp(header)
        out.image_type = str(header["IMAGETYP"]).strip() or None if "IMAGETYP" in header else None
        out.filter_name = str(header["FILTER"]).strip() or None if "FILTER" in header else None
        out.fits_cards = {k: header[k] for k in FITS_KEPT
                          if k in header and isinstance(header[k], (str, int, float)) and header[k] != ""}
        pat = str(header.get("BAYERPAT", "")).strip().upper()
        if pat and pat not in ("NONE", "MONO"):
            if len(pat) != 4 or set(pat) - set("RGB"):
                raise ValueError(f"BAYERPAT {pat!r} is not a 2x2 pattern such as RGGB")
            dx, dy = int(header.get("XBAYROFF", 0)) % 2, int(header.get("YBAYROFF", 0)) % 2
            rows = [pat[:2], pat[2:]]
            rows = rows[dy:] + rows[:dy]
            rows = [r[dx:] + r[:dx] for r in rows]
            out.bayer_pattern = "".join(rows)
        when = header.get("DATE-OBS")
        if when and "T" not in str(when) and " " not in str(when).strip() and header.get("TIME-OBS"):
            when = f"{str(when).strip()}T{str(header['TIME-OBS']).strip()}"  # the date and time in two cards
        if when:
            t = datetime.datetime.fromisoformat(str(when).strip().replace("Z", ""))
            if t.tzinfo is not None:
                t = t.astimezone(datetime.timezone.utc).replace(tzinfo=None)
            out.time_s = (t - _EPOCH).total_seconds()
            out.subsec = "." in str(when)
            out.datetime_original = t.strftime("%Y:%m:%d %H:%M:%S")
            out.subsec_original = f"{t.microsecond // 1000:03d}" if out.subsec else None
            out.offset_original = "+00:00"  # FITS DATE-OBS is UTC
    except (ValueError, TypeError, KeyError) as e:
        out.error = f"{Path(path).name}: damaged FITS header ({e})"
        out.time_s, out.subsec = None, False
    return out


# --------------------------------------------------------------------------- writing
def fits_binning_temp(header) -> tuple[tuple[int, int] | None, float | None]:
    """XBINNING/YBINNING (a missing one is 1) and CCD-TEMP; a blank or damaged card is not known,
    not an error: the frame is still good."""
    binning = temp = None
    try:
        if "XBINNING" in header or "YBINNING" in header:
            b = (int(header.get("XBINNING", 1)), int(header.get("YBINNING", 1)))
            binning = b if min(b) >= 1 else None
    except (TypeError, ValueError):
        pass
    try:
        t = float(header["CCD-TEMP"]) if "CCD-TEMP" in header else None
        temp = t if t is not None and math.isfinite(t) else None
    except (TypeError, ValueError):
        pass
    return binning, temp


def _s15f16(v: float) -> bytes:
    return struct.pack(">i", int(round(v * 65536)))


def _xyz(x: float, y: float, z: float) -> bytes:
    return b"XYZ \0\0\0\0" + _s15f16(x) + _s15f16(y) + _s15f16(z)


_D50 = (0.9642, 1.0, 0.8249)
# sRGB / Rec.709 primaries adapted to D50 (Bradford), as in every ICC sRGB profile.
_SRGB_D50 = ((0.4360747, 0.2225045, 0.0139322), (0.3850649, 0.7168786, 0.0971045),
             (0.1430804, 0.0606169, 0.7141733))


def linear_icc(mono: bool = False, when: datetime.datetime | None = None) -> bytes:
    """An ICC v2 display profile that declares linear light: sRGB/Rec.709 primaries (or grey)
    with a tone curve of gamma 1.0, so a reader maps our values to the screen correctly."""
    desc_text = "Linear Grey (gamma 1.0)" if mono else "Linear sRGB (Rec.709 primaries, gamma 1.0)"
    curve = b"curv\0\0\0\0" + struct.pack(">IH", 1, 0x0100) + b"\0\0"  # one entry: gamma 1.0 (u8Fixed8)
    return _display_icc(desc_text, curve, mono, when)


def srgb_icc(mono: bool = False, when: datetime.datetime | None = None) -> bytes:
    """An ICC v2 sRGB display profile (sRGB primaries, or grey, and the sRGB tone curve as a
    1024-entry table), for the 8-bit preview: its pixels are sRGB-encoded."""
    n = 1024
    table = [round(_srgb_decode(i / (n - 1)) * 65535) for i in range(n)]
    curve = b"curv\0\0\0\0" + struct.pack(f">I{n}H", n, *table)
    return _display_icc("sRGB grey (sRGB tone curve)" if mono else "sRGB IEC61966-2.1 (sssi-capture)", curve, mono,
                        when)


def _display_icc(desc_text: str, curve: bytes, mono: bool, when: datetime.datetime | None) -> bytes:
    a = desc_text.encode("ascii") + b"\0"
    desc = b"desc\0\0\0\0" + struct.pack(">I", len(a)) + a + struct.pack(">II", 0, 0) + struct.pack(">HB", 0, 0) + b"\0" * 67
    cprt = b"text\0\0\0\0" + b"No copyright, use freely (sssi-capture)\0"
    tags: list[tuple[bytes, bytes]] = [(b"desc", desc), (b"cprt", cprt), (b"wtpt", _xyz(*_D50))]
    if mono:
        tags.append((b"kTRC", curve))
    else:
        tags += [(b"rXYZ", _xyz(*_SRGB_D50[0])), (b"gXYZ", _xyz(*_SRGB_D50[1])), (b"bXYZ", _xyz(*_SRGB_D50[2])),
                 (b"rTRC", curve), (b"gTRC", curve), (b"bTRC", curve)]
    table_len = 4 + 12 * len(tags)
    offset = 128 + table_len
    entries, body, seen = [], b"", {}
    for sig, data in tags:
        if data in seen:  # the three TRCs share one curve
            entries.append((sig, *seen[data]))
            continue
        pad = (-len(data)) % 4
        seen[data] = (offset + len(body), len(data))
        entries.append((sig, offset + len(body), len(data)))
        body += data + b"\0" * pad
    table = struct.pack(">I", len(tags)) + b"".join(struct.pack(">4sII", s, o, n) for s, o, n in entries)
    size = 128 + len(table) + len(body)
    t = when or datetime.datetime(2026, 1, 1)
    header = (struct.pack(">I", size) + b"\0\0\0\0" + struct.pack(">I", 0x02100000) + b"mntr"
              + (b"GRAY" if mono else b"RGB ") + b"XYZ " + struct.pack(">6H", t.year, t.month, t.day, t.hour,
                                                                         t.minute, t.second)
              + b"acsp" + b"\0" * 4 + b"\0" * 4 + b"\0" * 4 + b"\0" * 4 + b"\0" * 8 + struct.pack(">I", 0)
              + _s15f16(_D50[0]) + _s15f16(_D50[1]) + _s15f16(_D50[2]) + b"\0" * 4 + b"\0" * 16 + b"\0" * 28)
    assert len(header) == 128
    return header + table + body


def _ratio(v: float, max_den: int = 1_000_000) -> str:
    f = Fraction(float(v)).limit_denominator(max_den)
    return f"{f.numerator}/{f.denominator}"


def exif_fields(camera: dict[str, Any], exposure_s: float | None, start: datetime.datetime | None,
                software: str) -> dict[str, str]:
    """Our result's EXIF, in exiv2 keys: the first frame's camera, lens and settings, the
    integrated exposure, and the first frame's start (its own EXIF time when it has one)."""
    out: dict[str, str] = {"Exif.Image.Software": software}
    for key, name in (("Exif.Image.Make", "make"), ("Exif.Image.Model", "model"), ("Exif.Photo.LensModel", "lens_model")):
        if camera.get(name):
            out[key] = str(camera[name])
    if camera.get("iso"):
        out["Exif.Photo.ISOSpeedRatings"] = str(int(camera["iso"]))
    if camera.get("f_number"):
        out["Exif.Photo.FNumber"] = _ratio(camera["f_number"], 1000)
    if camera.get("focal_length_mm"):
        out["Exif.Photo.FocalLength"] = _ratio(camera["focal_length_mm"], 1000)
    if camera.get("orientation"):
        out["Exif.Image.Orientation"] = str(int(camera["orientation"]))
    if exposure_s:
        out["Exif.Photo.ExposureTime"] = _ratio(exposure_s)
    if camera.get("datetime_original"):
        out["Exif.Photo.DateTimeOriginal"] = camera["datetime_original"]
        if camera.get("subsec_original"):
            out["Exif.Photo.SubSecTimeOriginal"] = camera["subsec_original"]
        if camera.get("offset_original"):
            out["Exif.Photo.OffsetTimeOriginal"] = camera["offset_original"]
    elif start is not None:
        local = start.astimezone()
        out["Exif.Photo.DateTimeOriginal"] = local.strftime("%Y:%m:%d %H:%M:%S")
        out["Exif.Photo.SubSecTimeOriginal"] = f"{local.microsecond // 1000:03d}"
        off = local.utcoffset() or datetime.timedelta(0)
        mins = int(off.total_seconds() // 60)
        out["Exif.Photo.OffsetTimeOriginal"] = f"{'+' if mins >= 0 else '-'}{abs(mins) // 60:02d}:{abs(mins) % 60:02d}"
    return out


def xmp_packet(xmp: dict[str, str]) -> bytes:
    """These XMP fields (exiv2 keys) as the XMP packet exiv2 would write into a file (UTF-8)."""
    exiv2 = _lib()
    xd = exiv2.XmpData()
    for k, v in xmp.items():
        xd[k] = v
    rc, packet = exiv2.XmpParser.encode(xd)
    if rc != 0:
        raise RuntimeError(f"exiv2 could not encode the XMP packet (XmpParser.encode returned {rc})")
    return packet.encode()


def embed_to(data, exif: dict[str, str], xmp: dict[str, str] | None, out, icc: bytes | None = None) -> None:
    """``data`` (a TIFF or JPEG in a writable buffer) with these EXIF and XMP fields (exiv2 keys)
    and, if given, this ICC profile, written by exiv2, into the binary file ``out``."""
    exiv2 = _lib()
    img = exiv2.ImageFactory.open(data)
    img.readMetadata()
    if icc is not None:
        img.setIccProfile(exiv2.DataBuf(icc), True)
    ed = img.exifData()
    for k, v in exif.items():
        ed[k] = v
    if xmp:
        xd = img.xmpData()
        for k, v in xmp.items():
            xd[k] = v
    img.writeMetadata()
    io = img.io()
    view = io.mmap()
    try:
        out.write(view)
    finally:
        io.munmap()
        del view, io, img


def embed(data: bytes, exif: dict[str, str], xmp: dict[str, str] | None = None, icc: bytes | None = None) -> bytes:
    """``data`` (a TIFF or JPEG) with these EXIF and XMP fields (and ICC profile) written by exiv2."""
    import io

    buf = io.BytesIO()
    embed_to(bytearray(data), exif, xmp, buf, icc)
    return buf.getvalue()
