"""Real camera files in and out (issue 11): timing and exposure from the files' own metadata,
capture order, bad input, and results that exiftool, tifffile and astropy read back."""
import datetime
import json
import shutil
import subprocess

import cv2
import numpy as np
import pytest
import tifffile

from sssi_capture.cli import main as cli_main
from sssi_capture.sim.burst import write_burst
from sssi_capture.sim.scene import Scene, SimConfig

import camera_files as cf
from conftest import psnr, require_or_skip

T0 = datetime.datetime(2026, 12, 12, 21, 30, 5, 120000)
INTERVAL_S, EXPOSURE_S, N = 0.05, 0.01, 8


def exiftool(path, *args) -> dict:
    if shutil.which("exiftool") is None:
        require_or_skip("exiftool is missing (apt-get install libimage-exiftool-perl; ./run-tests installs it)")
    out = subprocess.run(["exiftool", "-j", "-a", "-G1", *args, str(path)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)[0]


@pytest.fixture(scope="module")
def burst(tmp_path_factory):
    """A simulated hand-held burst with a moving sprite (frames 50 ms apart, 10 ms each) and its truths."""
    d = tmp_path_factory.mktemp("sim")
    cfg = SimConfig(width=320, height=240, n_frames=N, sprite=True, color=True, seed=21, exposure_s=EXPOSURE_S,
                    interval_s=INTERVAL_S, sprite_speed_px_s=300)
    write_burst(cfg, d)
    return d, Scene(cfg)


def jpeg_folder(burst, dest, names=None, fields=None):
    """The burst as a camera writes it: one JPEG per frame with EXIF, no burst.json."""
    src, _ = burst
    dest.mkdir()
    for k in range(N):
        rgb = cv2.cvtColor(cv2.imread(str(src / f"frame_{k:04d}.png")), cv2.COLOR_BGR2RGB)
        t = T0 + datetime.timedelta(seconds=k * INTERVAL_S)
        f = cf.camera_fields(t) if fields is None else fields(k, t)
        name = names(k) if names else f"DSC_{k:04d}.jpg"
        (dest / name).write_bytes(cf.exif_jpeg(rgb, f))
    return dest


def moving_psnr(img, burst):
    src, _ = burst
    truth = tifffile.imread(src / "truth_tripod.tiff")
    mask = cv2.imread(str(src / "truth_moving.png"), cv2.IMREAD_GRAYSCALE) > 0
    return psnr(img, truth, mask)


def test_jpeg_exif_gives_timing_order_and_a_result_other_tools_read(burst, tmp_path, capsys):
    # File names run backwards against the capture times: the frames must go in capture order.
    d = jpeg_folder(burst, tmp_path / "in", names=lambda k: f"DSC_{N - 1 - k:04d}.jpg")
    out = tmp_path / "r.tiff"
    assert cli_main(["stack", str(d), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "file names disagree with capture times" in err and "timing from metadata, exposure from metadata" in err
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["input"]["timing"]["times"] == "metadata" and side["input"]["timing"]["exposure"] == "metadata"
    assert [f["t_start_s"] for f in side["frames"]] == pytest.approx([k * INTERVAL_S for k in range(N)], abs=1e-6)
    assert all(f["exposure_s"] == pytest.approx(EXPOSURE_S) for f in side["frames"])
    assert side["blur_fill"]["applied"] is True and "(applied)" in err
    assert side["partial"] is False  # a whole folder stacked is complete
    # The fill ran on the real gaps: the moving region is closer to the tripod truth than the plain sum.
    filled = moving_psnr(tifffile.imread(out), burst)
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "plain.tiff"), "--blur-fill", "off"]) == 0
    plain = moving_psnr(tifffile.imread(tmp_path / "plain.tiff"), burst)
    assert filled > plain + 1.0, (filled, plain)

    # What darktable, GIMP and exiftool see: a linear ICC profile, the camera, the total exposure.
    from sssi_capture.metadata import linear_icc

    with tifffile.TiffFile(out) as tf:
        page = tf.pages[0]
        assert page.tags["InterColorProfile"].value == linear_icc()
        assert json.loads(page.tags["ImageDescription"].value)["frames"] == N
        assert page.dtype == np.float32
    tags = exiftool(out, "-n")
    assert tags["IFD0:Make"] == "NIKON CORPORATION" and tags["IFD0:Model"] == "D750"
    assert tags["ExifIFD:LensModel"] == "24-70mm f/2.8" and tags["ExifIFD:ISO"] == 400
    assert tags["ExifIFD:FNumber"] == pytest.approx(5.6) and tags["ExifIFD:FocalLength"] == pytest.approx(50)
    assert tags["ExifIFD:ExposureTime"] == pytest.approx(N * EXPOSURE_S)  # the integrated exposure
    assert tags["ExifIFD:DateTimeOriginal"] == "2026:12:12 21:30:05"
    assert str(tags["ExifIFD:SubSecTimeOriginal"]) == "120" and tags["ExifIFD:OffsetTimeOriginal"] == "+01:00"
    assert tags["IFD0:Software"].startswith("sssi-capture")
    assert f"{N} frames stacked" in tags["XMP-dc:Description"]
    icc = exiftool(out)
    assert icc["ICC_Profile:ProfileDescription"].startswith("Linear sRGB")
    assert icc["ICC-header:ColorSpaceData"].strip() == "RGB" and icc["ICC-header:ProfileClass"].startswith("Display")
    assert icc["ICC_Profile:RedMatrixColumn"].startswith("0.436")
    assert "Warning" not in icc, icc.get("Warning")


