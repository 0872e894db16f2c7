"""The result TIFF written in one pass by libtiff (issue 11): pixels, ICC profile, XMP and an Exif
IFD read back by tifffile and exiftool; libtiff's errors as exceptions naming the file; and the
tifffile + exiv2 path where libtiff cannot be loaded."""
import datetime
import errno
import json
import logging
import os

import numpy as np
import pytest
import tifffile

from sssi_capture import metadata, output, tiffwrite

from test_files import exiftool

CAMERA = {"make": "NIKON CORPORATION", "model": "D750", "lens_model": "24-70mm f/2.8", "iso": 400, "f_number": 5.6,
          "focal_length_mm": 50.0, "orientation": 6, "datetime_original": "2026:12:12 21:30:05",
          "subsec_original": "120", "offset_original": "+01:00"}
SIDECAR = {"frames_accepted": 8, "integrated_exposure_s": 0.08, "frames": [], "partial": False}


def needs_libtiff():
    why = tiffwrite.unavailable()
    if why:
        from conftest import require_or_skip

        require_or_skip(f"{why}; ./run-tests installs it")


def image(shape, seed=3):
    # Values past 1 and below 0 too: the float32 TIFF keeps them, the uint16 one clips them.
    return (np.random.default_rng(seed).random(shape, dtype=np.float32) * 1.4 - 0.2).astype(np.float32)


def written_pixels(img, bits):
    return img if bits == 32 else np.round(np.clip(img, 0, 1) * 65535).astype(np.uint16)


@pytest.mark.parametrize("bits", [32, 16])
@pytest.mark.parametrize("shape", [(37, 53, 3), (41, 29)], ids=["rgb", "mono"])
def test_libtiff_writes_the_pixels_icc_xmp_and_exif_that_other_tools_read(tmp_path, monkeypatch, bits, shape):
    needs_libtiff()
    monkeypatch.setattr(tiffwrite, "STRIP_BYTES", 500)  # several strips and a short last one
    img = image(shape)
    paths = output.write_result(tmp_path / "r", img, SIDECAR, bits=bits, camera=CAMERA)
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["tiff_writer"] == "libtiff" and side["format"] == "tiff"
    mono = len(shape) == 2
    with tifffile.TiffFile(paths["tiff"]) as tf:
        assert len(tf.pages) == 1 and not tf.is_bigtiff
        page = tf.pages[0]
        assert len(page.dataoffsets) > 2 and page.rowsperstrip < shape[0]
        got = page.asarray()
        assert got.dtype == (np.float32 if bits == 32 else np.uint16) and got.shape == shape
        assert got.tobytes() == written_pixels(img, bits).tobytes()  # bit-identical
        assert page.tags["InterColorProfile"].value == metadata.linear_icc(mono=mono)
        xmp = {"Xmp.dc.description": output._summary_text(SIDECAR),
               "Xmp.xmp.CreatorTool": page.tags["Software"].value}
        assert page.tags["XMP"].value == metadata.xmp_packet(xmp)
        assert json.loads(page.tags["ImageDescription"].value)["frames"] == 8
        assert page.tags["Software"].value.startswith("sssi-capture ")
        assert page.tags["Make"].value == "NIKON CORPORATION" and page.tags["Orientation"].value == 6
        ex = page.tags["ExifTag"].value  # the Exif IFD, parsed by tifffile
        assert ex["ISOSpeedRatings"] == 400 and ex["LensModel"] == "24-70mm f/2.8"
        assert ex["DateTimeOriginal"] == "2026:12:12 21:30:05" and ex["OffsetTimeOriginal"] == "+01:00"
    tags = exiftool(paths["tiff"], "-n")
    assert tags["IFD0:Make"] == "NIKON CORPORATION" and tags["IFD0:Model"] == "D750" and tags["IFD0:Orientation"] == 6
    assert tags["IFD0:SamplesPerPixel"] == (1 if mono else 3)
    assert tags["IFD0:BitsPerSample"] == (bits if mono else f"{bits} {bits} {bits}")
    assert tags["ExifIFD:LensModel"] == "24-70mm f/2.8" and tags["ExifIFD:ISO"] == 400
    assert tags["ExifIFD:FNumber"] == pytest.approx(5.6) and tags["ExifIFD:FocalLength"] == pytest.approx(50)
    assert tags["ExifIFD:ExposureTime"] == pytest.approx(0.08)  # the integrated exposure
    assert str(tags["ExifIFD:SubSecTimeOriginal"]) == "120" and tags["ExifIFD:OffsetTimeOriginal"] == "+01:00"
    assert "8 frames stacked" in tags["XMP-dc:Description"] and tags["XMP-xmp:CreatorTool"].startswith("sssi-capture")
    shown = exiftool(paths["tiff"])
    assert shown["ICC_Profile:ProfileDescription"].startswith("Linear Grey" if mono else "Linear sRGB")
    assert "Warning" not in shown, shown.get("Warning")


