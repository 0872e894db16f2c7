"""Incremental align-and-accumulate: each frame is registered to the first good
frame and added, in linear light, into a float32 accumulator as it arrives.

Where a frame goes next: :class:`IncrementalStacker.add` hands every accepted,
aligned frame to an optional ``observer`` (the blur fill, see ``blurfill.py``),
and :meth:`IncrementalStacker.finish` gives the plain aligned mean that the fill
then improves on. :class:`TwoStage` runs registration and warp-and-sum as a
two-thread pipeline over a stream of frames.
"""
from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import Iterable, Iterator, Protocol

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from . import _blas, _malloc  # noqa: F401  (one BLAS thread, freed blocks kept: before the pipeline runs)
from . import faults
from .align import AFFINE, EUCLIDEAN, HOMOGRAPHY, MODELS, N_PARAMS, Aligner, AlignmentError, AlignResult, \
    corner_rms_error, project, small_grey
from .color import bayer_half, demosaic, is_linear_u16, linearize, linearize_u16
from .frames import AlignedFrame, Frame, FrameReport, StackResult, StageFailed
from .merge import make_merge
from .notation import BACKGROUND, parse_align_to
from .subject import SUBJECT_RETRY_BELOW, SubjectTracker
from .starreg import MIN_FIELD_STARS, StarRegistrar, looks_like_stars, shift_and_rotation


class StackConfig(BaseModel):
    """How frames are registered, judged and summed."""

    model_config = ConfigDict(extra="forbid")

    model: str = Field(EUCLIDEAN, pattern=f"^({EUCLIDEAN}|{AFFINE}|{HOMOGRAPHY}|auto)$",
                       description="motion model; auto: the simplest whose residual is not significantly worse "
                       "than a homography's, decided on the first auto_trial_frames frames")
    robust: bool = Field(True, description="refit with robust weights where moving content leaves outlier blobs")
    auto_trial_frames: int = Field(3, ge=1, le=100, description="auto: frames registered with every model")
    auto_f_max: float = Field(20.0, gt=0, description="auto: a simpler model passes while its F statistic "
                              "against the homography (common weights) is at most this")
    auto_tolerance_px: float = Field(0.1, ge=0, description="auto: ... or while its map puts the corners "
                                     "within this RMS of the homography's")
    align_factor: int | None = Field(None, ge=1, le=64, description="full-res px per alignment px; default: see default_align_factor")
    min_correlation: float = Field(0.6, ge=-1, le=1, description="reject frames whose aligned match is worse")
    max_shift_px: float | None = Field(None, gt=0, description="search range; default a quarter of the short side")
    blank_contrast: float = Field(2e-3, ge=0, description="reject frames whose grey std (fraction of full scale) is below")
    saturated_fraction: float = Field(0.5, gt=0, le=1, description="reject frames with more than this fraction clipped")
    gain: float = Field(1.0, gt=0, description="output = gain x mean of accepted frames (one frame's scale)")
    bayer: str = Field("demosaic", pattern="^(demosaic|half)$",
                       description="Bayer frames: demosaic to full size, or bin each quad (half size, 4x less work)")
    stars: str = Field("auto", pattern="^(auto|on|off)$",
                       description="star fields (starreg.py): register by star-pattern match, refined by the "
                       "gradient; auto: when the first good frame is a star field")
    star_sigma: float = Field(5.0, gt=0, le=100, description="star detection threshold, noise sigmas")
    min_stars: int | None = Field(None, ge=1, le=100_000, description="star fields: reject frames with fewer stars")
    max_fwhm_px: float | None = Field(None, gt=0, le=100, description="star fields: reject frames whose median "
                                      "star FWHM is larger (seeing, focus, wind)")
    slew_frames: int = Field(3, ge=0, le=1000, description="star fields: this many star-rich frames in a row that "
                             "share no stars with the reference start a new stack (a slew); 0: never")
    raw: str = Field("half", pattern="^(half|full)$",
                     description="RAW files (NEF, CR2, DNG...): half-size decode (one RGB pixel per Bayer quad, fast) "
                                 "or LibRaw's full-resolution demosaic (linear, camera white balance)")
    merge: str = Field("mean", pattern="^(mean|kappa-sigma|winsorized)$",
                       description="mean (default: moving things are signal), or per-pixel outlier rejection "
                                   "(trails, cosmic rays, wandering hot pixels) dropping or winsorizing them")
    merge_kappa: float = Field(3.0, ge=1.0, le=10.0, description="kappa-sigma/winsorized: outliers lie beyond "
                               "this many sigma of a pixel's other samples")
    merge_high: int = Field(4, ge=1, le=8, description="kappa-sigma/winsorized: at most this many high outliers "
                            "per pixel (each costs two min/max passes per frame and one frame-sized buffer)")
    align_to: str = Field(BACKGROUND, max_length=80,
                          description="register to the background (moving things blur), or to a moving subject "
                                      "(it stays sharp, the background streaks): 'subject' (the largest moving "
                                      "region) or 'subject:X,Y,W,H' (a box in the first frame, px); see subject.py")

    @field_validator("align_to")
    @classmethod
    def _align_to(cls, v: str) -> str:
        parse_align_to(v)  # raises naming what is allowed
        return v.strip()

    @model_validator(mode="after")
    def _one_registration(self) -> "StackConfig":
        if self.stars == "on" and self.align_to != BACKGROUND:
            raise ValueError("stars = 'on' registers star patterns, align_to a subject: give one of them "
                             "(a star field has no subject to track)")
        return self


#: Frames under this many rows or columns at the working scale are refused (``too_small``): the
#: registration's border band leaves no points inside (under 6), or too few to hold it (measured:
#: 6x6 and 7x7 frames fitted to a 4x4 point grid turned by 14-115 degrees at a match of 1.00).
MIN_SIDE_SMALL_PX = 8


def default_align_factor(shape: tuple[int, int]) -> int:
    """Working scale for registration: ~270 px on the short side up to ~1500 px frames (1080p:
    4, 0.054 px RMS), ~570 px above (24 MP: 7, 0.10 px RMS instead of 0.25 px at 1/15)."""
    short = min(shape)
    return max(1, int(round(short / (270 if short <= 1500 else 570))))


