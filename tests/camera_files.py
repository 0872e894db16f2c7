"""Camera files for tests, made the way cameras make them: simulated frames encoded as JPEG
with EXIF written by libexiv2 (python-exiv2, not our writer), DNGs with EXIF through pidng,
and FITS frames with INDI-style headers written by astropy."""
from __future__ import annotations

import datetime

import cv2
import numpy as np

import vcam


def exif_jpeg(rgb: np.ndarray, fields: dict[str, str], quality: int = 95, icc: bytes | None = None) -> bytes:
    """A JPEG of ``rgb`` (sRGB uint8) with these EXIF fields (exiv2 keys -> text), and ``icc`` as
    its embedded ICC profile, by libexiv2."""
    import exiv2

    data = vcam.jpeg_bytes(rgb, quality)
    img = exiv2.ImageFactory.open(data)
    img.readMetadata()
    ed = img.exifData()
    for k, v in fields.items():
        ed[k] = v
    if icc is not None:
        img.setIccProfile(exiv2.DataBuf(icc))
    img.writeMetadata()
    io = img.io()
    try:
        return bytes(io.mmap())
    finally:
        io.munmap()


def camera_fields(t: datetime.datetime, exposure: str = "1/100", model: str = "D750", subsec: bool = True,
                  offset: str | None = "+01:00") -> dict[str, str]:
    """What a Nikon writes for one frame of a burst taken at ``t`` (camera clock)."""
    f = {"Exif.Image.Make": "NIKON CORPORATION", "Exif.Image.Model": model,
         "Exif.Photo.LensModel": "24-70mm f/2.8", "Exif.Photo.ISOSpeedRatings": "400",
         "Exif.Photo.FNumber": "56/10", "Exif.Photo.FocalLength": "500/10", "Exif.Photo.ExposureTime": exposure,
         "Exif.Photo.DateTimeOriginal": t.strftime("%Y:%m:%d %H:%M:%S")}
    if subsec:
        f["Exif.Photo.SubSecTimeOriginal"] = f"{t.microsecond // 1000:03d}"
    if offset:
        f["Exif.Photo.OffsetTimeOriginal"] = offset
    return f


def dng_with_exif(bayer: np.ndarray, t: datetime.datetime, exposure_s: float) -> bytes:
    """tests/dng.py's DNG plus the capture time and exposure, as pidng writes them (IFD0, TIFF/EP)."""
    from pidng.core import RAW2DNG, Tag

    import dng

    tags = dng.dng_tags(bayer)
    tags.set(Tag.DateTimeOriginal, t.strftime("%Y:%m:%d %H:%M:%S"))
    tags.set(Tag.SubsecTimeOriginal, f"{t.microsecond // 1000:03d}")
    tags.set(Tag.ExposureTime, [[1, int(round(1 / exposure_s))]])
    r = RAW2DNG()
    r.options(tags, path="", compress=False)
    return bytes(r.convert(bayer))


def indi_fits(path, data: np.ndarray, t: datetime.datetime, exptime_s: float, bayer: str | None = None,
              xoff: int = 0, yoff: int = 0, instrument: str = "ZWO CCD ASI294MC Pro",
              binning: int | None = None, ccd_temp_c: float | None = None, imagetyp: str | None = None,
              extra: dict | None = None) -> None:
    """A FITS frame as INDI/Ekos writes it: uint16 stored as BITPIX 16 with BZERO 32768 (astropy
    does that for unsigned data), EXPTIME, DATE-OBS in UTC, INSTRUME, BAYERPAT/XBAYROFF/YBAYROFF,
    and where given XBINNING/YBINNING, CCD-TEMP, IMAGETYP and any ``extra`` cards (FILTER, OBJECT...)."""
    from astropy.io import fits

    hdu = fits.PrimaryHDU(data)
    h = hdu.header
    h["EXPTIME"] = (exptime_s, "Total Exposure Time (s)")
    h["DATE-OBS"] = (t.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3], "UTC start date of observation")
    h["INSTRUME"] = instrument
    h["TELESCOP"] = "Telescope Simulator"
    h["ROWORDER"] = "TOP-DOWN"
    if bayer:
        h["BAYERPAT"] = bayer
        h["XBAYROFF"] = xoff
        h["YBAYROFF"] = yoff
    if binning is not None:
        h["XBINNING"], h["YBINNING"] = binning, binning
    if ccd_temp_c is not None:
        h["CCD-TEMP"] = (ccd_temp_c, "CCD Temperature (Celsius)")
    if imagetyp is not None:
        h["IMAGETYP"] = (imagetyp, "Frame type")
    for k, v in (extra or {}).items():
        h[k] = v
    hdu.writeto(str(path), overwrite=True)


def srgb_u8(frame) -> np.ndarray:
    px = frame.pixels
    return px if px.dtype == np.uint8 else cv2.convertScaleAbs(px, alpha=255.0 / 65535)
