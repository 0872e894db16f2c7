"""The registration's per-iteration shortcuts (issue #17) against the plain formulas they replace.

Each shortcut must give the same numbers as the straightforward numpy it stands for, to the last
bit where the operations are the same ones (the robust path's 8-bit weights turn a last-bit change
into a visibly different fit), so each is checked against that formula written out here.
"""
import math

import cv2
import numpy as np
import pytest

from sssi_capture import align as A
from sssi_capture.sim.scene import Scene, SimConfig


@pytest.fixture(scope="module")
def pair():
    """A reference and a shaken frame at the working scale (non-square, so x and y differ)."""
    sc = Scene(SimConfig(width=640, height=400, n_frames=3, shake_px=6, shake_deg=0.4, seed=5))
    ref = A.small_grey(sc.fast_frame(0).pixels, 2)
    img = A.small_grey(sc.fast_frame(2).pixels, 2)
    return ref, img


def _eye_centered_to_pixels(m, center):
    t = np.eye(3)
    t[:2, 2] = center
    ti = np.eye(3)
    ti[:2, 2] = -center
    return t @ m @ ti


def _matrix_corners_inside(lvl, mp):
    """The bounding-box test as matrix products (the code before the shortcut)."""
    inside = mp[:2] @ lvl.bbox
    if lvl.projective:
        wz = mp[2] @ lvl.bbox
        if wz.min() <= 0:
            return False
        inside = inside / wz
    return bool(inside.min() >= 0 and inside[0].max() <= lvl.shape[1] - 1 and inside[1].max() <= lvl.shape[0] - 1)


def _eye_delta(dp, model, persp_scale):
    m = np.eye(3)
    if model == A.EUCLIDEAN:
        c, s = math.cos(dp[2]), math.sin(dp[2])
        m[:2, :2] = [[c, -s], [s, c]]
        m[:2, 2] = dp[:2]
    else:
        m[0, :] = [1 + dp[2], dp[3], dp[0]]
        m[1, :] = [dp[4], 1 + dp[5], dp[1]]
        if model == A.HOMOGRAPHY:
            m[2, :2] = dp[6] / persp_scale, dp[7] / persp_scale
    return m


@pytest.mark.parametrize("model", A.MODELS)
def test_corners_inside_agrees_with_the_matrix_test(pair, model):
    ref, _ = pair
    lvl = A.Aligner(ref, 1, ref.shape, model=model, levels=0).levels[0]
    rng = np.random.default_rng(1)
    h, w = lvl.shape
    b = (lvl.bbox[0].min(), lvl.bbox[1].min(), w - 1 - lvl.bbox[0].max(), h - 1 - lvl.bbox[1].max())
    answers = []
    for _ in range(400):
        m = np.eye(3)
        # Shifts around the border band's width each way, so that every side goes in and out.
        m[0, 2] = rng.uniform(-1.5, 1.5) * max(b[0], b[2])
        m[1, 2] = rng.uniform(-1.5, 1.5) * max(b[1], b[3])
        m[:2, :2] += rng.normal(0, 2e-3, (2, 2))
        if model == A.HOMOGRAPHY:
            m[2, :2] = rng.normal(0, 2e-5, 2)
        mp = _eye_centered_to_pixels(m, lvl.center)
        got = lvl.corners_inside(mp)
        assert got == _matrix_corners_inside(lvl, mp), (m, got)
        answers.append(got)
    assert 0.2 < np.mean(answers) < 0.8  # both answers were asked for
    bad = np.eye(3)
    bad[0, 2] = np.nan
    assert not lvl.corners_inside(bad)
    if model == A.HOMOGRAPHY:
        behind = np.eye(3)
        behind[2, 2] = -1.0  # every point behind the camera
        assert not lvl.corners_inside(behind) and not _matrix_corners_inside(lvl, behind)


def test_level_centre_shift_is_the_eye_product_bit_for_bit(pair):
    ref, _ = pair
    lvl = A.Aligner(ref, 1, ref.shape, levels=0).levels[0]
    rng = np.random.default_rng(2)
    for _ in range(50):
        m = np.eye(3) + rng.normal(0, 0.01, (3, 3)) * [[1, 1, 300], [1, 1, 300], [1e-3, 1e-3, 0]]
        assert np.array_equal(lvl.to_pixels(m), _eye_centered_to_pixels(m, lvl.center))