def test_the_same_tags_as_the_tifffile_exiv2_path(tmp_path, monkeypatch):
    """Both writers give the same tags and values (libtiff adds DateTime, the time of writing)."""
    needs_libtiff()
    img = image((20, 30, 3))
    output.write_result(tmp_path / "lt", img, SIDECAR, camera=CAMERA, preview=False)
    monkeypatch.setattr(tiffwrite, "_STATE", [(None, "libtiff made unavailable by the test")])
    output.write_result(tmp_path / "ex", img, SIDECAR, camera=CAMERA, preview=False)
    lt, ex = (exiftool(tmp_path / f"{n}.tiff", "-n") for n in ("lt", "ex"))
    skip = {"SourceFile", "System:FileName", "System:FileModifyDate", "System:FileAccessDate",
            "System:FileInodeChangeDate", "System:FileSize", "IFD0:StripOffsets"}
    assert lt.pop("IFD0:ModifyDate") and "IFD0:ModifyDate" not in ex
    lt, ex = ({k: v for k, v in d.items() if k not in skip} for d in (lt, ex))
    assert lt == pytest.approx(ex)  # ExposureTime, FNumber: libtiff's float32 rationals, within 1e-6
    assert tifffile.imread(tmp_path / "lt.tiff").tobytes() == tifffile.imread(tmp_path / "ex.tiff").tobytes()


@pytest.mark.parametrize("how", ["not found", "cannot load"])
def test_without_libtiff_tifffile_and_exiv2_write_it_and_the_sidecar_says_so(tmp_path, monkeypatch, caplog, how):
    monkeypatch.setattr(tiffwrite, "_STATE", [])  # the loader runs again, and fails
    monkeypatch.setattr(output, "_SAID_FALLBACK", [])
    if how == "not found":
        monkeypatch.setattr(tiffwrite.ctypes.util, "find_library", lambda name: None)
    else:
        def broken(*a, **k):
            raise OSError("libtiff.so.6: cannot open shared object file")
        monkeypatch.setattr(tiffwrite.ctypes.util, "find_library", lambda name: "libtiff.so.6")
        monkeypatch.setattr(tiffwrite.ctypes, "CDLL", broken)

    def must_not_run(*a, **k):
        raise AssertionError("the libtiff writer ran without libtiff")

    monkeypatch.setattr(tiffwrite, "write", must_not_run)
    img = image((24, 32, 3))
    with caplog.at_level(logging.WARNING, logger="sssi.output"):
        paths = output.write_result(tmp_path / "r", img, SIDECAR, camera=CAMERA)
    assert tiffwrite.unavailable() and "apt-get install libtiff6" in tiffwrite.unavailable()
    assert json.loads((tmp_path / "r.json").read_text())["tiff_writer"] == "tifffile+exiv2"
    assert "rewrites the whole file" in caplog.text and "libtiff" in caplog.text
    assert tifffile.imread(paths["tiff"]).tobytes() == img.tobytes()
    tags = exiftool(paths["tiff"], "-n")
    assert tags["ExifIFD:ISO"] == 400 and tags["IFD0:Model"] == "D750"
    assert "8 frames stacked" in tags["XMP-dc:Description"]