def test_the_icc_profile_says_gamma_one(tmp_path):
    """Every tone curve of the profile is gamma 1.0 (u8Fixed8 0x0100), so readers take the values as linear."""
    import struct

    from sssi_capture.metadata import linear_icc

    for mono in (False, True):
        icc = linear_icc(mono)
        assert struct.unpack(">I", icc[:4])[0] == len(icc) and icc[36:40] == b"acsp"
        n = struct.unpack(">I", icc[128:132])[0]
        tags = {icc[132 + 12 * i:136 + 12 * i]: struct.unpack(">II", icc[136 + 12 * i:144 + 12 * i]) for i in range(n)}
        trcs = [b"kTRC"] if mono else [b"rTRC", b"gTRC", b"bTRC"]
        for sig in trcs:
            off, size = tags[sig]
            assert icc[off:off + 4] == b"curv" and struct.unpack(">IH", icc[off + 8:off + 14]) == (1, 0x0100)
    p = tmp_path / "m.tiff"
    from sssi_capture.output import write_tiff

    write_tiff(p, np.full((8, 8), 0.5, np.float32))
    assert exiftool(p)["ICC_Profile:ProfileDescription"].startswith("Linear Grey")


def test_whole_second_times_are_said_and_the_rate_given_is_used(burst, tmp_path, capsys):
    d = jpeg_folder(burst, tmp_path / "in", fields=lambda k, t: cf.camera_fields(t, subsec=False))
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.tiff"), "--fps", "20"]) == 0
    err = capsys.readouterr().err
    assert "whole seconds only" in err and "--fps 20" in err
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["input"]["timing"]["times"] == "flags" and side["input"]["timing"]["exposure"] == "metadata"
    assert [f["t_start_s"] for f in side["frames"]] == pytest.approx([k * 0.05 for k in range(N)])
    assert side["input"]["warnings"] and "whole seconds" in side["input"]["warnings"][0]


def test_flags_beat_the_files(burst, tmp_path):
    d = jpeg_folder(burst, tmp_path / "in")
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.tiff"), "--exposure-s", "0.02", "--no-blur"]) == 0
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["input"]["timing"]["exposure"] == "flags" and side["input"]["timing"]["times"] == "metadata"
    assert all(f["exposure_s"] == pytest.approx(0.02) for f in side["frames"])
    assert side["integrated_exposure_s"] == pytest.approx(N * 0.02)


def test_no_timing_at_all_says_why_the_fill_did_not_run(burst, tmp_path, capsys):
    src, _ = burst
    d = tmp_path / "in"
    d.mkdir()
    for k in range(N):  # plain PNGs, no burst.json, no EXIF
        shutil.copy(src / f"frame_{k:04d}.png", d / f"f{k}.png")
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.tiff")]) == 0
    err = capsys.readouterr().err
    assert "blur fill auto (not applied: timing unknown" in err and "give --fps and --exposure-s" in err
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["blur_fill"]["applied"] is False and side["blur_fill"]["why"].startswith("timing unknown")
    assert side["input"]["timing"]["times"] == "default" and side["partial"] is False
    # Known rate, no exposure: the frames have no gaps, and the line says what to give.
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r2.tiff"), "--fps", "20"]) == 0
    err = capsys.readouterr().err
    assert "not applied: frames have no gaps (exposure = frame period" in err and "give --exposure-s" in err


def test_a_capped_folder_is_complete_and_a_damaged_file_is_named(burst, tmp_path, capsys):
    def fields(k, t):
        f = cf.camera_fields(t)
        if k == 3:
            f["Exif.Photo.DateTimeOriginal"] = "2026:13:45 99:00:00"  # no such time: damaged
        return f

    d = jpeg_folder(burst, tmp_path / "in", fields=fields)
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.tiff"), "--max-frames", "5", "--no-blur"]) == 0
    err = capsys.readouterr().err
    assert "DSC_0003.jpg: damaged EXIF" in err and "falls back" in err
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["input"]["timing"]["times"] == "default"  # one clock cannot be mixed with a guess
    assert side["frames_seen"] == 5 and side["partial"] is False


def test_a_damaged_file_costs_its_frame_not_the_folders_exif_timing(burst, tmp_path, capsys):
    """One camera JPEG emptied (a card error): that frame is rejected, and the others keep their
    EXIF times and exposures (one clock, the damaged frame's place between its neighbours)."""
    d = jpeg_folder(burst, tmp_path / "in")
    (d / "DSC_0003.jpg").write_bytes(b"")
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.tiff"), "--no-blur"]) == 0
    err = capsys.readouterr().err
    assert "DSC_0003.jpg" in err and "rejected: corrupt" in err
    side = json.loads((tmp_path / "r.json").read_text())
    timing = side["input"]["timing"]
    assert timing["times"] == "metadata" and timing["exposure"] == "metadata", timing
    assert timing["fps"] == pytest.approx(1 / INTERVAL_S, rel=1e-3)
    assert side["frames_accepted"] == N - 1 and side["partial"] is False
    assert [f["reason"] for f in side["frames"] if not f["accepted"]] == ["corrupt"]


def test_an_intact_image_of_an_unsupported_kind_is_an_error_not_a_damaged_frame(tmp_path, capsys):
    import tifffile as tf

    d = tmp_path / "in"
    d.mkdir()
    for i in range(3):
        tf.imwrite(d / f"f{i}.tiff", np.full((64, 64), 0.5, np.float64))
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(d), "-o", str(tmp_path / "r.tiff")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "cannot read f0.tiff" in err and "float64 unsupported" in err and "corrupt" not in err


def test_mixed_cameras_are_one_clear_error_naming_the_odd_file(burst, tmp_path, capsys):
    d = jpeg_folder(burst, tmp_path / "in", fields=lambda k, t: cf.camera_fields(t, model="Z 6" if k == 5 else "D750"))
    out_dir = tmp_path / "o"
    out_dir.mkdir()
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(d), "-o", str(out_dir / "r.tiff")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "DSC_0005.jpg was taken with NIKON CORPORATION Z 6 but DSC_0000.jpg with NIKON CORPORATION D750" in err
    assert list(out_dir.iterdir()) == []


