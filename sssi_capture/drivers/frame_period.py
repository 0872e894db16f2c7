"""What a frame period allows: the one check the live drivers share (Aravis, V4L2)."""
from __future__ import annotations

from .base import UnsupportedSetting


def check_exposure_fits(exposure_s: float, period_s: float) -> None:
    """Refuse an exposure longer than the frame period, naming both ways out.

    No camera exposes longer than it takes to make a frame; Aravis's Fake (and a V4L2 device) take both
    as set and still send a frame every period, so the result would count each frame's exposure whole
    (a synthetic shutter too long, and no gaps for the blur fill to fill).

    Parameters
    ----------
    exposure_s : float
        The exposure as it would be set.
    period_s : float
        The frame period (1 / frame rate) as it would be set.

    Raises
    ------
    UnsupportedSetting
        When ``exposure_s`` is longer than ``period_s``.
    """
    if exposure_s > period_s * (1 + 1e-4):  # the tolerance: cameras round to whole microseconds (V4L2: 100 µs)
        raise UnsupportedSetting(
            f"exposure {exposure_s:g} s is longer than the frame period {period_s:g} s ({1 / period_s:g} fps): "
            f"lower the exposure to ≤ {period_s:g} s or the frame rate to ≤ {1 / exposure_s:g} fps "
            f"(exposure_s={period_s:g} or interval_s={exposure_s:g})")
