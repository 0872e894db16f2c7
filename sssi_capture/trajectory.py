"""Curved trajectories for the blur fill: a moving region that turns (a wheel, a rotation stage)
is rendered along arcs instead of straight lines.

A straight-line in-between puts a point that turns by an angle theta per gap on the chord, a
factor cos(theta/2) inside its circle, and dense flow on a fast-turning body is often wrong
where it turns most (the forward-backward check then drops those pixels to the cross-fade,
which shows as copies). Here the region's flow is fitted, robustly, with a similarity (a
rotation about a fitted centre, with a scale); where the model explains the pixels at least
as well as the flow does, the in-betweens follow the model's fractional power, i.e. arcs about
the centre. The rotation centre is checked against the previous gap's fit: a rigid body turns
about a fixed axis, so two gaps (three frames) agreeing on the centre is the evidence that
makes the model trusted; the centre is then their average.

All coordinates here are the region's flow-scale pixels unless a name says ``_full``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Rotation:
    """A similarity A -> B about a fixed point: x_B = c + s R(theta) (x_A - c)."""

    centre: np.ndarray  # (x, y), flow-scale region pixels
    angle_rad: float  # turn over the whole gap, A -> B
    log_scale: float
    inlier_share: float
    rms_px: float  # inliers' residual, flow-scale px
    frames: int = 2  # 3 once the previous gap agrees on the centre

    def points_at(self, grid: np.ndarray, tau: float) -> np.ndarray:
        """Where the points ``grid`` (h, w, 2) of A are at fraction ``tau`` of the gap (any real
        tau: negative goes back in time)."""
        a = tau * self.angle_rad
        s = math.exp(tau * self.log_scale)
        c, si = s * math.cos(a), s * math.sin(a)
        m = np.array([[c, -si, 0.0], [si, c, 0.0]], np.float32)
        m[:, 2] = self.centre - m[:, :2] @ self.centre
        return cv2.transform(grid.reshape(-1, 1, 2), m).reshape(grid.shape)


def fit_rotation(fa: np.ndarray, fb: np.ndarray, trust_a: np.ndarray, trust_b: np.ndarray, still_px: float,
                 tol_px: float, min_angle_deg: float, min_share: float = 0.5, max_points: int = 4000,
                 seed: int = 0) -> Rotation | None:
    """Robust similarity fit to a region's trusted moving flow, both ways (A -> B and B -> A,
    the latter inverted). None unless it is a real turn: at least ``min_angle_deg``, scale within
    10 %, and at least half of the moving, trusted vectors within ``tol_px`` of it.

    Parameters
    ----------
    fa, fb : (h, w, 2) float32 flows A -> B and B -> A (flow-scale px).
    trust_a, trust_b : (h, w) forward-backward consistency in [0, 1].
    still_px : motion below this is background and not fitted.
    tol_px : RANSAC inlier distance.
    min_angle_deg : a smaller turn is left to the straight-line fill (the chord is then the arc).
    """
    h, w = fa.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    grid = np.dstack([xx, yy])
    sel_a = (np.hypot(fa[..., 0], fa[..., 1]) >= still_px) & (trust_a > 0.5)
    sel_b = (np.hypot(fb[..., 0], fb[..., 1]) >= still_px) & (trust_b > 0.5)
    src = np.concatenate([grid[sel_a], grid[sel_b] + fb[sel_b]])
    dst = np.concatenate([grid[sel_a] + fa[sel_a], grid[sel_b]])
    if len(src) < 30:
        return None
    if len(src) > max_points:  # a few thousand vectors fix four parameters; keep the fit cheap
        keep = np.random.default_rng(seed).choice(len(src), max_points, replace=False)
        src, dst = src[keep], dst[keep]
    m, inl = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=tol_px,
                                         maxIters=500, confidence=0.99)
    if m is None or inl is None:
        return None
    inl = inl.ravel().astype(bool)
    share = float(inl.mean())
    a = m[:, :2]
    angle = math.atan2(a[1, 0], a[0, 0])
    scale = math.hypot(a[0, 0], a[1, 0])
    if share < min_share or abs(math.degrees(angle)) < min_angle_deg or not 0.9 <= scale <= 1.1:
        return None
    try:
        centre = np.linalg.solve(np.eye(2) - a, m[:, 2])
    except np.linalg.LinAlgError:
        return None
    res = cv2.transform(src[inl].reshape(-1, 1, 2), m).reshape(-1, 2) - dst[inl]
    return Rotation(centre.astype(np.float32), angle, math.log(scale), share,
                    float(np.sqrt(np.mean(np.sum(res * res, axis=1)))))


def refine_angle(sa: np.ndarray, sb: np.ndarray, rot: Rotation, grid: np.ndarray, where: np.ndarray,
                 factors: np.ndarray = np.linspace(0.8, 1.4, 13)) -> float:
    """The turn that best maps A onto B photometrically over ``where`` (the moving pixels), tried
    at ``factors`` times the fitted one, centre fixed; sets and returns it. Dense flow on a
    turning body underestimates the turn (its patches are matched as if they translated): here
    by 10-20 % at 9-14 degrees per gap."""
    if not where.any():
        return rot.angle_rad
    base = rot.angle_rad
    best, best_err = base, math.inf
    a32 = sa.astype(np.float32)
    for f in factors:
        rot.angle_rad = float(base * f)
        warped = cv2.remap(sb, rot.points_at(grid, 1.0), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        err = float(np.mean(np.abs(warped[where].astype(np.float32) - a32[where])))
        if err < best_err:
            best, best_err = rot.angle_rad, err
    rot.angle_rad = best
    return best


def membership(sa: np.ndarray, sb: np.ndarray, fa: np.ndarray, fb: np.ndarray, rot: Rotation,
               grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Soft masks (float32, [0, 1]) of the pixels of A and of B that move with ``rot``: where the
    model maps the frame onto the other at least as well as the dense flow does (or within the
    noise). Photometric, so it also claims the body's pixels whose flow was wrong."""
    def err(x: np.ndarray, y: np.ndarray, at: np.ndarray) -> np.ndarray:
        d = cv2.absdiff(x, cv2.remap(y, at, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
        return cv2.GaussianBlur(d.astype(np.float32), (5, 5), 0)

    e_model_a = err(sa, sb, rot.points_at(grid, 1.0))
    e_flow_a = err(sa, sb, grid + fa)
    e_model_b = err(sb, sa, rot.points_at(grid, -1.0))
    e_flow_b = err(sb, sa, grid + fb)
    noise = max(3.0, 1.5 * float(np.median(np.minimum(e_flow_a, e_model_a))))
    out = []
    for em, ef in ((e_model_a, e_flow_a), (e_model_b, e_flow_b)):
        m = (em <= np.maximum(ef, noise)).astype(np.float32)
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))  # lone pixels are chance
        out.append(cv2.GaussianBlur(m, (0, 0), 1.0))
    return out[0], out[1]


def to_full(rot: Rotation, box: tuple[int, int, int, int], shape_s: tuple[int, int]) -> np.ndarray:
    """The rotation centre in full-resolution image pixels (``box`` = y0, y1, x0, x1)."""
    y0, y1, x0, x1 = box
    hs, ws = shape_s
    return np.array([(rot.centre[0] + 0.5) * (x1 - x0) / ws - 0.5 + x0,
                     (rot.centre[1] + 0.5) * (y1 - y0) / hs - 0.5 + y0])


def from_full(c_full: np.ndarray, box: tuple[int, int, int, int], shape_s: tuple[int, int]) -> np.ndarray:
    """Inverse of :func:`to_full`."""
    y0, y1, x0, x1 = box
    hs, ws = shape_s
    return np.array([(c_full[0] - x0 + 0.5) * ws / (x1 - x0) - 0.5,
                     (c_full[1] - y0 + 0.5) * hs / (y1 - y0) - 0.5], np.float32)