def test_a_failed_stack_leaves_nothing_and_the_rerun_is_not_refused(tmp_path, capsys):
    d = tmp_path / "in"
    d.mkdir()
    for k in range(3):
        cv2.imwrite(str(d / f"f{k}.png"), np.zeros((60, 80), np.uint8))  # blank: every frame is rejected
    out_dir = tmp_path / "o"
    out_dir.mkdir()
    for _ in range(2):
        with pytest.raises(SystemExit) as e:
            cli_main(["stack", str(d), "-o", str(out_dir / "r.tiff")])
        assert e.value.code == 1
        err = capsys.readouterr().err
        assert "no frame was accepted" in err and "exists" not in err
        assert list(out_dir.iterdir()) == []


def test_dng_exif_timing_and_full_raw_decode(tmp_path):
    pytest.importorskip("pidng")
    from dng import mosaic_rggb

    from sssi_capture.color import frame_to_linear

    sc = Scene(SimConfig(width=320, height=240, n_frames=4, color=True, shake_px=3, seed=8))
    d = tmp_path / "raw"
    d.mkdir()
    for k in range(4):
        t = T0 + datetime.timedelta(seconds=k * 0.25)
        (d / f"IMG_{k:04d}.dng").write_bytes(cf.dng_with_exif(mosaic_rggb(frame_to_linear(sc.frame(k))), t, 1 / 50))
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "h.tiff"), "--no-blur"]) == 0
    side = json.loads((tmp_path / "h.json").read_text())
    assert side["input"]["timing"] == {"times": "metadata", "exposure": "metadata", "fps": pytest.approx(4.0)}
    assert [f["t_start_s"] for f in side["frames"]] == pytest.approx([0, 0.25, 0.5, 0.75], abs=1e-6)
    assert side["input"]["raw"] == "half" and tifffile.imread(tmp_path / "h.tiff").shape == (120, 160, 3)
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "f.tiff"), "--no-blur", "--raw", "full"]) == 0
    assert json.loads((tmp_path / "f.json").read_text())["input"]["raw"] == "full"
    full = tifffile.imread(tmp_path / "f.tiff")
    assert full.shape == (240, 320, 3)
    assert abs(float(full.mean()) - float(frame_to_linear(sc.frame(0)).mean())) < 0.03  # linear, full size


def _fits_burst(tmp_path, bayer: bool, declared="RGGB", xoff=0):
    from dng import mosaic_rggb

    from sssi_capture.color import frame_to_linear

    sc = Scene(SimConfig(width=320, height=240, n_frames=5, color=bayer, shake_px=3, seed=5))
    d = tmp_path / ("bayer" if bayer else "mono")
    d.mkdir()
    lin = []
    for k in range(5):
        x = frame_to_linear(sc.frame(k))
        x[:20, :40] = 1.0  # a bright corner at row 0: where it ends up tells the orientation
        lin.append(x)
        data = ((mosaic_rggb(x).astype(np.float64) - 256) / (4095 - 256) * 65535).clip(0, 65535).astype(np.uint16) \
            if bayer else np.round(x.clip(0, 1) * 65535).astype(np.uint16)
        cf.indi_fits(d / f"Light_{k:03d}.fits", data, T0 + datetime.timedelta(seconds=k * 2.5), 2.0,
                     bayer=declared if bayer else None, xoff=xoff)
    return d, lin


@pytest.mark.parametrize("bayer", [True, False])
def test_fits_in_and_out(tmp_path, bayer):
    from astropy.io import fits

    d, lin = _fits_burst(tmp_path, bayer)
    with fits.open(d / "Light_000.fits") as h:  # as INDI has it: unsigned data stored with BZERO
        assert h[0].header["BITPIX"] == 16 and h[0].header["BZERO"] == 32768
    out = tmp_path / "r.fits"
    assert cli_main(["stack", str(d), "-o", str(out), "--no-blur"]) == 0
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["input"]["timing"]["times"] == "metadata" and side["input"]["timing"]["exposure"] == "metadata"
    assert [f["t_start_s"] for f in side["frames"]] == pytest.approx([0, 2.5, 5, 7.5, 10], abs=1e-3)
    with fits.open(out) as h:
        hd, data = h[0].header, h[0].data
        assert data.dtype.newbyteorder("=") == np.float32 and hd["BITPIX"] == -32 and data.shape == ((3, 240, 320) if bayer else (240, 320))
        assert hd["EXPTIME"] == pytest.approx(10.0) and hd["LIVETIME"] == pytest.approx(10.0)
        assert hd["DATE-OBS"] == "2026-12-12T21:30:05.120" and hd["STACKCNT"] == 5
        assert hd["INSTRUME"] == "ZWO CCD ASI294MC Pro" and "BAYERPAT" not in hd  # debayered: no mosaic left
        assert hd["ROWORDER"] == "TOP-DOWN"  # the input's, kept with its rows
        table = h["FRAMES"].data
        assert list(table["SEQ"]) == [0, 1, 2, 3, 4] and table["EXPOSURE"] == pytest.approx([2.0] * 5)
        assert all(table["ACCEPTED"])
    img = np.moveaxis(data, 0, -1) if bayer else data
    # The rows keep the input's order: the bright corner is still at the first rows.
    assert img[2:18, 2:38].mean() > 0.9 and img[-20:, :40].mean() < 0.9
    # Linear in, linear out.
    assert abs(float(img[40:-40, 60:-60].mean()) - float(lin[0][40:-40, 60:-60].mean())) < 0.03


