"""`sssi master` given the wrong folder, as an astronomer does at 2 a.m.: flats (by their FITS
IMAGETYP) combined as a dark, or the session folder above the calibration subfolders. Each is
one error (exit 2) naming the file or folder and the command that fits it, and no master written."""
from __future__ import annotations

import datetime

import numpy as np
import pytest

from sssi_capture.cli import main as cli_main

import camera_files as cf

T0 = datetime.datetime(2026, 12, 12, 21, 30, 5)


def _frames(d, imagetyp, exptime_s, level, n=4):
    d.mkdir(parents=True)
    rng = np.random.default_rng(3)
    for k in range(n):
        cf.indi_fits(d / f"{imagetyp.split()[0].lower()}_{k:03d}.fits",
                     (level + rng.normal(0, 20, (48, 64))).astype(np.uint16),
                     T0 + datetime.timedelta(seconds=40 * k), exptime_s, imagetyp=imagetyp)
    return d


def _master(capsys, *args):
    with pytest.raises(SystemExit) as e:
        cli_main(["master", *args])
    return e.value.code, capsys.readouterr().err


@pytest.mark.parametrize("kind, imagetyp, exptime_s, level, fix", [
    ("dark", "Flat Frame", 2.0, 30000, "sssi master flat"),
    ("bias", "Dark Frame", 30.0, 1200, "sssi master dark"),
    ("flat", "Light Frame", 30.0, 3000, "sssi stack"),
])
def test_frames_of_another_kind_by_their_imagetyp_are_refused_naming_the_kind_and_command(
        tmp_path, capsys, kind, imagetyp, exptime_s, level, fix):
    """The flats' folder given to `master dark`: it made a "master dark" of the flats, said as done."""
    d = _frames(tmp_path / "frames", imagetyp, exptime_s, level)
    out = tmp_path / "m.fits"
    code, err = _master(capsys, kind, str(d), "-o", str(out))
    assert code == 2 and imagetyp in err and fix in err and f"not a {kind}" in err, err
    assert not out.exists()


def test_flat_darks_are_combined_as_a_dark_and_our_own_master_dark_is_a_dark(tmp_path, capsys):
    """README: flat-darks are combined with `sssi master dark`; a master's IMAGETYP ("Master Dark")
    is of its kind too."""
    d = _frames(tmp_path / "fd", "Dark Flat", 2.0, 1100)
    assert cli_main(["master", "dark", str(d), "-o", str(tmp_path / "fd.fits"), "-q"]) == 0


def test_the_session_folder_above_the_darks_names_the_subfolder_not_zero_frames(tmp_path, capsys):
    """`master dark SESSION` where the darks are in SESSION/Darks: it said "0 dark frame(s): a master
    needs at least 3", as if the darks were missing. It names the subfolder to give, as `stack` does."""
    _frames(tmp_path / "session" / "Darks", "Dark Frame", 30.0, 1200)
    out = tmp_path / "m.fits"
    code, err = _master(capsys, "dark", str(tmp_path / "session"), "-o", str(out))
    assert code == 2 and "Darks" in err and "0 dark frame" not in err and "has no frames" in err, err
    assert not out.exists()


@pytest.mark.parametrize("flag", ["--bias", "--dark"])
def test_a_flat_s_missing_bias_or_dark_is_said_missing_with_the_command_that_makes_it(tmp_path, capsys, flag):
    """It said "nope.fits: nope.fits: not a readable FITS image (NAXIS/BITPIX or data unreadable:
    [Errno 2] ...)": as `stack --dark` says it, the file does not exist, and how to make one."""
    d = _frames(tmp_path / "flats", "Flat Frame", 2.0, 30000)
    out = tmp_path / "flat.fits"
    code, err = _master(capsys, "flat", str(d), "-o", str(out), flag, str(tmp_path / "nope.fits"))
    kind = flag[2:]
    assert code == 2 and "does not exist" in err and f"sssi master {kind}" in err and "Errno" not in err, err
    assert not out.exists()


def test_the_darks_folder_given_as_dark_names_the_master_to_make_from_it(tmp_path, capsys):
    """`stack LIGHTS --dark darks/` (the folder, not a master): it said "dark darks does not exist;
    make one with `sssi master dark FOLDER -o darks`", though the folder is there and holds them."""
    darks = _frames(tmp_path / "darks", "Dark Frame", 30.0, 1200)
    lights = _frames(tmp_path / "lights", "Light Frame", 30.0, 3000)
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(lights), "-o", str(tmp_path / "r.fits"), "--dark", str(darks)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "is a folder" in err and f"sssi master dark {darks} -o" in err, err
    assert "does not exist" not in err
    assert not (tmp_path / "r.fits").exists()


