"""Registration of star fields: the stacker's star path (the stars themselves are in ``stars.py``).

A star field, once recognised (``StackConfig.stars``: ``auto`` decides on the first good frame,
``on`` always, ``off`` never), is registered by its stars: each frame's stars are detected
(their count, median FWHM and the sky are its quality figures, and ``min_stars`` /
``max_fwhm_px`` reject it), matched to the reference's by triangles (so drift far beyond the
gradient search range, and any field rotation, are found), and the star map then seeds the
gradient registration, whose answer is kept where it agrees with the stars (a bright field:
finer) and the star map otherwise (a dim field is noise to the gradient). Where no star pattern
is shared, the gradient alone is tried from the previous frames' motion. A frame neither
registers is rejected with its reason, never raised. Several star-rich frames in a row that
share nothing with the reference are a slew: the stacker starts a new stack at the last of them.

Why stars first on a star field rather than the gradient first: the stars are detected anyway
(the quality figures), their match costs ~5 ms, and it does not depend on the previous frames'
motion or on the search range.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .align import Aligner, AlignmentError, AlignResult, corner_rms_error
from .color import decode_lut, is_linear_u16
from .frames import Frame, FrameReport
from .stars import (MIN_MATCHED, StarMatch, Stars, detect_stars, drop_mosaic_hot_pixels, grey, is_star_field,
                    map_brings_stars, match_stars)

#: The gradient's refinement of a star map is kept at most this far from it (corner RMS, px).
REFINE_AGREE_PX = 1.5
#: A star map at least this precise (3 x its pairs' RMS misfit / sqrt(pairs), px) is not refined.
STARS_PRECISE_PX = 0.1
#: A frame with at least this many stars that matches nothing counts towards a slew.
SLEW_MIN_STARS = 2 * MIN_MATCHED


@dataclass
class StarOutcome:
    """What the star path decided for one frame."""

    matrix: np.ndarray | None = None  # reference -> frame pixels (None: rejected)
    seed: np.ndarray | None = None  # centred working-scale 3x3, for the next frame's gradient seed
    result: AlignResult | None = None  # the gradient's answer, when it was used or tried
    match: StarMatch | None = None
    registered_by: str | None = None
    reason: str | None = None
    detail: str | None = None
    slew: bool = False  # this frame starts a new stack


def linear_grey(pixels: np.ndarray, frame: Frame) -> np.ndarray:
    """Grey, linear, 1.0 = full scale (float32): what star fluxes and FWHM are measured on."""
    g = grey(pixels) if pixels.dtype == np.float32 else (
        cv2.cvtColor(pixels, cv2.COLOR_RGB2GRAY) if pixels.ndim == 3 else pixels)
    if g.dtype == np.float32:
        return g
    if is_linear_u16(g, frame.pixel_format.bit_depth, frame.encoding):
        # The table would be this scaling (65536 entries, no clamping): one pass, a fifth of the time.
        return np.multiply(g, np.float32(1.0 / 65535.0), dtype=np.float32)
    return decode_lut(frame.pixel_format.bit_depth, frame.encoding)[g]


#: A first frame decides "star field" with at least this many stars, on its small copy and again
#: at full resolution (where single hot pixels are not stars).
MIN_FIELD_STARS = 8


def looks_like_stars(small: np.ndarray, sigma: float) -> bool:
    """``auto``: is the first good frame a star field? Judged on the working copy (cheap: a
    textured scene pays ~1 ms once); binning keeps the stars' signal, so a dim field still shows."""
    try:
        return is_star_field(detect_stars(small, sigma, min_fwhm_px=0.0), small.shape, MIN_FIELD_STARS)
    except (cv2.error, ValueError, FloatingPointError):  # a frame too small or odd to judge: not a star field
        return False


def centred_small(matrix: np.ndarray, aligner: Aligner) -> np.ndarray:
    """A full-resolution pixel map (2x3 or 3x3) as the aligner's centred working-scale seed."""
    m = np.vstack([matrix, [0, 0, 1]]) if matrix.shape[0] == 2 else np.asarray(matrix, float).copy()
    c = np.eye(3)
    c[:2, 2] = aligner.full_center
    ci = np.eye(3)
    ci[:2, 2] = -aligner.full_center
    mc = ci @ m @ c
    mc[:2, 2] /= aligner.factor
    if aligner.projective:
        mc[2, :2] *= aligner.factor
    return mc