def test_the_output_suffix_asked_for_is_the_one_written(burst, tmp_path, capsys):
    from astropy.io import fits

    d = jpeg_folder(burst, tmp_path / "in")
    for out in ("a.fit", "b.fts", "c.tif"):
        assert cli_main(["stack", str(d), "-o", str(tmp_path / out), "--no-blur"]) == 0
        assert capsys.readouterr().out.strip() == str(tmp_path / out)
    assert fits.getheader(tmp_path / "a.fit")["STACKCNT"] == N and tifffile.imread(tmp_path / "c.tif").ndim == 3


def test_fits_bayer_offsets_shift_the_pattern(tmp_path):
    from sssi_capture.decode import read_fits
    from sssi_capture.frames import Layout

    d, lin = _fits_burst(tmp_path, True, declared="GRBG", xoff=1)  # GRBG one column on is RGGB
    dec = read_fits(d / "Light_000.fits")
    assert dec.pixel_format.layout == Layout.BAYER_RGGB and dec.pixels.dtype == np.uint16
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.tiff"), "--no-blur"]) == 0
    img = tifffile.imread(tmp_path / "r.tiff")
    want = lin[0][40:-40, 60:-60].reshape(-1, 3).mean(0)
    got = img[40:-40, 60:-60].reshape(-1, 3).mean(0)
    assert np.abs(got - want).max() < 0.03, (got, want)  # red is red: the offset was applied


def test_unreadable_fits_is_named_and_rejected_the_rest_stacked(tmp_path, capsys):
    """A FITS whose BITPIX cannot be read is named with why, and rejected as corrupt: one bad
    light does not cost the night's other frames."""
    d, _ = _fits_burst(tmp_path, False)
    (d / "Light_002.fits").write_bytes(b"SIMPLE  =                    T" + b" " * 50 + b"BITPIX  = banana" + b" " * 2800)
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.fits")]) == 0
    err = capsys.readouterr().err
    assert "Light_002.fits" in err and "not a readable FITS image" in err and "rejected: corrupt" in err
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["frames_accepted"] == 4
    assert [f["reason"] for f in side["frames"] if not f["accepted"]] == ["corrupt"]


def test_read_meta_of_a_camera_jpeg_and_of_garbage():
    from sssi_capture.metadata import read_meta

    t = T0 + datetime.timedelta(seconds=1.5)
    m = read_meta(cf.exif_jpeg(np.zeros((16, 16, 3), np.uint8), cf.camera_fields(t, exposure="1/250")), "a.jpg")
    assert m.error is None and m.subsec and m.exposure_s == pytest.approx(1 / 250)
    assert m.time_s == pytest.approx((t - datetime.datetime(1970, 1, 1)).total_seconds(), abs=1e-6)
    assert (m.make, m.model, m.iso, m.f_number, m.offset_original) == ("NIKON CORPORATION", "D750", 400, 5.6, "+01:00")
    bad = read_meta(b"garbage", "b.jpg")
    assert bad.error and bad.error.startswith("b.jpg") and bad.time_s is None


def test_the_daemon_writes_fits_when_its_format_says_so(tmp_path):
    from astropy.io import fits

    from daemon_util import running_daemon

    with running_daemon(tmp_path, {"format": "fits"}) as (proc, ready, c):
        res = c.expose(n_frames=3, name="astro", blur_fill="off")
    assert set(res["paths"]) == {"fits", "preview", "sidecar"} and res["paths"]["fits"].endswith("astro.fits")
    with fits.open(res["paths"]["fits"]) as h:
        assert h[0].header["STACKCNT"] == 3 and h[0].header["EXPTIME"] == pytest.approx(
            res["summary"]["integrated_exposure_s"], rel=1e-5)
        assert h[0].header["DATE-OBS"].startswith(str(datetime.datetime.now(datetime.timezone.utc).year))
        assert len(h["FRAMES"].data) == 3
        # the simulated camera says what it is, so that no result passes for a real camera's
        assert h[0].header["INSTRUME"] == "sssi-capture simulated camera"


def test_the_preview_keeps_the_cameras_orientation(burst, tmp_path):
    from sssi_capture.metadata import read_meta

    def fields(k, t):
        return {**cf.camera_fields(t), "Exif.Image.Orientation": "6"}  # held upright: rotate 90 degrees to view

    d = jpeg_folder(burst, tmp_path / "in", fields=fields)
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.tiff"), "--no-blur"]) == 0
    assert read_meta(tmp_path / "r.jpg").orientation == 6 and read_meta(tmp_path / "r.tiff").orientation == 6
    # Pixels stay as the sensor saw them (as in the camera's own files): the tag does the turning.
    assert tifffile.imread(tmp_path / "r.tiff").shape[:2] == (240, 320)
    # A FITS result's preview is upright too (FITS has no orientation of its own to carry it).
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "f.fits"), "--no-blur"]) == 0
    assert read_meta(tmp_path / "f.jpg").orientation == 6