def choose_model(results: dict[str, AlignResult], small: np.ndarray, homography: Aligner,
                 full_shape: tuple[int, int], f_max: float, tolerance_px: float) -> tuple[str, dict]:
    """The simplest model whose fit is not significantly worse than the homography's.

    All models' residuals are taken at the same points with the homography's final robust
    weights (so moving content counts for none of them); a simpler model passes if the F
    statistic of its extra residual, per parameter it lacks, is at most ``f_max``, or if its map
    puts the corners within ``tolerance_px`` (RMS) of the homography's: a difference no
    registration here could resolve. Measured at 1080p: static bursts F <= 4 (often below 0,
    the homography's estimate being no closer to the least-squares optimum), pitch/yaw of 1.5
    degrees at f = 1200 px F >= 3e4.
    """
    w = homography.last_weights
    rss_h, wsum = homography.residual_ss(small, results[HOMOGRAPHY].seed, w)
    k_h = N_PARAMS[HOMOGRAPHY]
    stats: dict = {}
    for m in MODELS[:-1]:
        rss, _ = homography.residual_ss(small, results[m].seed, w)
        f = ((rss - rss_h) / (k_h - N_PARAMS[m])) / max(rss_h / max(wsum - k_h, 1.0), 1e-20)
        corner = corner_rms_error(results[m].matrix, results[HOMOGRAPHY].matrix, full_shape)
        stats[m] = {"F": round(float(f), 2), "corner_px": round(corner, 4)}
        if f <= f_max or corner <= tolerance_px:
            return m, stats
    return HOMOGRAPHY, stats


def _pop(pool: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
    """A buffer from ``pool`` (one thread pops, the other gives back), or a new uint16 one."""
    try:
        return pool.pop()
    except IndexError:
        return np.empty(shape, np.uint16)


def _frame_corners(shape: tuple[int, ...]) -> np.ndarray:
    """A frame's corners, homogeneous (3x4), in outline order (for fillConvexPoly)."""
    h, w = shape[:2]
    return np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, h - 1, 1], [0, h - 1, 1]], float).T


def _rounded(matrix: np.ndarray) -> list[list[float]]:
    """A map for the sidecar: 6 decimals, but 9 significant digits for a homography's perspective
    row (its entries are ~1e-5 per px: 6 decimals would move a 1080p corner by ~0.1 px)."""
    m = np.asarray(matrix, float)
    out = m.round(6).tolist()
    if m.shape[0] == 3:
        out[2] = [float(f"{v:.9g}") for v in m[2]]
    return out


class AlignedObserver(Protocol):
    """Receives every accepted frame once it is in the reference view (the blur fill)."""

    def observe(self, frame: AlignedFrame) -> None: ...


@dataclass
class Prepared:
    """A frame after stage 1 (judged and registered), waiting for stage 2 (warp and sum)."""

    frame: Frame
    report: FrameReport
    pixels: np.ndarray | None
    small: np.ndarray | None
    matrix: np.ndarray | None  # None: rejected, see report.reason
    t0: float
    linear: np.ndarray | None = None  # linearised on the registration thread (small frames)
    restart: bool = False  # a slew: this frame is the reference of a new stack (see commit)
    warped: np.ndarray | None = None  # rows warped_from.. already warped on the registration thread
    warped_from: int = 0


def warp_rows(src: np.ndarray, matrix: np.ndarray, dst: np.ndarray, y0: int = 0, y1: int | None = None) -> np.ndarray:
    """Rows ``y0:y1`` of ``src`` brought into the reference view, written to ``dst[y0:y1]``.

    ``matrix`` (2x3, or 3x3 for a homography) maps reference pixels to frame pixels. A band of
    rows is the whole-frame warp with the map moved down by ``y0``, so the bands add up to the
    whole frame's warp: bit for bit for affine maps (720 of 720 random maps and split points,
    one and three channels), to 1 LSB in a pixel here and there for a homography (12 of 120),
    as OpenCV's own whole-frame warpPerspective already varies with its thread pool's row split."""
    return warp_region(src, matrix, dst[y0:(dst.shape[0] if y1 is None else y1)], 0, y0)


