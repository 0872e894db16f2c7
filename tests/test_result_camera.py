"""The result's camera record (``capture.Exposure._result_camera``): the binning a Bayer-half stack
adds is read from what the stacker did, not guessed from the result's width."""
from __future__ import annotations

import datetime

import numpy as np
import pytest

from sssi_capture.capture import Exposure, ExposureRequest, PipelineConfig
from sssi_capture.drivers.fake import ReplayCamera
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import StackConfig

import camera_files as cf

T0 = datetime.datetime(2026, 12, 12, 21, 30, 5, 120000)


def _bayer_fits(d, width: int, height: int, bayer: str | None = "RGGB") -> None:
    from dng import mosaic_rggb

    from sssi_capture.color import frame_to_linear

    sc = Scene(SimConfig(width=320, height=240, n_frames=4, color=True, shake_px=3, seed=5))
    d.mkdir()
    for k in range(4):
        x = frame_to_linear(sc.frame(k))
        data = (mosaic_rggb(x) if bayer else x.mean(axis=2) * 4095).astype(np.float64)
        data = ((data - 256) / (4095 - 256) * 65535).clip(0, 65535).astype(np.uint16)[:height, :width]
        cf.indi_fits(d / f"Light_{k:03d}.fits", data, T0 + datetime.timedelta(seconds=k * 2.5), 2.0,
                     bayer=bayer, binning=1)


@pytest.mark.parametrize("width", [320, 319])
def test_a_bayer_half_stack_of_any_width_says_it_bins_2x2(tmp_path, width):
    """A sensor's odd width (319 px: a crop, an ROI) gives a Bayer-half result of 159 px, which
    does not divide 319: the width guess left XBINNING at the frames' 1 and XPIXSZ unscaled."""
    from astropy.io import fits

    d = tmp_path / "lights"
    _bayer_fits(d, width, 239)
    with ReplayCamera(d) as cam:
        Exposure(cam, ExposureRequest(n_frames=4, name="half", blur_fill="off"), tmp_path,
                 PipelineConfig(stack=StackConfig(bayer="half"), output_format="fits", output_suffix=".fits")).run()
    h = fits.getheader(tmp_path / "half.fits")
    assert fits.getdata(tmp_path / "half.fits").shape == (3, 119, width // 2)
    assert (h["XBINNING"], h["YBINNING"]) == (2, 2)


def test_a_demosaicked_or_mono_stack_keeps_the_frames_binning(tmp_path):
    """Only the stacker's own 2x2 binning doubles it: ``bayer = "half"`` on mono frames bins nothing."""
    from astropy.io import fits

    d = tmp_path / "mono"
    _bayer_fits(d, 320, 240, bayer=None)
    for stack in (StackConfig(bayer="half"), StackConfig()):
        with ReplayCamera(d) as cam:
            Exposure(cam, ExposureRequest(n_frames=4, name=f"m_{stack.bayer}", blur_fill="off"), tmp_path,
                     PipelineConfig(stack=stack, output_format="fits", output_suffix=".fits")).run()
        h = fits.getheader(tmp_path / f"m_{stack.bayer}.fits")
        assert (h["XBINNING"], h["YBINNING"]) == (1, 1)