def test_the_preview_carries_the_cameras_exif_and_an_srgb_profile(burst, tmp_path):
    """The JPEG preview is what a photographer shares or browses: it had no EXIF beyond Orientation
    and no ICC profile, so viewers and catalogues showed no camera, exposure or date for it. It
    carries the TIFF's EXIF (camera, lens, ISO, the integrated exposure, the first frame's time with
    its offset) and an sRGB profile (its pixels are sRGB, unlike the TIFF's linear ones)."""
    from sssi_capture.metadata import read_meta

    def fields(k, t):
        return {**cf.camera_fields(t), "Exif.Image.Orientation": "6"}

    d = jpeg_folder(burst, tmp_path / "in", fields=fields)
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.tiff"), "--no-blur"]) == 0
    jpg, tif = read_meta(tmp_path / "r.jpg"), read_meta(tmp_path / "r.tiff")
    for k in ("make", "model", "lens_model", "iso", "f_number", "focal_length_mm", "orientation",
              "datetime_original", "subsec_original", "offset_original", "exposure_s"):
        a, b = getattr(jpg, k), getattr(tif, k)  # libtiff keeps rationals at float precision
        assert a is not None and (a == pytest.approx(b, rel=1e-6) if isinstance(a, float) else a == b), k
    assert jpg.make == "NIKON CORPORATION" and jpg.offset_original == "+01:00"
    assert jpg.exposure_s == pytest.approx(json.loads((tmp_path / "r.json").read_text())["integrated_exposure_s"])
    # sRGB, not the TIFF's linear profile: a colour-managed viewer shows it as it is.
    assert jpg.icc_profile and jpg.icc_not_srgb is None and jpg.icc_linear is False
    assert tif.icc_linear is True
    # A FITS result's preview has them too.
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "f.fits"), "--no-blur"]) == 0
    f = read_meta(tmp_path / "f.jpg")
    assert f.model == "D750" and f.exposure_s == jpg.exposure_s and f.icc_not_srgb is None and f.icc_profile


def test_camera_files_to_fits_are_written_bottom_up_so_they_show_upright(burst, tmp_path):
    """FITS readers (DS9, Siril) put the first row at the bottom: a JPEG burst's FITS result has
    its rows reversed and says ROWORDER = BOTTOM-UP; the pixels are the TIFF's."""
    from astropy.io import fits

    d = jpeg_folder(burst, tmp_path / "in")
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.fits"), "--no-blur"]) == 0
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "t.tiff"), "--no-blur"]) == 0
    with fits.open(tmp_path / "r.fits") as h:
        assert h[0].header["ROWORDER"] == "BOTTOM-UP" and h[0].header["INSTRUME"] == "NIKON CORPORATION D750"
        assert h[0].header["DATE-OBS"] == "2026-12-12T20:30:05.120"  # 21:30:05.120 at +01:00, in UTC
        img = np.moveaxis(h[0].data, 0, -1)
    assert np.abs(img[::-1] - tifffile.imread(tmp_path / "t.tiff")).max() < 1e-6


def test_frames_without_a_capture_time_give_a_result_without_one(burst, tmp_path):
    """A burst of PNGs (no EXIF) was shot some time before it is stacked: the FITS has no DATE-OBS and
    the TIFF no DateTimeOriginal, rather than the time of stacking (which a live camera's result does
    carry: ``test_the_daemon_writes_fits_when_its_format_says_so``)."""
    from astropy.io import fits

    d, _ = burst
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.fits"), "--no-blur", "-q"]) == 0
    with fits.open(tmp_path / "r.fits") as h:
        assert "DATE-OBS" not in h[0].header and h[0].header["STACKCNT"] == N
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "t.tiff"), "--no-blur", "-q"]) == 0
    tags = exiftool(tmp_path / "t.tiff")
    assert "IFD0:Software" in tags and not any(k.endswith("DateTimeOriginal") for k in tags)


def test_float_fits_in_fractions_stay_fractions_with_a_pixel_above_1(tmp_path):
    """Float FITS frames are fractions of full scale (0..1, as Siril writes them) or counts
    (0..65535): one pixel above 1 (a cosmic ray or a saturated core after another program's flat
    division, which does not clip) made the whole frame counts, divided by 65535, and the black
    frame was stacked with the others (its stars still matched): the result a frame's share darker."""
    from astropy.io import fits as afits
    from sssi_capture.decode import read_fits

    rng = np.random.default_rng(2)
    frac = rng.normal(0.01, 0.0008, (120, 160)).astype(np.float32)
    frac[60, 80] = 1.3
    afits.PrimaryHDU(frac).writeto(tmp_path / "frac.fits")
    got = read_fits(tmp_path / "frac.fits").pixels
    assert np.median(got) == pytest.approx(0.01, rel=0.01) and got[60, 80] == pytest.approx(1.3)
    counts = (frac * 65535).astype(np.float32)
    afits.PrimaryHDU(counts).writeto(tmp_path / "counts.fits")
    assert np.median(read_fits(tmp_path / "counts.fits").pixels) == pytest.approx(0.01, rel=0.01)
    # a bias-subtracted dark in counts: around 0 with read noise, hot pixels near full scale
    dark = rng.normal(0.0, 5.0, (120, 160)).astype(np.float32)
    dark[10, 10] = dark[50, 70] = 60000.0
    afits.PrimaryHDU(dark).writeto(tmp_path / "dark.fits")
    got = read_fits(tmp_path / "dark.fits").pixels
    assert got[10, 10] == pytest.approx(60000 / 65535, rel=1e-4) and abs(float(np.median(got))) < 1e-3


def test_fits_result_carries_the_frames_binning_and_mean_ccd_temp_and_never_invents_them(tmp_path):
    """Siril, astropy and ASTAP read XBINNING/YBINNING and CCD-TEMP: the frames said them, so the
    stack says them (the temperature as the stacked frames' mean, its range in the comment); frames
    that say nothing give a result that says nothing."""
    from astropy.io import fits

    sc = Scene(SimConfig(width=320, height=240, n_frames=5, shake_px=3, seed=5))
    from sssi_capture.color import frame_to_linear

    temps = [-10.3, -10.1, -9.9, -9.8, -9.9]
    for told in (True, False):
        d = tmp_path / ("told" if told else "silent")
        d.mkdir()
        for k in range(5):
            data = np.round(frame_to_linear(sc.frame(k)).clip(0, 1) * 65535).astype(np.uint16)
            cf.indi_fits(d / f"Light_{k:03d}.fits", data, T0 + datetime.timedelta(seconds=k * 2.5), 2.0,
                         binning=2 if told else None, ccd_temp_c=temps[k] if told else None)
        out = tmp_path / f"{d.name}.fits"
        assert cli_main(["stack", str(d), "-o", str(out), "--no-blur", "-q"]) == 0
        hd = fits.getheader(out)
        if told:
            assert hd["XBINNING"] == 2 and hd["YBINNING"] == 2
            assert hd["CCD-TEMP"] == pytest.approx(-10.0, abs=1e-6)
            assert "-10.3" in hd.comments["CCD-TEMP"] and "-9.8" in hd.comments["CCD-TEMP"]
        else:
            assert not {"XBINNING", "YBINNING", "CCD-TEMP"} & set(hd)