def warp_region(src: np.ndarray, matrix: np.ndarray, out: np.ndarray, x0: int = 0, y0: int = 0) -> np.ndarray:
    """The part of the reference view whose top left is (``x0``, ``y0``), as large as ``out``:
    ``src`` warped through ``matrix`` (as in :func:`warp_rows`), bilinear, 0 outside the frame."""
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    size = (out.shape[1], out.shape[0])
    if matrix.shape[0] == 3:
        m = matrix.astype(np.float64)
        if x0 or y0:
            m = m.copy()
            m[:, 2] += m[:, 0] * x0 + m[:, 1] * y0
        return cv2.warpPerspective(src, m, size, dst=out, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    m = matrix.astype(np.float32)  # the whole-frame warp has always taken the map in float32
    if x0 or y0:
        m = m.astype(np.float64)
        m[:, 2] += m[:, 0] * x0 + m[:, 1] * y0
    return cv2.warpAffine(src, m, size, dst=out, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


@dataclass
class StageBalance:
    """Keeps ``TwoStage``'s two threads about equally busy.

    A frame's work: registration (its own thread), the sum (accumulate, merge, observer: the
    committing thread), and between them the linearisation and the warp, which either thread
    can do. The registration thread takes the linearisation when it is the lighter stage, and
    then the bottom rows of the warp, as many as even the two out. Measured in the pipeline,
    1080p linear mono16: registration 2.9-3.1 ms, warp 3.4-3.7, sum 0.6 a frame, so the
    registration thread warps 10-25 % of the rows; at 1080p mono8, whose linearisation is one
    byte merge (``color._times_257``), it warps some rows on about 6 frames in 10.
    Times are per frame, smoothed; each is written by one thread only, but ``lut_ms`` by
    whichever linearised (both, for a frame or two, when the choice changes: a lost update then
    only delays the smoothing)."""

    register_ms: float = 0.0  # judging and registering (registration thread)
    sum_ms: float = 0.0  # accumulate, merge, observer (committing thread)
    lut_ms: float = 0.0  # linearisation, wherever it ran
    warp_ms: float = 0.0  # the whole frame's warp, from the committing thread's rows
    two_threads: bool = False  # set by TwoStage: in add(), one thread does it all and rows stay put
    #: The committing thread keeps at least this share of the rows, so that it goes on measuring
    #: the warp's cost; a band under MIN_BAND of the rows is not worth a second call.
    MAX_EARLY = 0.9
    MIN_BAND = 1 / 16

    def record(self, name: str, ms: float) -> None:
        """Smooth this frame's time ``ms`` into the field ``name`` (the first one taken as it is)."""
        old = getattr(self, name)
        setattr(self, name, ms if old == 0.0 else 0.8 * old + 0.2 * ms)

    def lut_early(self) -> bool:
        """Linearise on the registration thread: it is the lighter stage without it."""
        return 0.0 < self.register_ms < self.sum_ms + self.warp_ms

    def early_rows(self, rows: int) -> int:
        """How many bottom rows of the warp the registration thread takes (a multiple of 16)."""
        if not self.two_threads or not self.warp_ms or not self.lut_early():
            return 0
        share = (self.sum_ms + self.warp_ms - self.register_ms - self.lut_ms) / (2.0 * self.warp_ms)
        share = min(share, self.MAX_EARLY)
        if share < self.MIN_BAND:
            return 0
        return int(share * rows) // 16 * 16


class IncrementalStacker:
    """Align each frame to the reference (the first good frame) and add it.

    Parameters
    ----------
    config : StackConfig
    observer : AlignedObserver, optional
        Told about each accepted aligned frame (used by the blur fill).
    """

    def __init__(self, config: StackConfig | None = None, observer: AlignedObserver | None = None,
                 calibration=None):
        self.config = config or StackConfig()
        self.observer = observer
        self.calibration = calibration  # calibrate.Calibration: applied to each raw frame first
        self._merge = None  # merge.RejectingMerge unless the merge is the plain mean
        self.merge_stats: dict = {"rule": "mean"}
        self.reports: list[FrameReport] = []
        self._aligner: Aligner | None = None
        self._aligners: dict[str, Aligner] = {}  # auto: one per model while the trial lasts
        self._seeds_by_model: dict[str, list[np.ndarray]] = {}
        self.model_used: str | None = None  # auto: the model chosen once the trial is over
        self.auto_trials: list[dict] = []
        self._acc: np.ndarray | None = None
        self._lin: np.ndarray | None = None
        self._lin_pool: list[np.ndarray] = []
        # Who linearises and warps how much (see StageBalance, _early_work).
        self.balance = StageBalance()
        self._warped: np.ndarray | None = None
        self._warped_pool: list[np.ndarray] = []
        self._matrices: list[np.ndarray] = []
        self._seeds: list[np.ndarray] = []
        self._shape: tuple[int, ...] | None = None
        self._ref_seq: int | None = None
        self._first_t: float | None = None
        self._exposure_total = 0.0
        self.factor = 1
        self._unit = 65535.0  # value of full scale in the aligned frames and accumulator
        self._ref_zero_fraction = 0.0
        self._subject: SubjectTracker | None = None  # align_to subject (None: the background)
        self._star_mode: bool | None = None  # undecided until the first good frame
        self._starreg: StarRegistrar | None = None
        self.segments: list[StackResult] = []  # stacks ended by a slew, oldest first

    # --- per frame ---------------------------------------------------------
    def add(self, frame: Frame) -> FrameReport:
        """Align and accumulate one frame; returns its report (accepted or why not)."""
        return self.commit(self.prepare(frame))

    def prepare(self, frame: Frame) -> Prepared:
        """Stage 1: judge the frame and register it to the reference (no full-size work).

        Call in frame order from one thread; :meth:`commit` may run on another, so that
        registration of frame k+1 overlaps the warp and sum of frame k (see ``TwoStage``).
        """
        t0 = time.perf_counter()
        rep = FrameReport(seq=frame.seq, t_start_s=frame.t_start_s, exposure_s=frame.exposure_s, accepted=False,
                          file=frame.metadata.get("file"))
        prep = Prepared(frame, rep, None, None, None, t0)
        if frame.metadata.get("corrupt"):
            return self._refuse(prep, "corrupt", f"damaged frame, not stacked ({frame.metadata['corrupt']})")
        if self.calibration is not None:  # in the camera's own domain: before any demosaic
            frame = prep.frame = self.calibration.apply(frame)
            if frame.metadata.get("calibration_error"):
                return self._refuse(prep, "calibration", frame.metadata["calibration_error"])
        if frame.pixel_format.layout.is_bayer:
            pixels = bayer_half(frame) if self.config.bayer == "half" else demosaic(frame)
        else:
            pixels = frame.pixels
        prep.pixels = pixels
        if self._shape is not None and pixels.shape != self._shape:
            return self._refuse(prep, "size_mismatch", f"frame is {pixels.shape}, the burst is {self._shape}")
        if self._aligner is None:
            self.factor = self.config.align_factor or default_align_factor(pixels.shape[:2])
            if self.config.align_to != BACKGROUND and not self.config.align_factor:
                # A subject is a small part of the frame: twice the working resolution keeps its rotation
                # (measured, 1080p pan: 0.1-0.3 px at the box's corners, against 0.2-0.7 px at 1/4).
                self.factor = max(1, self.factor // 2)
        h, w = pixels.shape[:2]
        if min(h // self.factor, w // self.factor) < MIN_SIDE_SMALL_PX:
            # Fewer rows or columns leave the gradient registration no points inside its border band.
            need = MIN_SIDE_SMALL_PX * self.factor
            return self._refuse(prep, "too_small", f"frames of {w}x{h} px are too small to register: at least "
                                f"{need} px a side are needed" + (" (or a smaller align_factor)" if self.factor > 1
                                                                  else ""))
        small = small_grey(pixels, self.factor)
        prep.small = small
        t1 = time.perf_counter()
        why = self._blank_or_saturated(small, frame.pixel_format.full_scale)
        stars = self._stars(pixels, small, frame, rep, why is not None)
        if stars is not None:  # a star field is mostly dark sky, "blank" by the contrast test: its stars judge it
            why = (why if why and why[0] != "blank" else None) or self._starreg.judge(stars)
        if why:
            return self._refuse(prep, *why)
        if self._aligner is None:
            self._start(pixels, small, frame)
            if stars is not None:
                self._starreg.reference = stars
            prep = self._as_reference(prep)
            if self._subject is not None and self._subject.aligner is not None:
                rep.subject = {"box_px": self._subject.info["box_px"], "inside": 1.0, "correlation": 1.0}
            return prep
        if stars is not None:
            return self._register_stars(prep, stars, small, time.perf_counter())
        try:
            if self._aligners:
                res = self._align_auto(small, rep)
            elif self._subject is not None:
                # The reference counts as the first seed: a subject moves from frame 1 on, so the second
                # frame's search already starts from the first's velocity.
                seeds = [np.eye(3)] + self._seeds if self._subject.aligner is not None else self._seeds
                res = self._subject.align(small, self._aligner, self._seed(seeds), rep, self._warp_small)
            else:
                res = self._aligner.align(small, self._seed(self._seeds))
        except AlignmentError as e:
            return self._refuse(prep, e.reason, e.detail)
        except (cv2.error, np.linalg.LinAlgError) as e:
            return self._refuse(prep, "divergence", str(e).strip().splitlines()[-1])
        rep.correlation, rep.iterations = res.correlation, res.iterations
        rep.shift_px, rep.rotation_deg = res.shift_px, res.rotation_deg
        rep.shift_xy_px = [round(res.shift_xy_px[0], 4), round(res.shift_xy_px[1], 4)]
        rep.model, rep.downweighted_fraction = res.model, round(res.downweighted_fraction, 4)
        rep.outlier_fraction = round(res.outlier_fraction, 4)
        rep.timings_ms["align"] = (time.perf_counter() - t1) * 1e3
        # A tracked subject may travel far: losing it (its box leaving the frame) is its limit.
        tracked = self._subject is not None and self._subject.aligner is not None
        # Judged at the corners too: a turn about the centre hardly moves it (measured: 8x8 frames shaken
        # 1.5 px were fitted turned by 177 degrees, the centre within the range, the corners 10.5 px off).
        reach = max(res.shift_px, self._corner_reach(res.matrix)) if not tracked else 0.0
        # A frame that matches nowhere (pure noise, another scene) is said so first: where its fit
        # ended, in range or not, means nothing then.
        if res.correlation < self.config.min_correlation:
            return self._refuse(prep, "low_correlation", f"aligned match {res.correlation:.3f} is below "
                                f"{self.config.min_correlation}")
        if reach > self._aligner.max_shift_px:
            return self._refuse(prep, "out_of_range", f"shift {res.shift_px:.1f} px (corners up to {reach:.1f} px, "
                                f"rotation {res.rotation_deg:.1f} deg) is beyond the search range "
                                f"{self._aligner.max_shift_px:.0f} px")
        if self._aligners:
            self._end_trial_frame(rep)
        else:
            self._seeds.append(res.seed)
        if self._subject is not None:
            self._subject.observe(small, self._small_matrix(res.matrix))
        prep.matrix = res.matrix
        self._early_work(prep)
        return prep

    def _corner_reach(self, matrix: np.ndarray) -> float:
        """How far the map moves the frame's farthest-moved corner (full-resolution px)."""
        corners = _frame_corners(self._shape)
        return float(np.sqrt(((project(matrix, corners) - corners[:2]) ** 2).sum(axis=0)).max())

    @staticmethod
    def _as_reference(prep: Prepared) -> Prepared:
        rep = prep.report
        rep.correlation, rep.iterations, rep.shift_px, rep.rotation_deg = 1.0, 0, 0.0, 0.0
        rep.shift_xy_px = [0.0, 0.0]
        prep.matrix = np.eye(3)[:2]
        return prep

    # --- star fields (starreg.py) -------------------------------------------------------
    def _stars(self, pixels: np.ndarray, small: np.ndarray, frame: Frame, rep: FrameReport, judged_bad: bool):
        """The frame's stars and quality figures on a star field (None: not a star field, or not
        decided yet: ``auto`` decides on the first frame that is a star field or passes the
        blank/saturated/corrupt checks, so a dark first frame, cap still on, decides nothing)."""
        cfg = self.config
        t = time.perf_counter()
        stars = None
        if self._star_mode is None and self._aligner is not None:
            # A reference was taken that is no star field (a dark with saturated hot pixels first): it
            # decided the path; the star path would have no reference stars to match.
            self._star_mode = False
        if self._star_mode is None:
            auto = cfg.stars == "auto" and cfg.align_to == BACKGROUND  # a tracked subject is no star field
            if cfg.stars == "on" or (auto and looks_like_stars(small, cfg.star_sigma)):
                reg = StarRegistrar(cfg.star_sigma, cfg.min_correlation, cfg.slew_frames, cfg.min_stars,
                                    cfg.max_fwhm_px)
                stars = reg.measure(pixels, frame, rep)
                if auto and len(stars) < MIN_FIELD_STARS:
                    # "Stars" on the small copy that do not hold at full resolution (a dark frame's hot
                    # pixels, the cap still on) decide nothing: else a daytime burst after it would be
                    # taken for stars and every frame refused.
                    rep.stars = rep.fwhm_px = rep.background = None
                    return None
                self._star_mode = True
                self._starreg = reg
            elif not judged_bad:
                self._star_mode = False
        if not self._star_mode:
            return None
        if stars is None:  # the deciding frame's were measured above
            stars = self._starreg.measure(pixels, frame, rep)
        rep.timings_ms["stars"] = (time.perf_counter() - t) * 1e3
        return stars

    def _register_stars(self, prep: Prepared, stars, small: np.ndarray, t1: float) -> Prepared:
        rep = prep.report
        out = self._starreg.register(stars, small, self._aligner, self._seed(self._seeds), self._aligner.max_shift_px)
        rep.timings_ms["align"] = (time.perf_counter() - t1) * 1e3
        if out.match is not None:
            rep.star_matches, rep.star_rms_px = out.match.matched, round(out.match.rms_px, 4)
        if out.result is not None:
            rep.correlation, rep.iterations = out.result.correlation, out.result.iterations
        if out.slew:
            # A new field: its reference is this frame. Only registration's state changes here;
            # the accumulator changes hands in commit, after the frames before this one are in.
            self._restart_registration(small, stars)
            prep.restart = True
            return self._as_reference(prep)
        if out.matrix is None:
            return self._refuse(prep, out.reason, out.detail)
        dx, dy, rot = shift_and_rotation(out.matrix, self._aligner.full_center)
        rep.shift_xy_px, rep.shift_px, rep.rotation_deg = [round(dx, 4), round(dy, 4)], math.hypot(dx, dy), rot
        rep.model, rep.registered_by = self._aligner.model, out.registered_by
        self._seeds.append(out.seed)
        prep.matrix = out.matrix
        self._early_work(prep)
        return prep

    def _restart_registration(self, small: np.ndarray, stars) -> None:
        cfg = self.config
        self._aligner = Aligner(small, self.factor, self._shape[:2], model=self._aligner.model,
                                max_shift_px=cfg.max_shift_px, robust=cfg.robust)
        self._seeds = []
        self._starreg.reference = stars
        self._ref_zero_fraction = float(np.mean(small == 0))

    def _close_segment(self, prep: Prepared) -> None:
        """Commit side of a slew: the stack so far becomes a finished segment, and a new one
        starts with this frame as its reference (the blur fill follows the first stack only)."""
        self.segments.append(self.finish())
        self.segments[-1].registration["ended_by"] = "slew"
        self._acc = np.zeros(self._shape, np.float32)
        if self._merge is not None:  # the rejection's extremes and sums start again with the new field
            cfg = self.config
            self._merge = make_merge(cfg.merge, self._shape, self._lin.dtype, cfg.merge_kappa, cfg.merge_high)
        self._matrices = []
        self._exposure_total = 0.0
        self.reports = []
        self._ref_seq = prep.frame.seq
        self._first_t = prep.frame.t_start_s
        self.observer = None
        prep.report.detail = (f"the field changed completely (a slew): a new stack starts here; the one before "
                              f"({self.segments[-1].accepted} frames) is segment {len(self.segments)}")

    @staticmethod
    def _seed(seeds: list[np.ndarray]) -> np.ndarray | None:
        if not seeds:
            return None
        if len(seeds) >= 2:  # constant-velocity guess; the estimate is still against the reference
            return seeds[-1] @ np.linalg.inv(seeds[-2]) @ seeds[-1]
        return seeds[-1]

    def _align_auto(self, small: np.ndarray, rep: FrameReport) -> AlignResult:
        """``auto`` while the trial lasts: every model, and this frame gets the simplest good enough."""
        cfg = self.config
        self._trial = {m: a.align(small, self._seed(self._seeds_by_model[m])) for m, a in self._aligners.items()}
        choice, stats = choose_model(self._trial, small, self._aligners[HOMOGRAPHY], self._shape[:2],
                                     cfg.auto_f_max, cfg.auto_tolerance_px)
        self._trial_record = {"seq": rep.seq, "chosen": choice, **stats}
        return self._trial[choice]

    def _end_trial_frame(self, rep: FrameReport) -> None:
        """An accepted trial frame: every model's chain goes on; after the last trial frame the most
        general model any of them needed is kept for the rest of the burst."""
        for m, seeds in self._seeds_by_model.items():
            seeds.append(self._trial[m].seed)
        self.auto_trials.append(self._trial_record)
        if len(self.auto_trials) >= self.config.auto_trial_frames:
            keep = max((t["chosen"] for t in self.auto_trials), key=MODELS.index)
            self._aligner, self._seeds, self.model_used = self._aligners[keep], self._seeds_by_model[keep], keep
            self._aligners, self._seeds_by_model = {}, {}
        self._trial = {}

    def _early_work(self, prep: Prepared) -> None:
        """The registration thread's share of the shared work (see ``StageBalance``): when it is
        the lighter stage, linearise, then warp the frame's bottom rows into a buffer of its own,
        so that ``commit`` warps only the rest. The choice follows the stages' own smoothed
        times, so it holds on any machine and size. Frames over 8 M values keep one linear
        buffer and one warped buffer, for memory; a float frame is linearised in commit."""
        t = time.perf_counter()
        bal = self.balance
        bal.record("register_ms", (t - prep.t0) * 1e3)
        f = prep.frame
        if self._unit == 1.0 or prep.pixels.size > 8_000_000 or not bal.lut_early():
            return
        if is_linear_u16(prep.pixels, f.pixel_format.bit_depth, f.encoding):
            lin = prep.pixels  # nothing to linearise; commit reads the frame as it is
        else:
            lin = prep.linear = linearize_u16(prep.pixels, f.pixel_format.bit_depth, f.encoding,
                                              out=_pop(self._lin_pool, prep.pixels.shape))
            t2 = time.perf_counter()
            bal.record("lut_ms", (t2 - t) * 1e3)
            t = t2
        rows = bal.early_rows(self._shape[0])
        if rows:
            prep.warped_from = self._shape[0] - rows
            prep.warped = _pop(self._warped_pool, self._shape)
            warp_rows(lin, prep.matrix, prep.warped, prep.warped_from)
            prep.report.timings_ms["early_warp"] = (time.perf_counter() - t) * 1e3

    def commit(self, prep: Prepared) -> FrameReport:
        """Stage 2: warp an accepted frame into the reference view and add it (or record the rejection)."""
        rep, frame = prep.report, prep.frame
        if prep.matrix is None:
            self.reports.append(rep)
            return rep
        if prep.restart:
            self._close_segment(prep)
        t2 = time.perf_counter()
        matrix = prep.matrix
        is_ref = rep.seq == self._ref_seq
        aligned, shared_ms = self._align_full(prep, is_ref)
        cv2.accumulate(aligned, self._acc)
        if self._merge is not None:
            self._merge.add(aligned)
        self._matrices.append(np.asarray(matrix, np.float64))
        rep.timings_ms["accumulate"] = (time.perf_counter() - t2) * 1e3
        rep.accepted = True
        rep.matrix = _rounded(matrix)
        self._exposure_total += frame.exposure_s
        if self.observer is not None:
            t3 = time.perf_counter()
            g = prep.small if is_ref else self._warp_small(prep.small, matrix)
            self.observer.observe(AlignedFrame(len(self._matrices) - 1,
                                               frame.t_start_s + frame.exposure_s / 2 - self._first_t,
                                               frame.exposure_s, aligned, self._unit, g, self.factor))
            rep.timings_ms["observe"] = (time.perf_counter() - t3) * 1e3
        if not is_ref:
            bal = self.balance
            bal.record("sum_ms", (time.perf_counter() - t2) * 1e3 - shared_ms)
        rep.timings_ms["total"] = (time.perf_counter() - prep.t0) * 1e3
        # Back to the pools for a later frame (observers copy what they keep).
        if prep.linear is not None:
            self._lin_pool.append(prep.linear)
            prep.linear = None
        if prep.warped is not None:
            self._warped_pool.append(prep.warped)
            prep.warped = None
        self.reports.append(rep)
        return rep

    def _refuse(self, prep: Prepared, reason: str, detail: str) -> Prepared:
        prep.report.reason, prep.report.detail = reason, detail
        prep.matrix = None
        return prep

    def _align_full(self, prep: Prepared, is_ref: bool) -> tuple[np.ndarray, float]:
        """Linearise (to uint16, or float32 for float input) and warp into the reference view
        what the registration thread has not; and the ms this thread spent on that shared work."""
        t = time.perf_counter()
        frame, pixels, bal = prep.frame, prep.pixels, self.balance
        if prep.linear is not None:
            lin = prep.linear
        elif prep.warped is not None:  # a linear 16-bit frame, warped in part already
            lin = pixels
        elif self._unit == 1.0:
            lin = linearize(pixels, frame.pixel_format.bit_depth, frame.encoding, out=self._lin)
        else:
            lin = linearize_u16(pixels, frame.pixel_format.bit_depth, frame.encoding, out=self._lin)
            bal.record("lut_ms", (time.perf_counter() - t) * 1e3)
        if is_ref:
            return lin, (time.perf_counter() - t) * 1e3
        t_warp = time.perf_counter()
        rows = prep.warped_from if prep.warped is not None else self._shape[0]
        out = prep.warped if prep.warped is not None else self._warped
        warp_rows(lin, prep.matrix, out, 0, rows)
        t_end = time.perf_counter()
        bal.record("warp_ms", (t_end - t_warp) * 1e3 * self._shape[0] / rows)
        return out, (t_end - t) * 1e3

    def _start(self, pixels: np.ndarray, small: np.ndarray, frame: Frame) -> None:
        self._shape = pixels.shape
        cfg = self.config
        mode, box = parse_align_to(cfg.align_to)
        if mode != BACKGROUND:
            self._start_subject(box, pixels, small)
        elif cfg.model == "auto":
            self._aligners = {m: Aligner(small, self.factor, pixels.shape[:2], model=m, max_shift_px=cfg.max_shift_px,
                                         robust=cfg.robust) for m in MODELS}
            self._seeds_by_model = {m: [] for m in MODELS}
            self._aligner = self._aligners[HOMOGRAPHY]  # for its search range until the trial ends
        else:
            self._aligner = Aligner(small, self.factor, pixels.shape[:2], model=cfg.model,
                                    max_shift_px=cfg.max_shift_px, robust=cfg.robust)
            self.model_used = cfg.model
        self._acc = np.zeros(pixels.shape, np.float32)
        # Aligned frames are linear uint16 (65535 = full scale) unless the input is float.
        dtype = np.float32 if pixels.dtype == np.float32 else np.uint16
        self._unit = 1.0 if dtype == np.float32 else 65535.0
        self._lin = np.empty(pixels.shape, dtype)
        self._warped = np.empty(pixels.shape, dtype)
        self._merge = make_merge(cfg.merge, pixels.shape, dtype, cfg.merge_kappa, cfg.merge_high)
        self._ref_seq = frame.seq
        self._first_t = frame.t_start_s
        self._ref_zero_fraction = float(np.mean(small == 0))
        if self._star_mode and cfg.model == "auto":  # a camera on a mount: the field moves rigidly
            self._aligners, self._seeds_by_model = {}, {}
            self._aligner = Aligner(small, self.factor, pixels.shape[:2], model=EUCLIDEAN,
                                    max_shift_px=cfg.max_shift_px, robust=cfg.robust)
            self.model_used = EUCLIDEAN

    def _start_subject(self, box: tuple | None, pixels: np.ndarray, small: np.ndarray) -> None:
        """Register to a subject: a background aligner (to find the subject), and the tracker. A
        small box fits euclidean or affine motion; auto and homography become euclidean there."""
        cfg = self.config
        model = cfg.model if cfg.model in (EUCLIDEAN, AFFINE) else EUCLIDEAN
        # The tracker first: it checks a given box, and a bad one must leave the stacker unstarted.
        self._subject = SubjectTracker(
            box, small, self.factor, pixels.shape[:2], min_correlation=cfg.min_correlation,
            detect_scale=max(1, round(default_align_factor(pixels.shape[:2]) / self.factor)),
            make_aligner=lambda **roi: Aligner(small, self.factor, pixels.shape[:2], model=model,
                                               max_shift_px=cfg.max_shift_px, robust=cfg.robust,
                                               retry_below=SUBJECT_RETRY_BELOW, **roi))
        self._aligner = Aligner(small, self.factor, pixels.shape[:2], model=model, max_shift_px=cfg.max_shift_px,
                                robust=cfg.robust)
        self.model_used = model

    def subject_region(self) -> tuple | None:
        """align_to subject: where the subject is in the result (full-resolution (x0, y0, x1, y1) and
        a soft mask), for the gap fill to leave alone; None otherwise (see subject.KeepSubject)."""
        return None if self._subject is None else self._subject.still_mask()

    def _warp_small(self, small: np.ndarray, matrix: np.ndarray) -> np.ndarray:
        m = self._small_matrix(matrix)
        if m.shape[0] == 3:
            return cv2.warpPerspective(small, m, (small.shape[1], small.shape[0]),
                                       flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        return cv2.warpAffine(small, m, (small.shape[1], small.shape[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)

    def _small_matrix(self, matrix: np.ndarray) -> np.ndarray:
        """The full-resolution map expressed on the working-scale grid (2x3, or 3x3 for a homography)."""
        f = self.factor
        s = np.array([[f, 0, (f - 1) / 2], [0, f, (f - 1) / 2], [0, 0, 1]])
        if matrix.shape[0] == 3:
            m = np.linalg.inv(s) @ matrix @ s
            return m / m[2, 2]
        m3 = np.vstack([matrix, [0, 0, 1]])
        return (np.linalg.inv(s) @ m3 @ s)[:2].astype(np.float32)

    def _blank_or_saturated(self, small: np.ndarray, full: float) -> tuple[str, str] | None:
        # OpenCV's reductions: one pass each over the working copy (numpy's took 0.25 ms at 1080p).
        n = small.size
        sat = cv2.countNonZero(cv2.compare(small, 0.98 * full, cv2.CMP_GE)) / n
        if sat > self.config.saturated_fraction:
            return "saturated", f"{sat:.0%} of the frame is clipped; shorten exposure_s or lower the gain"
        std = float(cv2.meanStdDev(small)[1][0, 0]) / full
        if std < self.config.blank_contrast:
            return "blank", f"no contrast (grey std {std:.2e} of full scale); lens cap on, or no light?"
        zero = (n - cv2.countNonZero(small)) / n
        if self._aligner is not None and zero > self._ref_zero_fraction + 0.2:
            return "corrupt", f"{zero:.0%} of the frame is exactly black (truncated transfer?)"
        return None

    # --- results -----------------------------------------------------------
    @property
    def star_field(self) -> bool:
        """Registered as a star field (see ``StackConfig.stars``)."""
        return bool(self._star_mode)

    @property
    def accepted(self) -> int:
        return len(self._matrices)

    @property
    def shape(self) -> tuple[int, ...] | None:
        return self._shape

    @property
    def matrices(self) -> list[np.ndarray]:
        return list(self._matrices)

    @property
    def integrated_exposure_s(self) -> float:
        """Sum of the accepted frames' exposures so far."""
        return self._exposure_total

    @property
    def unit(self) -> float:
        """Full scale in the aligned frames handed to the observer (65535 for uint16, 1.0 for float)."""
        return self._unit

    def running_mean(self) -> np.ndarray:
        """Cheap in-progress image for previews (borders not corrected)."""
        if self._acc is None:
            raise RuntimeError("no frame accepted yet")
        return self._acc * (self.config.gain / (self._unit * max(1, self.accepted)))

    def count_map(self) -> np.ndarray:
        """How many accepted frames cover each output pixel (exact for the affine and projective
        warps used: either maps the frame's rectangle to a convex quadrilateral in the output).

        Every frame covers the interior, so only the border band as wide as the largest corner
        displacement is rasterised, frame by frame; the rest is simply the frame count. (A quad's
        edges are straight, so their furthest point from the frame's edges is a corner.)"""
        h, w = self._shape[:2]
        quads, strips = self._border_strips()
        count = np.full((h, w), len(quads), np.uint16)
        for y0, y1, x0, x1 in strips:
            sub = np.zeros((y1 - y0, x1 - x0), np.uint16)
            mask = np.zeros_like(sub, dtype=np.uint8)
            for q in quads:
                mask[:] = 0
                cv2.fillConvexPoly(mask, np.round((q - [x0, y0]) * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
                cv2.add(sub, mask, dst=sub, dtype=cv2.CV_16U)
            count[y0:y1, x0:x1] = sub
        return count

    def _border_strips(self) -> tuple[list[np.ndarray], list[tuple[int, int, int, int]]]:
        """Each accepted frame's outline in the output (4x2 corners), and the border strips
        (y0, y1, x0, x1) outside which every frame covers every pixel whole."""
        h, w = self._shape[:2]
        corners = _frame_corners(self._shape)
        quads = [project(np.linalg.inv(m if m.shape[0] == 3 else np.vstack([m, [0, 0, 1]])), corners).T
                 for m in self._matrices]
        band = int(np.ceil(max((np.abs(q - corners[:2].T).max() for q in quads), default=0.0))) + 2
        if 2 * band >= min(h, w):
            return quads, [(0, h, 0, w)]
        return quads, [(0, band, 0, w), (h - band, h, 0, w), (band, h - band, 0, band), (band, h - band, w - band, w)]

    def coverage_map(self, count: np.ndarray) -> np.ndarray:
        """The frames' summed weight at each output pixel (float32): ``count`` inside, and in the
        border strips what the warp gave each pixel of each frame (a sample reaching past a frame's
        edge is bilinear with 0 there, so it holds only that share of the frame's value; ``count``
        counts whole frames only, and the mean divided by it came out too bright at the borders:
        measured up to 2.95x full scale in a corner). The warp of a full-scale frame, strip by
        strip, at close (``bench/bench_coverage.py``): the per-frame path is unchanged."""
        h, w = self._shape[:2]
        _, strips = self._border_strips()
        cover = count.astype(np.float32)
        # 8-bit: the share to 1/255 (a border pixel's brightness to 0.4 % of one frame's), at half the memory
        # of 16-bit and less time; a whole frame gives exactly 255.
        ones = np.full((h, w), 255, np.uint8)
        for y0, y1, x0, x1 in strips:
            acc = np.zeros((y1 - y0, x1 - x0), np.float32)
            got = np.empty((y1 - y0, x1 - x0), np.uint8)
            for m in self._matrices:
                # The same sampling as the frames' own warp, so the same weights.
                cv2.accumulate(warp_region(ones, m, got, x0, y0), acc)
            cover[y0:y1, x0:x1] = acc / np.float32(255.0)  # whole frames give exactly their count
        return cover

    def mean(self) -> tuple[np.ndarray, np.ndarray]:
        """Plain aligned mean in one frame's scale (times gain), and the count map."""
        if self._acc is None:
            raise RuntimeError("no frame was accepted: nothing to stack")
        count = self.count_map()
        cover = self.coverage_map(count)
        if self._merge is not None:
            img, self.merge_stats = self._merge.result(self._acc, count, self.config.gain / self._unit, self._unit,
                                                       cover)
            return img, count
        inv = cover
        # Pixels no frame covers whole stay 0, as the count map says (the gap fill and merge go by it).
        np.divide(self.config.gain / self._unit, inv, out=inv, where=count > 0)
        inv[count == 0] = 0.0
        img = self._acc * (inv[..., None] if self._acc.ndim == 3 else inv)
        return img, count

    def release(self) -> None:
        """Drop the working buffers (the result returned by finish() stays valid)."""
        self._acc = self._lin = self._warped = self._merge = None
        self._lin_pool.clear()
        self._warped_pool.clear()

    def finish(self) -> StackResult:
        """The plain aligned mean and the reports (image None if no frame was accepted)."""
        img, count = self.mean() if self.accepted else (None, None)
        reg = {"model": self.config.model, "model_used": self.model_used, "robust": self.config.robust}
        if self._star_mode:
            reg["stars"] = {"star_field": True, "reference_stars": len(self._starreg.reference or ()),
                            "by": {k: sum(1 for r in self.reports if r.registered_by == k)
                                   for k in ("stars", "stars+gradient", "gradient")}}
            if self.segments:
                reg["stars"]["segment"] = len(self.segments) + 1
        if self.auto_trials:
            reg["auto_trials"] = self.auto_trials
        if self._subject is not None:
            reg["align_to"], reg["subject"] = self.config.align_to, self._subject.summary()
        return StackResult(image=img, count=count, reports=self.reports, reference_seq=self._ref_seq,
                           integrated_exposure_s=self._exposure_total, gain=self.config.gain, registration=reg,
                           merge=dict(self.merge_stats),
                           calibration=self.calibration.record() if self.calibration is not None else None)


class TwoStage:
    """Runs :meth:`IncrementalStacker.prepare` (registration) on a helper thread, so that
    registration of the next frame overlaps the warp and sum of this one (2 cores; OpenCV and
    numpy release the GIL). Reports come back in frame order, on the caller's thread.

    :meth:`stream` is the one way in: it keeps one frame in flight, and whatever ends the
    stream (its end, an error in either stage, the caller stopping early) commits or drops
    what is in flight and stops the helper thread. A failing stage surfaces as
    :class:`~sssi_capture.frames.StageFailed` naming it.
    """

    def __init__(self, stacker: IncrementalStacker, abort: threading.Event | None = None, stop_grace_s: float = 2.0):
        self.stacker = stacker
        stacker.balance.two_threads = True
        # Once the exposure is stopping, a registration that has not returned within the grace is
        # given up on (its thread is left, and reported), so the stop is bounded whatever hangs.
        self._abort = abort or threading.Event()
        self._grace_s = stop_grace_s
        # Unbounded, but never holding more than the two frames in flight: stream() keeps count,
        # so neither thread can block the other on a full queue.
        self._in: queue.SimpleQueue = queue.SimpleQueue()
        self._out: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, name="sssi-align", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while True:
            fr = self._in.get()
            if fr is None or self._stop.is_set():
                return
            try:
                faults.check("registration")
                item = self.stacker.prepare(fr)
            except BaseException as e:  # handed to the committing thread, which raises it
                item = StageFailed("registration", e)
            self._out.put(item)

    def stream(self, frames: Iterable[Frame | None]) -> Iterator[FrameReport]:
        """Stack ``frames``, yielding each frame's report in order.

        ``None`` from ``frames`` means "nothing is waiting right now": the frame in flight is
        committed rather than held until the next one arrives (latency of the live view).
        """
        in_flight = 0
        try:
            for fr in frames:
                if fr is None:
                    if in_flight:
                        in_flight -= 1
                        yield self._commit_next()
                    continue
                self._in.put(fr)
                in_flight += 1
                if in_flight >= 2:
                    in_flight -= 1
                    yield self._commit_next()
            while in_flight:
                in_flight -= 1
                yield self._commit_next()
        finally:
            self._stop.set()  # no join here: a stage that hangs must not hold up the caller's stop
            self._in.put(None)

    def run(self, frames: Iterable[Frame]) -> list[FrameReport]:
        """Stack an iterable of frames; all reports, in order."""
        try:
            return list(self.stream(frames))
        finally:
            self.close()

    def _commit_next(self) -> FrameReport:
        stopping_since = None
        while True:
            try:
                item = self._out.get(timeout=0.1)  # a timeout, so Ctrl-C is seen on the main thread
                break
            except queue.Empty:
                if not self._thread.is_alive():
                    raise StageFailed("registration", RuntimeError("the registration thread ended")) from None
                if self._abort.is_set():
                    stopping_since = stopping_since or time.monotonic()
                    if time.monotonic() - stopping_since > self._grace_s:
                        raise StageFailed("registration", TimeoutError(
                            f"no answer {self._grace_s:g} s after the stop; the frame is given up")) from None
        if isinstance(item, StageFailed):
            raise item
        try:
            faults.check("warp_sum")
            return self.stacker.commit(item)
        except Exception as e:
            raise StageFailed("warp_sum", e) from e

    def close(self, timeout_s: float = 2.0) -> bool:
        """Stop the helper thread and wait for it (frames not yet registered are dropped); True once
        it has ended. :meth:`stream` only asks it to stop, so call this once the exposure is stopping."""
        self._stop.set()
        self._in.put(None)
        self._thread.join(timeout_s)
        return not self._thread.is_alive()