class StarRegistrar:
    """The star path of one stack: the reference's stars and the run of unmatched frames.

    Parameters
    ----------
    sigma : float
        Detection threshold (noise sigmas).
    min_correlation : float
        The gradient's refinement must reach this to be kept.
    slew_frames : int
        Star-rich frames in a row that match nothing before a new stack starts (0: never).
    """

    def __init__(self, sigma: float = 5.0, min_correlation: float = 0.6, slew_frames: int = 3,
                 min_stars: int | None = None, max_fwhm_px: float | None = None):
        self.sigma = sigma
        self.min_correlation = min_correlation
        self.slew_frames = slew_frames
        self.min_stars = min_stars
        self.max_fwhm_px = max_fwhm_px
        self.reference: Stars | None = None
        self.unmatched_run = 0

    def measure(self, pixels: np.ndarray, frame: Frame, rep: FrameReport) -> Stars:
        """Detect the frame's stars and put its quality figures in ``rep``."""
        try:
            stars = detect_stars(linear_grey(pixels, frame), self.sigma)
            if frame.pixel_format.layout.is_bayer and frame.pixels.shape[:2] == pixels.shape[:2]:
                stars = drop_mosaic_hot_pixels(stars, frame.pixels)  # demosaicked hot pixels are 3x3
        except (cv2.error, ValueError, FloatingPointError):  # judged as starless (few_stars), never raised
            stars = Stars(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), 0.0, 0.0)
        rep.stars = len(stars)
        f = stars.median_fwhm_px
        rep.fwhm_px = None if f is None else round(f, 3)
        rep.background = round(stars.background, 6)
        return stars

    def judge(self, stars: Stars) -> tuple[str, str] | None:
        """``min_stars`` / ``max_fwhm_px``, and a frame too starless to register (clouds)."""
        n = len(stars)
        need = max(self.min_stars or 0, 3)
        if n < need:
            if n >= 3:
                hint = f"lower min_stars ({self.min_stars}) to keep such frames"
            elif self.reference is None:  # no frame has been the reference: the field, not the sky
                hint = ('no frame yet has stars enough to be the reference: a field this sparse (or a frame this '
                        'small) cannot be registered by its stars; set [stack] stars = "off" (or "auto")')
            else:
                hint = "clouds, dew or a closed cover?"
            return "few_stars", f"{n} stars above {self.sigma:g} sigma, fewer than {need}; {hint}"
        f = stars.median_fwhm_px
        if self.max_fwhm_px is not None and f is not None and f > self.max_fwhm_px:
            return "poor_fwhm", (f"median star FWHM {f:.2f} px is above max_fwhm_px {self.max_fwhm_px:g} "
                                 "(seeing, focus or wind); raise max_fwhm_px to keep such frames")
        return None

    def register(self, stars: Stars, small: np.ndarray, aligner: Aligner, prev_seed: np.ndarray | None,
                 max_shift_px: float) -> StarOutcome:
        """Register one frame: star match, refined by the gradient; else the gradient alone; else
        rejected (and counted towards a slew)."""
        out = StarOutcome()
        try:
            match = match_stars(self.reference, stars)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError):
            match = None
        out.match = match
        if match is not None:
            self.unmatched_run = 0
            seed = centred_small(match.matrix, aligner)
            star_m = match.matrix if not aligner.projective else np.vstack([match.matrix, [0, 0, 1]])
            # The gradient's answer is kept only within the star fit's own uncertainty: with the
            # field far off (little overlap, much border) it can settle 0.75 px away while the
            # 110 stars it is checked against put the map within 0.05 px (measured, 300 px drift).
            # Where it is kept, it halves the error on bright fields (measured, mean corner RMS:
            # 0.070 against 0.117 px at 320x240, 0.025 against 0.061 px at 480x360). Where the
            # stars alone are that precise (hundreds paired) it is not tried: it would have to land
            # within 0.1 px of them, rarely did (3 of 39 frames at 1080p), and costs more than
            # detection and match together.
            uncertainty = 3.0 * match.rms_px / math.sqrt(match.matched)
            if uncertainty <= STARS_PRECISE_PX:
                out.matrix, out.seed, out.registered_by = star_m, seed, "stars"
                return out
            agree = min(REFINE_AGREE_PX, uncertainty)
            res = self._gradient(aligner, small, seed)
            out.result = res
            if (res is not None and res.correlation >= self.min_correlation
                    and corner_rms_error(res.matrix, star_m, aligner.full_shape) <= agree):
                out.matrix, out.seed, out.registered_by = res.matrix, res.seed, "stars+gradient"
            else:
                out.matrix, out.seed, out.registered_by = star_m, seed, "stars"
            return out
        res = self._gradient(aligner, small, prev_seed)
        if (res is not None and res.correlation >= self.min_correlation and res.shift_px <= max_shift_px
                and self._stars_agree(res.matrix, stars)):
            self.unmatched_run = 0
            out.result, out.matrix, out.seed, out.registered_by = res, res.matrix, res.seed, "gradient"
            return out
        if len(stars) >= SLEW_MIN_STARS:
            self.unmatched_run += 1
        out.reason = "no_star_match"
        out.detail = (f"no star pattern shared with the reference ({len(stars)} stars here, {len(self.reference)} "
                      "in the reference) and the gradient registration failed too (or put the reference's stars where "
                      "this frame has none); a slew, clouds or a trail")
        if self.slew_frames and self.unmatched_run >= self.slew_frames:
            out.slew = True
            self.unmatched_run = 0
        return out

    def _stars_agree(self, matrix: np.ndarray, stars: Stars) -> bool:
        """Does the gradient's map bring the reference's stars onto this frame's? Where both have
        stars enough to say (SLEW_MIN_STARS), it must pair as many as a star match would; a
        pattern fixed to the sensor (an uncalibrated dark's, hot pixels) can hold the gradient at
        the identity with a good correlation while the field has drifted away (measured: a trail
        frame, 0.92, 16 px off)."""
        ref = self.reference
        if ref is None or len(ref) < SLEW_MIN_STARS or len(stars) < SLEW_MIN_STARS:
            return True
        return map_brings_stars(matrix, ref, stars)  # scored as the star matcher scores its own maps

    @staticmethod
    def _gradient(aligner: Aligner, small: np.ndarray, seed: np.ndarray | None) -> AlignResult | None:
        try:
            return aligner.align(small, seed)
        except (AlignmentError, cv2.error, np.linalg.LinAlgError, FloatingPointError):
            return None


def shift_and_rotation(matrix: np.ndarray, center: np.ndarray) -> tuple[float, float, float]:
    """Where the reference's centre lands in the frame, minus it (x, y), and the rotation (degrees)."""
    m = np.asarray(matrix, float)
    c = np.array([center[0], center[1], 1.0])
    p = m[:2] @ c
    if m.shape[0] == 3:
        p = p / (m[2] @ c)
    return float(p[0] - center[0]), float(p[1] - center[1]), math.degrees(math.atan2(m[1, 0], m[0, 0]))