def test_dark_and_flat_frames_in_the_lights_folder_are_left_out_and_named_with_the_fix(tmp_path, capsys):
    """INDI, NINA and ASIAIR say each frame's kind in IMAGETYP. Darks taken first in the lights'
    folder became the reference: the result was a stack of darks (and the lights after them made
    registration raise). They are not lights: left out, named, with the command that uses them;
    a folder of darks alone is refused, naming `sssi master`."""
    from sssi_capture.color import frame_to_linear

    sc = Scene(SimConfig(width=320, height=240, n_frames=5, shake_px=3, seed=5))
    d = tmp_path / "night"
    d.mkdir()
    rng = np.random.default_rng(1)
    for k in range(3):  # the darks first, by name and by time
        dark = np.clip(rng.normal(1300, 40, (240, 320)), 0, 65535).astype(np.uint16)
        dark[rng.integers(0, 240, 60), rng.integers(0, 320, 60)] = 65535
        cf.indi_fits(d / f"A_Dark_{k:03d}.fits", dark, T0 - datetime.timedelta(seconds=60 - k * 2.5), 2.0,
                     imagetyp="Dark Frame")
    for k in range(5):
        data = np.round(frame_to_linear(sc.frame(k)).clip(0, 1) * 65535).astype(np.uint16)
        cf.indi_fits(d / f"Light_{k:03d}.fits", data, T0 + datetime.timedelta(seconds=k * 2.5), 2.0,
                     imagetyp="Light Frame")
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.fits"), "--no-blur"]) == 0
    err = capsys.readouterr().err
    assert "A_Dark_000.fits" in err and "dark frames" in err and "sssi master dark" in err, err
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["frames_accepted"] == 5 and [f["file"] for f in side["frames"]] == [f"Light_{k:03d}.fits"
                                                                                  for k in range(5)]
    for f in d.glob("Light_*.fits"):
        f.unlink()
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(d), "-o", str(tmp_path / "darks.fits")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "sssi master dark" in err and "no light frames" in err, err
    assert not (tmp_path / "darks.fits").exists()


def test_whole_second_fits_times_of_frames_seconds_apart_are_used_not_replaced_by_30_fps(tmp_path, capsys):
    """Astro cameras' DATE-OBS often has whole seconds: right to a second for 30 s frames 35 s
    apart. They were "too coarse for a burst", so the frames were timed at 30 fps (1/30 s apart
    with 30 s exposures each), and the sidecar, the FITS FRAMES table and the note ("exposure =
    frame period") said so. Times that far apart are used as they are."""
    from astropy.io import fits

    from sssi_capture.color import frame_to_linear

    sc = Scene(SimConfig(width=320, height=240, n_frames=4, shake_px=3, seed=5))
    d = tmp_path / "night"
    d.mkdir()
    for k in range(4):
        data = np.round(frame_to_linear(sc.frame(k)).clip(0, 1) * 65535).astype(np.uint16)
        cf.indi_fits(d / f"Light_{k:03d}.fits", data, datetime.datetime(2026, 12, 12, 21, 30) +
                     datetime.timedelta(seconds=35 * k), 30.0)
        with fits.open(d / f"Light_{k:03d}.fits", mode="update") as h:
            h[0].header["DATE-OBS"] = h[0].header["DATE-OBS"][:19]  # 2026-12-12T21:30:35, no fraction
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.fits"), "--no-blur"]) == 0
    err = capsys.readouterr().err
    assert "too coarse" not in err and "30 fps" not in err, err
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["input"]["timing"]["times"] == "metadata" and "note" not in side["input"]["timing"]
    assert [f["t_start_s"] for f in side["frames"]] == pytest.approx([0, 35, 70, 105])
    assert list(fits.getdata(tmp_path / "r.fits", "FRAMES")["T_START"]) == pytest.approx([0, 35, 70, 105])


def test_a_fits_frame_stored_as_a_cube_of_one_plane_is_read_as_the_frame(tmp_path):
    """Some capture programs write a mono frame as NAXIS = 3 with NAXIS3 = 1: refused as "shape
    (1, H, W) unsupported", with no way for the user to convert it; it is the 2-D frame."""
    from astropy.io import fits

    from sssi_capture.decode import read_fits

    data = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64)
    fits.PrimaryHDU(data[None]).writeto(tmp_path / "cube.fits")
    dec = read_fits(tmp_path / "cube.fits")
    assert dec.pixels.shape == (48, 64) and np.array_equal(dec.pixels, data)


def test_a_bayer_half_stack_says_its_pixels_are_binned_twice_the_frames(tmp_path):
    """``[stack] bayer = "half"`` bins each 2x2 quad: the result's pixel covers 2x2 of the frames'
    pixels, so its XBINNING/YBINNING are the frames' times two (a plate solver takes the scale from them)."""
    from astropy.io import fits

    from sssi_capture.capture import Exposure, ExposureRequest, PipelineConfig
    from sssi_capture.drivers.fake import ReplayCamera
    from sssi_capture.stacker import StackConfig

    d, _ = _fits_burst(tmp_path, True)
    for f in d.glob("*.fits"):
        with fits.open(f, mode="update") as h:
            h[0].header["XBINNING"] = h[0].header["YBINNING"] = 1
    with ReplayCamera(d) as cam:
        Exposure(cam, ExposureRequest(n_frames=5, name="half", blur_fill="off"), tmp_path,
                 PipelineConfig(stack=StackConfig(bayer="half"), output_format="fits", output_suffix=".fits")).run()
    h = fits.getheader(tmp_path / "half.fits")
    assert fits.getdata(tmp_path / "half.fits").shape == (3, 120, 160)
    assert (h["XBINNING"], h["YBINNING"]) == (2, 2)


