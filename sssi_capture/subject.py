"""Subject-tracking pan (``align_to = "subject"``): register every frame to a moving subject
instead of the background, so that the subject stays sharp and the background streaks.

The subject is the given box in the reference frame (``subject:X,Y,W,H``, full-resolution
pixels), or the largest coherent moving region found on the first registered frame: that frame is
registered to the background as usual, the optical flow from the reference to it (both on the
small grey copies) marks what moves, and the pixels of the largest moving region that its median
motion explains better than the background's are the subject. From then on the registration uses
only the points inside the subject's box in the reference (``Aligner(roi_px=...)``). A given box is
narrowed the same way on that first frame: the moving region that covers most of it is the
subject, and the box inside its outline (within the given one) registers (kept only if that frame
registers to it; else the next frame looks again, up to ``OUTLINE_TRIES``). Each frame's
search starts from the previous frames' estimate (constant velocity), so the box is tracked
through the burst. A frame whose match in the box is poor, or whose box has left the frame, is
rejected as ``subject_lost``. The blur fill then sees the background as the moving content and
fills its gaps, which is what streaks it; the subject itself (the still part of its
neighbourhood) keeps the plain aligned sum (:class:`KeepSubject`).
"""
from __future__ import annotations

import math
from typing import Callable

import cv2
import numpy as np

from .align import Aligner, AlignmentError, AlignResult, NoRegistrationPoints, border_px, project
from .frames import FrameReport, InputRefused

#: The moving region: flow above this many working-scale px (1080p: 4 full px between frames).
MOTION_PX = 0.75
#: ... covering at least this share of the frame (smaller regions are noise or specks).
MIN_AREA = 0.002
#: A frame whose mapped subject box has less than this share inside the frame has lost it.
MIN_INSIDE = 0.9
#: The smallest box side, in working-scale px: fewer points cannot hold a registration.
MIN_BOX_SMALL_PX = 8
#: The subject's seeded coarsest fit is tried again from phase correlation (``Aligner(retry_below=)``)
#: only when its correlation is below this: the seed is the subject's own tracked motion, usually
#: right. Measured on 1080p pan and crossing bursts: the same corner errors to 1/1000 px as always
#: retrying, at half the registration's iterations (156 -> 78 per frame crossing); a 480x320 pan,
#: where a seed went astray (0.50), still recovers.
SUBJECT_RETRY_BELOW = 0.95
#: A given box's outline is looked for on the first frames after the reference until one is
#: accepted with it, or the answer is that nothing in the box moves; at most this many frames.
OUTLINE_TRIES = 3