@pytest.mark.parametrize("model", A.MODELS)
def test_delta_matrix_is_the_eye_built_one_bit_for_bit(model):
    rng = np.random.default_rng(3)
    for _ in range(50):
        dp = rng.normal(0, 0.05, A.N_PARAMS[model]).tolist()
        assert np.array_equal(A._delta_matrix(dp, model, 240.0), _eye_delta(np.array(dp), model, 240.0))


def test_ridged_hessian_is_the_old_solve():
    rng = np.random.default_rng(4)
    for k in (3, 6, 8):
        a = rng.normal(size=(50, k))
        hess = a.T @ a
        g = rng.normal(size=k).astype(np.float32)
        ridge = 1e-6 * float(np.trace(hess)) / k + 1e-12
        want = np.linalg.solve(hess + ridge * np.eye(k), g.astype(np.float64))
        assert np.array_equal(np.array(A.Aligner._solve(A._ridged(hess), g)), want)


def _normalised_residual(lvl, img, m, w=None):
    """The photometrically normalised residual at ``m`` and its match, in float64 from scratch."""
    v = lvl.sample(img, lvl.to_pixels(m)).astype(np.float64)
    ref = lvl.ref.astype(np.float64)
    ok = ~np.isnan(v)
    w = np.where(ok, 1.0 if w is None else w.astype(np.float64), 0.0)
    v = np.where(ok, v, 0.0)
    ws = w.sum()
    rmu, mu = (w * ref).sum() / ws, (w * v).sum() / ws
    rsig = math.sqrt((w * ref * ref).sum() / ws - rmu * rmu)
    sig = math.sqrt((w * v * v).sum() / ws - mu * mu)
    err = (v - mu) * (rsig / sig) + rmu - ref
    return 1.0 - (w * err * err).sum() / ws / (2 * rsig * rsig)


@pytest.mark.parametrize("shift", [(1.5, -0.8), (9.0, 4.0)])  # (9, 4): some points leave the frame
def test_plain_fit_reports_the_last_residuals_match(pair, shift):
    """The match is taken once, after the loop: it must still be that of the last residual (the
    one sampled at the matrix before the last update), also with points outside the frame."""
    ref, img = pair
    al = A.Aligner(ref, 1, ref.shape, levels=0)
    lvl = al.levels[0]
    m0 = np.eye(3)
    m0[:2, 2] = shift
    _, it, corr = al._plain(lvl, img, m0, 1, 0.0)
    assert it == 1
    assert corr == pytest.approx(_normalised_residual(lvl, img, m0), abs=2e-5)
    if shift[0] > 5:
        assert al._last_bad is not None and al._last_bad.size  # the outside path ran
    m1, it, corr = al._plain(lvl, img, m0, 3, 0.0)
    assert it == 3
    m2, _, _ = al._plain(lvl, img, m0, 2, 0.0)  # the matrix the third residual was sampled at
    assert corr == pytest.approx(_normalised_residual(lvl, img, m2), abs=2e-5)
    assert al._plain(lvl, img, m0, 0, 0.0)[2] == 0.0


def test_weighted_fit_reports_the_last_residuals_weighted_match(pair):
    ref, img = pair
    al = A.Aligner(ref, 1, ref.shape, levels=0)
    lvl = al.levels[0]
    m0 = np.eye(3)
    m0[:2, 2] = (1.5, -0.8)
    m, _, _ = al._plain(lvl, img, m0, 1, 0.0)
    w = al._weights(lvl, lvl.err_buf, al._last_bad)
    assert float(np.std(w.w)) > 0.05  # weights that matter
    _, it, corr, _ = al._weighted(lvl, img, m, 1, 0.0, w)
    assert it == 1
    assert corr == pytest.approx(_normalised_residual(lvl, img, m, w.w), abs=2e-5)
    assert al._weighted(lvl, img, m, 0, 0.0, w)[2] == 0.0