def test_a_session_folder_of_lights_darks_and_flats_points_to_the_lights_and_to_sssi_master(tmp_path, capsys):
    """An imaging session as Ekos or NINA saves it: Light/, Dark/, Flat/ subfolders. The error
    said "give one of them (e.g. session/Dark)", proposing the darks as the burst to stack."""
    from sssi_capture.color import frame_to_linear

    sc = Scene(SimConfig(width=160, height=120, n_frames=3, shake_px=2, seed=5))
    for sub in ("Dark", "Flat", "Light"):
        (tmp_path / "session" / sub).mkdir(parents=True)
        for k in range(3):
            data = np.round(frame_to_linear(sc.frame(k)).clip(0, 1) * 65535).astype(np.uint16)
            cf.indi_fits(tmp_path / "session" / sub / f"{sub}_{k:03d}.fits", data,
                         T0 + datetime.timedelta(seconds=k * 2.5), 2.0)
    with pytest.raises(SystemExit):
        cli_main(["stack", str(tmp_path / "session"), "-o", str(tmp_path / "r.fits")])
    err = capsys.readouterr().err
    assert f"e.g. {tmp_path / 'session' / 'Light'}" in err, err
    assert "Dark, Flat" in err and "sssi master" in err, err


def test_frames_through_different_filters_are_one_error_naming_the_odd_file(tmp_path, capsys):
    """A filter-wheel session (NINA, Ekos) saves L, R, G, B or Ha frames side by side, FILTER in
    each header: they were stacked together into one meaningless mean. One stack is one filter."""
    from sssi_capture.color import frame_to_linear

    sc = Scene(SimConfig(width=160, height=120, n_frames=4, shake_px=2, seed=5))
    d = tmp_path / "wheel"
    d.mkdir()
    for k in range(4):
        data = np.round(frame_to_linear(sc.frame(k)).clip(0, 1) * 65535).astype(np.uint16)
        cf.indi_fits(d / f"Light_{k:03d}.fits", data, T0 + datetime.timedelta(seconds=k * 2.5), 2.0,
                     extra={"FILTER": "Ha" if k == 2 else "L"})
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(d), "-o", str(tmp_path / "r.fits")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "Light_002.fits" in err and "'Ha'" in err and "'L'" in err, err
    assert "each filter" in err and not (tmp_path / "r.fits").exists()


def test_the_fits_result_keeps_the_frames_target_optics_and_site_for_plate_solvers(tmp_path):
    """ASTAP and Siril's plate solver start from OBJECT, RA/DEC, FOCALLEN and XPIXSZ (the image
    scale); the stack dropped every card but EXPTIME, DATE-OBS and INSTRUME, so a solve had to
    start blind. The first frame's are kept (the result is in its viewpoint); a Bayer-half stack's
    pixel is twice the frames'."""
    from astropy.io import fits

    from sssi_capture.capture import Exposure, ExposureRequest, PipelineConfig
    from sssi_capture.drivers.fake import ReplayCamera
    from sssi_capture.stacker import StackConfig

    cards = {"OBJECT": "M 42", "FILTER": "L", "FOCALLEN": 400.0, "APTDIA": 80.0, "XPIXSZ": 3.76, "YPIXSZ": 3.76,
             "RA": 83.82, "DEC": -5.39, "SITELAT": 47.5, "SITELONG": 8.2, "GAIN": 120, "OFFSET": 30}
    d, _ = _fits_burst(tmp_path, True)
    for f in d.glob("*.fits"):
        with fits.open(f, mode="update") as h:
            h[0].header.update(cards)
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.fits"), "--no-blur", "-q"]) == 0
    h = fits.getheader(tmp_path / "r.fits")
    assert {k: h.get(k) for k in cards} == cards
    with ReplayCamera(d) as cam:
        Exposure(cam, ExposureRequest(n_frames=5, name="half", blur_fill="off"), tmp_path,
                 PipelineConfig(stack=StackConfig(bayer="half"), output_format="fits", output_suffix=".fits")).run()
    h = fits.getheader(tmp_path / "half.fits")
    assert h["XPIXSZ"] == pytest.approx(7.52) and h["YPIXSZ"] == pytest.approx(7.52) and h["FOCALLEN"] == 400.0


@pytest.mark.parametrize("make, model, instrume", [
    ("Canon", "Canon EOS 80D", "Canon EOS 80D"),  # Canon repeats its make in the model
    ("NIKON CORPORATION", "NIKON D850", "NIKON D850"),  # Nikon: the make's first word
    ("NIKON CORPORATION", "D750", "NIKON CORPORATION D750"),
    ("ZWO", "CCD ASI294MC Pro", "ZWO CCD ASI294MC Pro"),
    (None, "Canon EOS R5", "Canon EOS R5"),
])
def test_fits_instrume_does_not_repeat_a_make_the_model_already_names(make, model, instrume):
    """A Canon's EXIF has Make "Canon" and Model "Canon EOS 80D": INSTRUME said "Canon Canon EOS 80D"."""
    import io

    from astropy.io import fits

    from sssi_capture.output import encode_fits

    data = encode_fits(np.zeros((4, 6), np.float32), {"integrated_exposure_s": 1.0, "frames_accepted": 2},
                       {"make": make, "model": model}, None)
    with fits.open(io.BytesIO(data)) as h:
        assert h[0].header["INSTRUME"] == instrume