def test_jpeg_lights_with_a_master_are_refused_as_lights_not_as_calibration_frames(tmp_path, capsys):
    """A JPEG burst stacked with `--dark dark.fits`: it said "IMG_0001.JPG is 8-bit display-encoded
    (sRGB); calibration frames must be linear", calling the light a calibration frame."""
    darks = _frames(tmp_path / "darks", "Dark Frame", 0.01, 1200)
    assert cli_main(["master", "dark", str(darks), "-o", str(tmp_path / "dark.fits"), "-q"]) == 0
    lights = tmp_path / "lights"
    lights.mkdir()
    rgb = np.random.default_rng(1).integers(0, 255, (48, 64, 3), np.uint8)
    for k in range(3):
        (lights / f"IMG_{k + 1:04d}.JPG").write_bytes(cf.exif_jpeg(rgb, cf.camera_fields(T0)))
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(lights), "-o", str(tmp_path / "r.tiff"), "--dark", str(tmp_path / "dark.fits")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "IMG_0001.JPG" in err and "calibration frames must" not in err, err
    assert "frames to calibrate" in err and "RAW" in err


def test_a_master_made_into_its_own_darks_folder_is_not_combined_again(tmp_path, capsys):
    """`sssi master dark darks -o darks/master.fits`, then again (`--rule kappa-sigma -o
    darks/master2.fits`): the first master was read as one more dark (NCOMBINE 5 of 4 darks). A
    master in the folder is left out, said; and an -o that is one of the frames is refused."""
    from astropy.io import fits

    d = _frames(tmp_path / "darks", "Dark Frame", 30.0, 1200)
    assert cli_main(["master", "dark", str(d), "-o", str(d / "master.fits"), "-q"]) == 0
    capsys.readouterr()
    assert cli_main(["master", "dark", str(d), "-o", str(d / "master2.fits"), "--rule", "kappa-sigma"]) == 0
    assert fits.getheader(d / "master2.fits")["NCOMBINE"] == 4
    assert "master.fits" in capsys.readouterr().err
    before = (d / "dark_000.fits").read_bytes()
    code, err = _master(capsys, "dark", str(d), "-o", str(d / "dark_000.fits"), "--overwrite")
    assert code == 2 and "one of the frames" in err and (d / "dark_000.fits").read_bytes() == before, err
    # Made again under its own name: the master is replaced, from the darks alone.
    assert cli_main(["master", "dark", str(d), "-o", str(d / "master.fits"), "--overwrite", "-q"]) == 0
    assert fits.getheader(d / "master.fits")["NCOMBINE"] == 4


def test_a_half_size_raw_master_with_full_raw_lights_names_the_raw_flag(tmp_path, capsys):
    """A DSLR's DNG darks made into a master (RAW half size, the default), then the lights stacked
    with --raw full: "IMG_0010.DNG is 320x240x3 but dark.fits is 160x120x3: calibration frames must
    match the frames in size (same camera, same ROI and binning)": the size was the --raw flag's."""
    pytest.importorskip("pidng")
    import dng

    rgb = np.random.default_rng(2).uniform(0.1, 0.6, (48, 64, 3))
    for name, level in (("darks", 0.01), ("lights", 1.0)):
        (tmp_path / name).mkdir()
        for k in range(3):
            (tmp_path / name / f"IMG_{k:04d}.DNG").write_bytes(
                cf.dng_with_exif(dng.mosaic_rggb(rgb * level), T0 + datetime.timedelta(seconds=0.05 * k), 0.01))
    assert cli_main(["master", "dark", str(tmp_path / "darks"), "-o", str(tmp_path / "dark.fits"), "-q"]) == 0
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(tmp_path / "lights"), "-o", str(tmp_path / "r.tiff"), "--raw", "full",
                  "--dark", str(tmp_path / "dark.fits")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--raw full" in err and "sssi master" in err, err


def test_a_master_among_the_lights_is_said_to_be_given_as_its_flag_not_combined(tmp_path, capsys):
    """`sssi master dark darks -o lights/dark.fits`, then `stack lights`: the master was left out as
    "1 dark frames (dark.fits): combine them with `sssi master dark DARKS -o dark.fits`", though it is
    that master; it is named as one, with the flag that applies it."""
    lights = _frames(tmp_path / "lights", "Light Frame", 30.0, 3000)
    darks = _frames(tmp_path / "darks", "Dark Frame", 30.0, 1200)
    assert cli_main(["master", "dark", str(darks), "-o", str(lights / "dark.fits"), "-q"]) == 0
    capsys.readouterr()
    try:
        cli_main(["stack", str(lights), "-o", str(tmp_path / "r.fits"), "-q"])
    except SystemExit:
        pass  # (the lights here are flat noise: what matters is what is said of the master)
    err = capsys.readouterr().err
    assert "dark.fits" in err and f"--dark {lights / 'dark.fits'}" in err and "combine them" not in err, err