def find_moving_region(ref_small: np.ndarray, aligned_small: np.ndarray,
                       valid: np.ndarray | None = None, near_box: np.ndarray | None = None) -> dict | None:
    """The largest coherent moving region between two registered grey copies (working scale).

    The optical flow finds what moves and its median motion; the flow is smooth across the
    subject's outline, so the subject itself is then the pixels that the subject's motion explains
    better than the background's (residuals compared over 5x5 blocks), filled to their convex hull.
    ``valid`` (bool) marks where ``aligned_small`` holds the frame (not the border the warp made up);
    ``near_box`` (bool), if given, picks the moving region that covers most of it (a given subject
    box) instead of the largest.

    Returns
    -------
    dict or None
        ``mask`` (bool, reference view), ``box`` (x, y, w, h, working px), ``area`` (share of the
        frame), ``flow`` (dx, dy: where the subject went, working px) and ``coherence`` (share of
        the moving region that moves with the subject); None if nothing moves.
    """
    hi = float(max(ref_small.max(), 1e-6))
    a = cv2.convertScaleAbs(ref_small, alpha=255.0 / hi)
    b = cv2.convertScaleAbs(aligned_small, alpha=255.0 / hi)
    flow = cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 3, 15, 3, 5, 1.2, 0)
    mag = cv2.magnitude(flow[..., 0], flow[..., 1])
    moving = (mag > MOTION_PX).astype(np.uint8)
    if valid is not None:  # the band the registration shifted in from outside the frame is no motion
        moving &= cv2.erode(valid.astype(np.uint8), np.ones((15, 15), np.uint8))
    moving = _clean(moving)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(moving, connectivity=8)
    if n < 2:
        return None
    if near_box is not None:
        overlap = np.bincount(labels[near_box], minlength=n)[1:]
        if not overlap.any():
            return None
        k = int(np.argmax(overlap)) + 1
    else:
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[k, cv2.CC_STAT_AREA] < MIN_AREA * moving.size:
        return None
    region = labels == k
    d = np.median(flow[region], axis=0)
    # Which motion explains each pixel better: the background's (none, after registration) or the subject's.
    shift = np.float32([[1, 0, d[0]], [0, 1, d[1]]])
    moved = cv2.warpAffine(aligned_small, shift, (ref_small.shape[1], ref_small.shape[0]),
                           flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    r_bg = cv2.blur(cv2.absdiff(ref_small, aligned_small), (5, 5))
    r_subject = cv2.blur(cv2.absdiff(ref_small, moved), (5, 5))
    noise = float(np.median(r_bg))
    near = cv2.dilate(region.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    subject = _clean(((r_bg > 2 * r_subject) & (r_bg > 3 * noise) & near).astype(np.uint8))
    # Every part of it (a weakly textured subject shows as pieces: its flat inside fits both motions).
    mask = region
    if np.count_nonzero(subject) >= max(64, 0.1 * np.count_nonzero(region)):
        ys, xs = np.nonzero(subject)
        hull = cv2.convexHull(np.stack([xs, ys], axis=1).astype(np.int32))
        filled = np.zeros(ref_small.shape, np.uint8)
        cv2.fillConvexPoly(filled, hull, 1)
        mask = cv2.erode(filled, np.ones((3, 3), np.uint8)).astype(bool)
    ys, xs = np.nonzero(mask)
    box = (int(xs.min()), int(ys.min()), int(np.ptp(xs)) + 1, int(np.ptp(ys)) + 1)
    return {"mask": mask, "box": box, "area": float(np.count_nonzero(mask)) / mask.size,
            "flow": (float(d[0]), float(d[1])),
            "coherence": float(np.count_nonzero(mask & region) / max(1, np.count_nonzero(region)))}


def _inner_box(mask: np.ndarray, fill: float = 0.8) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1): the mask's bounding box shrunk about its centroid, 5 % at a time, until at
    least ``fill`` of it is mask (a disc keeps a square a little larger than its inscribed one: the
    outline holds the fit of a weakly textured subject; measured, the inscribed square let a 1080p
    sprite's fit turn away by 20 degrees)."""
    ys, xs = np.nonzero(mask)
    cx, cy = float(xs.mean()), float(ys.mean())
    x0, y0, x1, y1 = float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)
    for _ in range(40):
        b = (int(round(x0)), int(round(y0)), int(round(x1)), int(round(y1)))
        if b[2] - b[0] < MIN_BOX_SMALL_PX or b[3] - b[1] < MIN_BOX_SMALL_PX:
            break
        if np.mean(mask[b[1]:b[3], b[0]:b[2]]) >= fill:
            return b
        x0, x1 = cx + 0.95 * (x0 - cx), cx + 0.95 * (x1 - cx)
        y0, y1 = cy + 0.95 * (y0 - cy), cy + 0.95 * (y1 - cy)
    return b


def _clean(mask_u8: np.ndarray) -> np.ndarray:
    """Specks off, small gaps closed."""
    m = cv2.morphologyEx(mask_u8, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    return cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))