def test_a_result_overwritten_in_the_other_format_leaves_no_file_of_the_old_one(tmp_path):
    """`-o result.tiff`, then `-o result.fits --overwrite`: the new result's FITS, preview and sidecar
    replaced the old ones, but the old run's result.tiff stayed beside them, described by a sidecar
    of another run. Overwriting a result replaces all of it."""
    from sssi_capture.output import safe_output_base, write_result

    img = np.full((8, 10), 0.25, np.float32)
    base = safe_output_base(tmp_path, "result")
    write_result(base, img, {"frames_accepted": 1, "integrated_exposure_s": 0.1}, fmt="tiff")
    assert (tmp_path / "result.tiff").exists()
    base = safe_output_base(tmp_path, "result", overwrite=True)
    paths = write_result(base, img * 2, {"frames_accepted": 2, "integrated_exposure_s": 0.2}, fmt="fits")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.fits", "result.jpg", "result.json"]
    assert json.loads((tmp_path / "result.json").read_text())["paths"] == paths
    # And back, under a .tif suffix: the FITS goes, the new TIFF stays.
    paths = write_result(base, img, {"frames_accepted": 1, "integrated_exposure_s": 0.1}, fmt="tiff", suffix=".tif",
                         preview=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json", "result.tif"], paths


def test_overwriting_a_result_keeps_a_master_of_the_same_name_beside_it(burst, tmp_path, capsys):
    """`sssi master dark -o night.fits` beside a result `night.tiff`, then `stack -o night.tiff
    --overwrite`: the overwrite took night.fits for the old result's other format and deleted the
    master dark. An overwrite replaces the files the old result's sidecar lists, nothing else."""
    src = jpeg_folder(burst, tmp_path / "in")
    out = tmp_path / "out"
    out.mkdir()
    assert cli_main(["stack", str(src), "-o", str(out / "night.tiff"), "-q"]) == 0
    darks = tmp_path / "darks"
    darks.mkdir()
    for k in range(3):
        cf.indi_fits(darks / f"d{k}.fits", np.full((24, 32), 1000 + k, np.uint16), T0, 30.0, imagetyp="Dark Frame")
    assert cli_main(["master", "dark", str(darks), "-o", str(out / "night.fits"), "-q"]) == 0
    master = (out / "night.fits").read_bytes()
    assert cli_main(["stack", str(src), "-o", str(out / "night.tiff"), "-q", "--overwrite"]) == 0
    assert (out / "night.fits").read_bytes() == master
    assert sorted(p.name for p in out.iterdir()) == ["night.fits", "night.jpg", "night.json", "night.tiff"]


def test_an_upper_case_suffix_is_written_as_asked_and_overwritten_whole(burst, tmp_path, capsys):
    """`-o STACK.TIF` (a Windows or camera habit) wrote STACK.tif: a script's `ls STACK.TIF`, on a
    case-sensitive disk, found nothing. Written as asked; overwritten as FITS, it goes as the old
    result's file."""
    d = jpeg_folder(burst, tmp_path / "in")
    out = tmp_path / "o"
    out.mkdir()
    assert cli_main(["stack", str(d), "-o", str(out / "STACK.TIF"), "--no-blur", "-q"]) == 0
    assert capsys.readouterr().out.strip() == str(out / "STACK.TIF")
    assert sorted(p.name for p in out.iterdir()) == ["STACK.TIF", "STACK.jpg", "STACK.json"]
    assert tifffile.imread(out / "STACK.TIF").ndim == 3
    assert cli_main(["stack", str(d), "-o", str(out / "STACK.FITS"), "--no-blur", "-q", "--overwrite"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["STACK.FITS", "STACK.jpg", "STACK.json"]
    # A file of that name in another case is the name's too: refused, never replaced.
    (out / "MINE.TIF").write_bytes(b"the user's own")
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(d), "-o", str(out / "MINE.tif"), "--no-blur", "-q"])
    assert e.value.code == 2 and (out / "MINE.TIF").read_bytes() == b"the user's own"


def test_fits_frames_with_the_time_in_time_obs_keep_their_times(tmp_path, capsys):
    """Older FITS writers (MaxIm DL, the FITS standard before 1998's Y2K rules) put the date alone in
    DATE-OBS ('2026-12-12') and the time in TIME-OBS: every frame was read as taken at midnight, so
    the burst's times were thrown away as a clock that cannot tell frames apart, and the result's
    DATE-OBS said midnight."""
    from astropy.io import fits

    d = tmp_path / "lights"
    d.mkdir()
    rng = np.random.default_rng(4)
    scene = cv2.GaussianBlur(rng.uniform(2000, 40000, (96, 128)), (0, 0), 2)  # texture to register
    for k in range(4):
        t = T0 + datetime.timedelta(seconds=40 * k)
        cf.indi_fits(d / f"L_{k:03d}.fits", (scene + rng.normal(0, 30, scene.shape)).astype(np.uint16), t, 30.0)
        with fits.open(d / f"L_{k:03d}.fits", mode="update") as h:
            h[0].header["DATE-OBS"] = t.strftime("%Y-%m-%d")
            h[0].header["TIME-OBS"] = t.strftime("%H:%M:%S.%f")[:-3]
    out = tmp_path / "r.fits"
    assert cli_main(["stack", str(d), "-o", str(out), "--no-blur", "-q"]) == 0
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["input"]["timing"]["times"] == "metadata", capsys.readouterr().err
    assert [f["t_start_s"] for f in side["frames"]] == pytest.approx([0, 40, 80, 120], abs=1e-3)
    assert fits.getheader(out)["DATE-OBS"] == T0.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3]