def test_residual_scale_and_gate_are_the_written_out_formulas(pair):
    ref, img = pair
    al = A.Aligner(ref, 1, ref.shape, levels=0)
    lvl = al.levels[0]
    assert lvl.rect is not None and lvl.n >= 20000  # the gate's every-other-point grid runs
    m0 = np.eye(3)
    m0[:2, 2] = (2.5, -1.5)
    al._plain(lvl, img, m0, 1, 0.0)  # a residual with misfit: edges stand out
    err = lvl.err_buf.copy()
    sigma = A._robust_sigma(err, lvl.sub)
    den = np.sqrt(lvl.grad2 * np.float32(A.GRAD_PX ** 2) + np.float32(sigma * sigma))
    want_q = cv2.convertScaleAbs((np.abs(err) / den).reshape(-1, 1), alpha=255.0 / A.TUKEY_C)
    assert np.array_equal(al._quantised(lvl, err, None), want_q)
    _, _, w, h = lvl.rect
    e, g2 = err.reshape(h, w)[::2, ::2], lvl.grad2.reshape(h, w)[::2, ::2]
    q = cv2.convertScaleAbs(np.abs(e) / np.sqrt(g2 * np.float32(A.GRAD_PX ** 2) + np.float32(sigma * sigma)),
                            alpha=255.0 / A.TUKEY_C)
    flags = cv2.threshold(q, A._GATE_Q, 255, cv2.THRESH_BINARY)[1]
    k = max(3, lvl.ksize[0] // 2) | 1
    share = cv2.blur(flags, (k, k), borderType=cv2.BORDER_REFLECT)
    want = float(np.count_nonzero(share > A._GATE_SHARE_Q)) / share.size
    assert want > 0.01  # the misfit left blobs to count
    assert al._outlier_fraction(lvl) == want


def _corner_px(lvl, a, b):
    """How far apart two centred maps send the level's point corners (px)."""
    return float(np.abs(A.project(lvl.to_pixels(a), lvl.bbox) - A.project(lvl.to_pixels(b), lvl.bbox)).max())


def test_one_plain_step_is_the_written_out_gauss_newton_step(pair):
    """The step taken from J^T v, its sum and the level's J^T 1 and J^T ref (no residual pass per
    iteration) is the one from the residual itself, to rounding; with a gain and offset change, so
    that both of the level's sums count."""
    ref, img = pair
    img = img * np.float32(0.8) + np.float32(30.0)
    al = A.Aligner(ref, 1, ref.shape, levels=0)
    lvl = al.levels[0]
    m0 = np.eye(3)
    m0[:2, 2] = (1.5, -0.8)
    m1, it, _ = al._plain(lvl, img, m0, 1, 0.0)
    assert it == 1 and al._last_bad is None  # the shortcut's path (no point outside)
    v = lvl.sample(img, lvl.to_pixels(m0)).astype(np.float64)
    r = lvl.ref.astype(np.float64)
    err = (v - v.mean()) * (r.std() / v.std()) + r.mean() - r
    dp = np.linalg.solve(lvl.hessian_ridged, lvl.sd.astype(np.float64).T @ err)
    want = m0 @ np.linalg.inv(A._delta_matrix(dp.tolist(), A.EUCLIDEAN))
    assert _corner_px(lvl, m1, want) < 1e-4
    assert _corner_px(lvl, m1, m0) > 0.1  # it did step


def test_plain_fit_adds_the_rest_of_a_steady_series_and_stops_sooner(pair, monkeypatch):
    """Once two steps show their ratio, the rest of the series is added at once: fewer iterations
    (each a sampling warp of the frame) and an answer as close to the converged one as stepping on."""
    ref, img = pair
    al = A.Aligner(ref, 1, ref.shape, levels=0)
    lvl = al.levels[0]
    starts = [(1.5, -0.8), (-2.0, 1.2), (0.6, 2.2), (-1.1, -1.7)]
    runs = {}
    for secant in (True, False):
        if not secant:
            monkeypatch.setattr(A, "SECANT_MAX", 0.0)  # never steady: step by step, as before
        runs[secant] = [al._plain(lvl, img, np.array([[1.0, 0, x], [0, 1, y], [0, 0, 1]]), 30, 1e-2)
                        for x, y in starts]
    converged = [al._plain(lvl, img, np.array([[1.0, 0, x], [0, 1, y], [0, 0, 1]]), 100, 1e-9)[0]
                 for x, y in starts]
    its_on, its_off = sum(r[1] for r in runs[True]), sum(r[1] for r in runs[False])
    assert its_on < its_off, (its_on, its_off)
    for on, off, best in zip(runs[True], runs[False], converged):
        assert _corner_px(lvl, on[0], best) <= max(_corner_px(lvl, off[0], best), 2e-3)