class SubjectTracker:
    """Registers frames to the subject; owned by the stacker when ``align_to`` is not background.

    Parameters
    ----------
    box_px : (x, y, w, h) or None
        The subject's box in the reference frame (full-resolution px); None: find it.
    ref_small : ndarray
        The reference's grey working-scale copy.
    factor : int
        Full-resolution px per working px.
    full_shape : (h, w)
    make_aligner : callable
        ``make_aligner(roi_px=box)``: an :class:`~sssi_capture.align.Aligner` on the reference
        restricted to the box (the stacker's model and settings).
    min_correlation : float
        A match in the box below it: the subject is lost.
    detect_scale : int
        Find the subject on a copy this many times coarser than ``ref_small``.
    """

    def __init__(self, box_px: tuple[float, float, float, float] | None, ref_small: np.ndarray, factor: int,
                 full_shape: tuple[int, int], make_aligner: Callable[..., Aligner], min_correlation: float,
                 detect_scale: int = 1):
        self.ref_small = ref_small
        self.factor = factor
        self.full_shape = full_shape
        self._make = make_aligner
        self.min_correlation = min_correlation
        self.detect_scale = detect_scale  # the subject is found on a copy this much coarser
        self.aligner: Aligner | None = None
        self.background_only = False  # nothing moved: the burst stays registered to the background
        self.info: dict = {"source": "given" if box_px is not None else "detected"}
        # Running sums of the subject's neighbourhood in the subject's view (working scale), to tell
        # at close which of its pixels stayed still (the subject) and which moved (the background).
        self._crop: tuple[int, int, int, int] | None = None
        self._sum = self._sq = None
        self._n = 0
        # A given box looks for the subject's outline in it on the first frame after the reference
        # (again on the next, up to OUTLINE_TRIES, when that frame is rejected or its background
        # does not register).
        self._outline_pending = box_px is not None
        self._outline_tries = 0
        if box_px is not None:
            self._use_box(self._check_box(box_px))

    def _check_box(self, box: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        h, w = self.full_shape
        x, y, bw, bh = box
        if x + bw > w or y + bh > h:
            raise InputRefused(f"the subject box {_fmt(box)} reaches outside the first frame ({w}x{h}); give "
                             f"--align-to subject:X,Y,W,H with X + W <= {w} and Y + H <= {h}")
        if min(bw, bh) < MIN_BOX_SMALL_PX * self.factor:
            raise InputRefused(f"the subject box {_fmt(box)} is too small to register; give one at least "
                             f"{MIN_BOX_SMALL_PX * self.factor} px a side")
        # Registration leaves out a band along the frame's edge (align._Level's border): what of the box
        # lies inside it must hold a registration too (measured: 4x4 points of a 10x10 px corner box
        # drifted 8 px off over five frames, each accepted).
        f = self.factor
        hs, ws = self.ref_small.shape
        band = border_px(self.ref_small.shape)
        ix = min(ws - band, int((x + bw) // f)) - max(band, int(math.ceil(x / f)))
        iy = min(hs - band, int((y + bh) // f)) - max(band, int(math.ceil(y / f)))
        if min(ix, iy) < MIN_BOX_SMALL_PX:
            raise _at_the_edge(box, band * f, (band + MIN_BOX_SMALL_PX) * f)
        return box

    def _use_box(self, box: tuple[float, float, float, float], mask: np.ndarray | None = None) -> bool:
        """Track ``box`` (reference px); a found subject's ``mask`` (working scale) picks the points.
        False when that outline's box lies at the edge, where registration has no points."""
        self.box_px = box
        f = self.factor
        x, y, w, h = (v / f for v in box)
        hs, ws = self.ref_small.shape
        # The neighbourhood: the box and half its size around it (a detected box may hold part of the subject).
        self._crop = (max(0, int(x - w / 2)), max(0, int(y - h / 2)), min(ws, int(math.ceil(x + 1.5 * w))),
                      min(hs, int(math.ceil(y + 1.5 * h))))
        x0, y0, x1, y1 = self._crop
        ref = self.ref_small[y0:y1, x0:x1].astype(np.float32)
        self._sum, self._sq, self._n = ref.copy(), ref * ref, 1
        self.info["box_px"] = [round(v, 1) for v in box]
        if mask is not None:  # a found subject registers on the box inside its outline: no background in it
            return self._register_on(_inner_box(mask))
        else:
            try:
                self.aligner = self._make(roi_px=box)
            except NoRegistrationPoints:  # the box lies in the band along the edge
                band = border_px(self.ref_small.shape) * f
                raise _at_the_edge(box, band, band + 2 * f) from None
            return True

    def _register_on(self, small_box: tuple[int, int, int, int]) -> bool:
        """Registration on the working-scale box (x0, y0, x1, y1) only; the neighbourhood stays.
        False (nothing changed) when that box is in the band along the edge with no points."""
        f = self.factor
        x0, y0, x1, y1 = small_box
        try:
            aligner = self._make(roi_px=(x0 * f, y0 * f, (x1 - x0) * f, (y1 - y0) * f))
        except NoRegistrationPoints:  # the box lies in the band along the frame's edge
            return False
        self.info["registered_px"] = [x0 * f, y0 * f, (x1 - x0) * f, (y1 - y0) * f]
        self.aligner = aligner
        return True

    def align(self, small: np.ndarray, background: Aligner, seed: np.ndarray | None, rep: FrameReport,
              warp_small: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> AlignResult:
        """Register ``small`` to the subject (finding it first if not yet known).

        Raises
        ------
        AlignmentError
            ``subject_lost`` when the match in the box is poor or the box has left the frame.
        """
        if self.background_only:
            return background.align(small, seed)
        if self.aligner is None:
            bg = background.align(small, seed)
            if bg.correlation < self.min_correlation:
                # A stray frame (another scene, the view blocked): its "motion" is everything, so
                # nothing is detected from it; the stacker refuses it, and the next frame looks.
                return bg
            seed = self._detect(small, bg, rep.seq, warp_small)
            if seed is None:
                return bg
        elif self._outline_pending:
            return self._align_first_outline(small, background, seed, rep, warp_small)
        return self._track(small, seed, rep)

    def _align_first_outline(self, small: np.ndarray, background: Aligner, seed: np.ndarray | None,
                             rep: FrameReport, warp_small: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> AlignResult:
        """A given box's frame that looks for the outline. The outline is kept only if this frame
        registers to it: found on a frame that is then rejected (a stray frame, the subject
        occluded), it is dropped, the frame is registered on the whole box as before, and the next
        frame looks again; so does one whose background did not register."""
        self._outline_tries += 1
        self._outline_pending = False  # an unexpected error below ends the lookup (the frame is refused once)
        whole = (self.aligner, dict(self.info))
        narrowed, retry = self._outline_in_box(small, background, rep.seq, warp_small, seed)
        if self.aligner is not whole[0]:
            try:
                return self._track(small, narrowed, rep)
            except (AlignmentError, cv2.error, np.linalg.LinAlgError) as e:
                self.aligner, self.info = whole[0], whole[1]
                why = e.reason if isinstance(e, AlignmentError) else "divergence"
                self.info["outline"] = (f"the outline found on frame {rep.seq} was dropped: the frame was rejected "
                                        f"({why}); the whole box registers")
                retry = True
        self._outline_pending = retry and self._outline_tries < OUTLINE_TRIES
        return self._track(small, seed, rep)

    def _track(self, small: np.ndarray, seed: np.ndarray | None, rep: FrameReport) -> AlignResult:
        """Register ``small`` on the subject's box from ``seed``; ``subject_lost`` when poor."""
        res = self.aligner.align(small, seed)
        inside, bbox = self._box_in_frame(res.matrix)
        rep.subject = {"box_px": bbox, "inside": round(inside, 3), "correlation": round(res.correlation, 4)}
        if inside < MIN_INSIDE:
            raise AlignmentError("subject_lost", f"the subject's box has left the frame ({inside:.0%} of it inside)")
        if res.correlation < self.min_correlation:
            raise AlignmentError("subject_lost", f"the subject's match in its box is {res.correlation:.3f}, below "
                                 f"min_correlation {self.min_correlation} (occluded, turned, or out of focus?)")
        return res

    def _moving_region(self, small: np.ndarray, bg: AlignResult,
                       warp_small: Callable[[np.ndarray, np.ndarray], np.ndarray],
                       near_box: np.ndarray | None = None) -> dict | None:
        """:func:`find_moving_region` between the reference and ``small`` registered to the background
        (``bg``), on the detection copy; the mask, box and flow come back at the working scale."""
        ref, other = self.ref_small, warp_small(small, bg.matrix)
        marker = np.ones(small.shape, np.float32)  # a zero rim, so that the warp's made-up border reads 0
        marker[0, :] = marker[-1, :] = marker[:, 0] = marker[:, -1] = 0
        valid = warp_small(marker, bg.matrix) > 0.99
        k = self.detect_scale
        if k > 1:  # the flow's window fits the usual working scale: detect there
            size = (ref.shape[1] // k, ref.shape[0] // k)

            def down(a: np.ndarray) -> np.ndarray:
                return cv2.resize(a[:size[1] * k, :size[0] * k].astype(np.uint8), size,
                                  interpolation=cv2.INTER_NEAREST).astype(bool)
            ref = cv2.resize(ref[:size[1] * k, :size[0] * k], size, interpolation=cv2.INTER_AREA)
            other = cv2.resize(other[:size[1] * k, :size[0] * k], size, interpolation=cv2.INTER_AREA)
            valid = down(valid)
            near_box = None if near_box is None else down(near_box)
        found = find_moving_region(ref, other, valid, near_box)
        if found is not None and k > 1:
            mask = np.zeros(self.ref_small.shape, bool)
            up = cv2.resize(found["mask"].astype(np.uint8), (size[0] * k, size[1] * k), interpolation=cv2.INTER_NEAREST)
            mask[:up.shape[0], :up.shape[1]] = up.astype(bool)
            found.update(mask=mask, box=tuple(v * k for v in found["box"]), flow=tuple(v * k for v in found["flow"]))
        return found

    def _detect(self, small: np.ndarray, bg: AlignResult, seq: int,
                warp_small: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray | None:
        """Find the subject from this frame, registered to the background; the seed for its subject
        registration (background map then the subject's flow), or None: nothing moves."""
        found = self._moving_region(small, bg, warp_small)
        self.info["detected_on_seq"] = seq
        if found is None:
            self.background_only = True
            self.info["fallback"] = "nothing moves between the first two frames: registered to the background"
            return None
        f = self.factor
        x, y, w, h = found["box"]
        if min(w, h) < MIN_BOX_SMALL_PX:
            self.background_only = True
            self.info["fallback"] = (f"the moving region found ({w * f}x{h * f} px) is too small to register: "
                                     "registered to the background; give --align-to subject:X,Y,W,H")
            return None
        self.info.update(area=round(found["area"], 4), coherence=round(found["coherence"], 3),
                         flow_px=[round(found["flow"][0] * f, 2), round(found["flow"][1] * f, 2)])
        # False: the outline's box lies in the band along the edge that registration leaves out.
        if not self._use_box((x * f, y * f, w * f, h * f), found["mask"]):
            self._crop = None
            self.background_only = True
            self.info["fallback"] = ("the moving region found lies at the frame's edge, where registration has no "
                                     "points: registered to the background; give --align-to subject:X,Y,W,H")
            return None
        return self._subject_seed(bg, found)

    def _outline_in_box(self, small: np.ndarray, background: Aligner, seq: int,
                        warp_small: Callable[[np.ndarray, np.ndarray], np.ndarray],
                        seed: np.ndarray | None) -> tuple[np.ndarray | None, bool]:
        """A given box, on the first frame after the reference: what in it moves against the background
        is the subject, and only the box inside its outline registers from then on, as for a found
        subject. The box's corners are mostly background, which a robust fit must weigh down again
        on every frame. Measured on 24 bursts (960x540 and 1080p, crossing and panning, 6 seeds
        each), whole box -> outline: 1080p crossing 103 -> 66 iterations a frame and mean corner
        error 0.43 -> 0.34 px (and one burst the whole box lost), panning 38 -> 32.5 and 0.26 ->
        0.17 px; 960x540 crossing 74 -> 71 and 0.28 -> 0.18 px, panning 30 -> 29 and 0.14 -> 0.12 px.
        If nothing in the box moves against the background (a still subject, a piece of the
        background) or too little of it, the whole box stays, with the seed given.

        Returns the seed and whether a later frame should look again (this one's background did
        not register, so it could not tell)."""
        f = self.factor
        x, y, w, h = self.box_px
        bx0, by0, bx1, by1 = int(math.ceil(x / f)), int(math.ceil(y / f)), int((x + w) // f), int((y + h) // f)
        box = np.zeros(self.ref_small.shape, bool)
        box[by0:by1, bx0:bx1] = True
        try:
            bg = background.align(small, None)
        except (AlignmentError, cv2.error, np.linalg.LinAlgError) as e:  # the background did not register:
            # the box as given (this registration is only for the outline; the frame needs it not)
            why = e.reason if isinstance(e, AlignmentError) else f"{type(e).__name__}: {str(e).strip()[-80:]}"
            self.info["outline"] = f"not looked for: the background did not register ({why})"
            return seed, True
        if bg.correlation < self.min_correlation:  # nor does a poor match tell what moves against it
            self.info["outline"] = (f"not looked for: the background did not register (match {bg.correlation:.3f} "
                                    f"below min_correlation {self.min_correlation})")
            return seed, True
        found = self._moving_region(small, bg, warp_small, near_box=box)
        if found is None:
            self.info["outline"] = "nothing in the box moves against the background: the whole box registers"
            return seed, False
        # The outline's inner box, kept inside the given box: a larger moving thing (the person whose
        # face was boxed) is not what was asked for.
        x0, y0, x1, y1 = _inner_box(found["mask"])
        x0, y0, x1, y1 = max(x0, bx0), max(y0, by0), min(x1, bx1), min(y1, by1)
        if min(x1 - x0, y1 - y0) < MIN_BOX_SMALL_PX:
            self.info["outline"] = "the moving part of the box is too small to register alone: the whole box registers"
            return seed, False
        if not self._register_on((x0, y0, x1, y1)):  # the same box, so the same neighbourhood: its frames stand
            self.info["outline"] = ("the moving part of the box lies at the frame's edge, where registration has no "
                                    "points: the whole box registers")
            return seed, False
        self.info["outline_found_on_seq"] = seq
        self.info.pop("outline", None)  # an earlier frame's "not looked for"
        return self._subject_seed(bg, found), False

    @staticmethod
    def _subject_seed(bg: AlignResult, found: dict) -> np.ndarray:
        """Reference -> the background's view of the frame, after the subject's own motion."""
        t = np.eye(3)
        t[:2, 2] = found["flow"]
        return bg.seed @ t

    def observe(self, small: np.ndarray, small_matrix: np.ndarray) -> None:
        """Add an accepted frame's subject neighbourhood, in the subject's view (its working-scale grey
        copy and the working-scale map), to the running sums. Costs one warp of the neighbourhood."""
        if self._crop is None:
            return
        x0, y0, x1, y1 = self._crop
        shift = np.eye(3)
        shift[:2, 2] = [x0, y0]
        m = (np.vstack([small_matrix, [0, 0, 1]]) if small_matrix.shape[0] == 2 else small_matrix) @ shift
        g = cv2.warpAffine(small, m[:2].astype(np.float32), (x1 - x0, y1 - y0),
                           flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        cv2.accumulate(g, self._sum)
        cv2.accumulateSquare(g, self._sq)
        self._n += 1

    def still_mask(self) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
        """Where the subject is, at full resolution: (x0, y0, x1, y1) and a soft mask (float32, 1 = the
        subject) over it: the still part of its neighbourhood (temporal spread below the Otsu split
        of the spreads), the part holding the box's centre, filled to its convex hull. None with
        fewer than three frames, or when nothing in the neighbourhood moved (nothing to protect)."""
        if self._crop is None or self._n < 3:
            return None
        mean = self._sum / self._n
        std = np.sqrt(np.maximum(self._sq / self._n - mean * mean, 0))
        hi = float(np.percentile(std, 99)) + 1e-6
        u8 = cv2.convertScaleAbs(std, alpha=255.0 / hi)
        _, still = cv2.threshold(u8, 0, 1, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
        if np.count_nonzero(still) > 0.95 * still.size:
            return None
        still = _clean(still)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(still, connectivity=8)
        x0, y0, x1, y1 = self._crop
        f = self.factor
        bx, by, bw, bh = (v / f for v in self.box_px)
        cy = min(labels.shape[0] - 1, max(0, int(by + bh / 2 - y0)))
        cx = min(labels.shape[1] - 1, max(0, int(bx + bw / 2 - x0)))
        c = labels[cy, cx]
        if c == 0:  # the centre fell on a moving pixel: the largest still part inside the box instead
            inside = labels[int(by - y0):int(by + bh - y0) + 1, int(bx - x0):int(bx + bw - x0) + 1]
            counts = np.bincount(inside.ravel(), minlength=n)
            counts[0] = 0
            c = int(np.argmax(counts))
            if c == 0:
                return None
        ys, xs = np.nonzero(labels == c)
        filled = np.zeros(still.shape, np.uint8)
        cv2.fillConvexPoly(filled, cv2.convexHull(np.stack([xs, ys], axis=1).astype(np.int32)), 1)
        # The hull closes the subject's own specks (highlights, edges a little off), not a mover inside
        # it: moving blobs in the hull as large as a moving region (MIN_AREA of the frame) go to the fill.
        inside = filled & (labels != c).astype(np.uint8)
        n_in, lab_in, st_in, _ = cv2.connectedComponentsWithStats(inside, connectivity=8)
        big = np.flatnonzero(st_in[1:, cv2.CC_STAT_AREA] >= MIN_AREA * self.ref_small.size) + 1
        if big.size:
            filled[np.isin(lab_in, big)] = 0
        filled = cv2.erode(filled, np.ones((3, 3), np.uint8))
        hf, wf = self.full_shape
        full = (x0 * f, y0 * f, min(wf, x1 * f), min(hf, y1 * f))
        soft = cv2.resize(filled.astype(np.float32), ((x1 - x0) * f, (y1 - y0) * f),
                          interpolation=cv2.INTER_LINEAR)[:full[3] - full[1], :full[2] - full[0]]
        soft = cv2.GaussianBlur(soft, (0, 0), max(1.0, f / 2))  # a soft seam between the kept and the filled
        return full, soft

    def _box_in_frame(self, matrix: np.ndarray) -> tuple[float, list[float]]:
        """Share of the subject's box, mapped into the frame, that lies inside it; and its bounding box."""
        x, y, w, h = self.box_px
        pts = np.array([[x, y, 1], [x + w, y, 1], [x + w, y + h, 1], [x, y + h, 1]], float).T
        q = project(matrix, pts).T
        hf, wf = self.full_shape
        area = abs(cv2.contourArea(q.astype(np.float32)))
        clipped, _ = cv2.intersectConvexConvex(q.astype(np.float32),
                                               np.array([[0, 0], [wf, 0], [wf, hf], [0, hf]], np.float32))
        x0, y0 = q.min(axis=0)
        x1, y1 = q.max(axis=0)
        return (float(clipped) / area if area > 0 else 0.0), [round(float(v), 1) for v in (x0, y0, x1 - x0, y1 - y0)]

    def summary(self) -> dict:
        """What the sidecar records about the subject."""
        return dict(self.info)


def _at_the_edge(box, band_px: int, reach_px: int) -> InputRefused:
    """The refusal of a subject box in the band along the frame's edge that registration leaves out."""
    return InputRefused(f"the subject box {_fmt(box)} lies too close to the frame's edge to register "
                      f"(registration leaves out the outer {band_px} px of the first frame); give "
                      f"--align-to subject:X,Y,W,H reaching at least {reach_px} px inside the frame")


def _fmt(box: tuple[float, ...]) -> str:
    return ",".join(f"{v:g}" for v in box)


class KeepSubject:
    """The plain aligned sum inside the subject, kept through the gap fill: the subject is what the
    frames were registered to, so it has no gaps to fill, and the fill's flow (smooth across its
    outline, where the background streams past) would only soften it.

    Take it before the fill (which may change the plain image in place); :meth:`apply` after.
    """

    def __init__(self, plain: np.ndarray, region: tuple[tuple[int, int, int, int], np.ndarray]):
        (self.x0, self.y0, self.x1, self.y1), self.alpha = region
        self.plain = plain[self.y0:self.y1, self.x0:self.x1].copy()
        if self.plain.ndim == 3:
            self.alpha = self.alpha[..., None]

    def apply(self, image: np.ndarray) -> np.ndarray:
        """``image`` with the subject's plain sum blended back in (in place)."""
        roi = image[self.y0:self.y1, self.x0:self.x1]
        roi += self.alpha * (self.plain - roi)
        return image
