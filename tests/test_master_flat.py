"""`sssi master flat`: without --bias or --dark the bias stays in the flat, which is said where
the master is made and in its header; flats through two filters (FITS FILTER) are one error naming
the odd file, as lights are (drivers/cardfolder.check_one_filter)."""
from __future__ import annotations

from pathlib import Path

import pytest
from astropy.io import fits

from sssi_capture.cli import main as cli_main
from sssi_capture.sim.sensor import calibration_frame

from test_calibrate import _folder, _scene


def _flats(tmp_path: Path) -> Path:
    return _folder(tmp_path / "flat", [calibration_frame(_scene(), "flat", i, exposure_s=0.001) for i in range(3)])


def test_a_master_flat_without_bias_or_dark_says_the_bias_stays_in_it(tmp_path, capsys):
    d = _flats(tmp_path)
    assert cli_main(["master", "bias", str(_folder(tmp_path / "bias", [calibration_frame(_scene(), "bias", i)
                                                                        for i in range(3)])),
                     "-o", str(tmp_path / "bias.fits"), "-q"]) == 0
    capsys.readouterr()
    assert cli_main(["master", "flat", str(d), "-o", str(tmp_path / "flat.fits")]) == 0
    err = capsys.readouterr().err
    assert "bias" in err and "--bias" in err and "sssi master bias" in err and "warning" in err, err
    h = fits.getheader(tmp_path / "flat.fits")
    assert h["SSSISUB"] == "none" and "bias" in h.comments["SSSISUB"]
    assert cli_main(["master", "flat", str(d), "-o", str(tmp_path / "flat2.fits"), "--bias",
                     str(tmp_path / "bias.fits")]) == 0
    err = capsys.readouterr().err
    assert "warning" not in err, err
    assert fits.getheader(tmp_path / "flat2.fits")["SSSISUB"] == "bias.fits"


def test_flats_through_two_filters_are_one_error_naming_the_odd_file(tmp_path, capsys):
    d = _flats(tmp_path)
    for i, f in enumerate(sorted(d.glob("*.fits"))):
        with fits.open(f, mode="update") as h:
            h[0].header["FILTER"] = "Ha" if i == 2 else "L"
    with pytest.raises(SystemExit) as e:
        cli_main(["master", "flat", str(d), "-o", str(tmp_path / "flat.fits")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "f002.fits" in err and "'Ha'" in err and "f000.fits" in err and "'L'" in err, err
    assert "one filter" in err and not (tmp_path / "flat.fits").exists()