def test_a_value_libtiff_cannot_take_is_an_error_naming_the_file_and_leaves_nothing(tmp_path):
    needs_libtiff()
    p = tmp_path / "r.tiff"
    output.write_tiff(p, np.ones((4, 4), np.float32))
    old = p.read_bytes()
    for bad, said in (({"Exif.Photo.NoSuchTag": "1"}, "NoSuchTag"), ({"Exif.Photo.ISOSpeedRatings": "70000"}, "70000"),
                      ({"Exif.Photo.FNumber": "28/0"}, "FNumber"), ({"Exif.Image.Make": "a\0b"}, "NUL"),
                      ({"Exif.Image.Orientation": "-1"}, "Orientation"),
                      ({"Iptc.Application2.Caption": "x"}, "Exif.Photo")):
        with pytest.raises(tiffwrite.TiffValueError) as e:
            output.write_tiff(p, np.zeros((4, 4), np.float32), exif=bad)
        assert str(p) in str(e.value) and said in str(e.value), str(e.value)
        assert p.read_bytes() == old and [q.name for q in tmp_path.iterdir()] == ["r.tiff"]
    with pytest.raises(tiffwrite.TiffValueError, match="float32 or uint16"):
        output.write_tiff(p, np.zeros((4, 4, 4), np.float32))
    assert [q.name for q in tmp_path.iterdir()] == ["r.tiff"]


def test_libtiffs_own_errors_are_an_exception_not_stderr(tmp_path, capfd):
    needs_libtiff()
    lib, _ = tiffwrite._load()
    t = tiffwrite._Tiff(lib, tmp_path / "x.tiff", "wl", "the result x.tiff")
    try:
        with pytest.raises(tiffwrite.TiffWriteError) as e:  # no image size set yet: libtiff refuses the strip
            t.call("writing strip 0", lib.TIFFWriteRawStrip, t.tif, 0, None, 0, ok=lambda r: r >= 0)
    finally:
        t.close()
    said = str(e.value)  # ours, then libtiff's own words, formatted (4.5: Must set "ImageWidth" before writing data)
    assert said.startswith("libtiff could not write the result x.tiff: writing strip 0 failed (TIFFWriteRawStrip: ")
    assert '"ImageWidth"' in said and "%" not in said
    assert e.value.errno is None  # not a disk error
    assert capfd.readouterr().err == ""


def test_a_full_disk_is_enospc(tmp_path):
    """libtiff's failed write(2) keeps its errno, so the exposure reports disk_full."""
    needs_libtiff()
    with pytest.raises(OSError) as e:
        tiffwrite.write(tiffwrite.Path("/dev/full"), np.zeros((64, 64, 3), np.float32), label="r.tiff")
    assert e.value.errno == errno.ENOSPC and "r.tiff" in str(e.value) and "Error writing TIFF header" in str(e.value)
    assert os.strerror(errno.ENOSPC) in str(e.value)  # what the user reads: the disk is full


def test_past_4_gb_it_is_bigtiff(tmp_path, monkeypatch):
    needs_libtiff()
    monkeypatch.setattr(tiffwrite, "_CLASSIC_LIMIT", 1000)  # a small image stands in for a > 4 GB one
    img = image((30, 20, 3))
    start = datetime.datetime(2026, 12, 12, 20, 0, 1, 250000, tzinfo=datetime.timezone.utc)
    paths = output.write_result(tmp_path / "r", img, SIDECAR, camera={"model": "X"}, start=start, preview=False)
    with tifffile.TiffFile(paths["tiff"]) as tf:
        assert tf.is_bigtiff and len(tf.pages) == 1
        assert tf.pages[0].asarray().tobytes() == img.tobytes()
        assert tf.pages[0].tags["ExifTag"].value["SubsecTimeOriginal"] == "250"
    tags = exiftool(paths["tiff"], "-n")  # exiftool 12.57 names a BigTIFF's Exif IFD "ExifOffset"
    assert tags["File:FileType"] == "BTF" and tags["ExifOffset:ExposureTime"] == pytest.approx(0.08)
    assert "8 frames stacked" in tags["XMP-dc:Description"]


def test_an_atomic_write_syncs_the_file_and_then_its_folder(tmp_path, monkeypatch):
    """The rename of an atomic write lasts through a power cut only once the folder holding it is
    synced too (after the file's own data)."""
    import stat

    synced = []
    real = os.fsync

    def fsync(fd):
        synced.append("folder" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real(fd)

    monkeypatch.setattr(output.os, "fsync", fsync)
    output.atomic_write_bytes(tmp_path / "r.json", b"{}")
    assert synced == ["file", "folder"] and (tmp_path / "r.json").read_bytes() == b"{}"
