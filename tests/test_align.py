"""Registration (sssi_capture/align.py): the estimated motion against the simulator's true shake."""
import numpy as np
import pytest

from sssi_capture.align import HOMOGRAPHY, Aligner, corner_rms_error, small_grey
from sssi_capture.sim.scene import Scene, SimConfig, half_moving, moving_share
from sssi_capture.stacker import IncrementalStacker, StackConfig

from conftest import SHARED


@pytest.fixture(scope="module")
def burst_1080p():
    cfg = SimConfig(width=1920, height=1080, n_frames=8, shake_px=8, shake_deg=0.4, photons_full=2000, seed=3)
    sc = Scene(cfg)
    return sc, [sc.frame(k) for k in range(cfg.n_frames)]


def test_alignment_error_against_true_shake_1080p(burst_1080p):
    sc, frames = burst_1080p
    st = IncrementalStacker()
    errs = []
    for k, f in enumerate(frames):
        rep = st.add(f)
        assert rep.accepted, rep.detail
        errs.append(corner_rms_error(np.array(rep.matrix), sc.true_transform(k), f.shape))
    rms = float(np.sqrt(np.mean(np.square(errs[1:]))))
    assert rms <= 0.1, f"alignment RMS corner error {rms:.3f} px"
    # The shake was real: frames moved by several pixels.
    assert max(r.shift_px for r in st.reports) > 4


def test_affine_model_and_rgb_16bit():
    cfg = SimConfig(width=320, height=240, n_frames=5, color=True, bit_depth=16, shake_px=4, seed=8)
    sc = Scene(cfg)
    st = IncrementalStacker(StackConfig(model="affine"))
    errs = []
    mats = []
    for k in range(cfg.n_frames):
        f = sc.frame(k)
        rep = st.add(f)
        assert rep.accepted
        mats.append(np.array(rep.matrix))
        errs.append(corner_rms_error(mats[-1], sc.true_transform(k), f.shape))
    assert max(errs) < 0.3
    # The affine model was really used: a rigid (euclidean) estimate has m00 == m11 and m01 == -m10 exactly.
    assert max(abs(m[0, 0] - m[1, 1]) + abs(m[0, 1] + m[1, 0]) for m in mats[1:]) > 5e-7
    img = st.finish().image
    assert img.shape == (240, 320, 3) and img.dtype == np.float32


def test_registration_on_a_point_subset_still_recovers_the_shake():
    # max_points keeps the strongest-gradient pixels and samples them through coordinate maps
    # (the dense default samples a rectangle with one warp); both must find the same motion.
    sc = Scene(SimConfig(width=960, height=540, color=False, n_frames=6, shake_px=6, seed=2))
    frames = [sc.frame(k) for k in range(6)]
    dense = Aligner(small_grey(frames[0].pixels, 2), 2, (540, 960))
    subset = Aligner(small_grey(frames[0].pixels, 2), 2, (540, 960), max_points=20000)
    assert subset.levels[0].n < dense.levels[0].n and subset.levels[0].rect is None
    for k, f in enumerate(frames):
        for a in (dense, subset):
            assert corner_rms_error(a.align(small_grey(f.pixels, 2)).matrix, sc.true_transform(k), (540, 960)) < 0.1


# --- moving content, perspective, the model chosen for you (issue 12) ---------------------------


def stack_errors(frames, truths, **config):
    """Per-frame corner RMS error against the truth (inf where the frame was rejected), and the stacker."""
    st = IncrementalStacker(StackConfig(**config))
    errs = []
    for k, f in enumerate(frames):
        rep = st.add(f)
        if k:
            errs.append(corner_rms_error(np.array(rep.matrix), truths[k], f.shape) if rep.accepted else np.inf)
    return np.array(errs), st


def rms(errs) -> float:
    return float(np.sqrt(np.mean(np.square(errs))))


@pytest.fixture(scope="module")
def half_moving_540p():
    sc = Scene(half_moving(960, 540))
    return sc, [sc.frame(k) for k in range(sc.cfg.n_frames)], [sc.true_transform(k) for k in range(sc.cfg.n_frames)]


def test_half_the_frame_moving_the_background_decides(half_moving_540p):
    sc, frames, truths = half_moving_540p
    assert 0.45 <= moving_share(sc, 4) <= 0.6  # the premise: about half of every frame moves
    errs, st = stack_errors(frames, truths)
    assert rms(errs) <= 0.15, errs
    # The plain least-squares fit (today's, robust=False) is pulled off by the moving things:
    # frames are off by pixels or rejected outright.
    plain, _ = stack_errors(frames, truths, robust=False)
    assert rms(plain) > 1.0, plain
    # The sidecar says how much was down-weighted, and how much looked like moving content.
    reps = [r for r in st.reports[1:]]
    assert all(0.3 < r.downweighted_fraction < 0.9 and r.outlier_fraction > 0.1 for r in reps)
    reg = st.finish().summary()["registration"]
    assert reg["frames_reweighted"] == len(reps) and reg["downweighted_fraction_mean"] > 0.3


@pytest.mark.slow
def test_half_the_frame_moving_1080p():
    sc = Scene(half_moving(1920, 1080))
    frames = [sc.frame(k) for k in range(sc.cfg.n_frames)]
    errs, _ = stack_errors(frames, [sc.true_transform(k) for k in range(sc.cfg.n_frames)])
    assert rms(errs) <= 0.15, errs


def test_static_burst_takes_todays_path_bit_for_bit(burst_1080p):
    # No moving content: the gate never opens, so the result is the plain fit's, bit for bit
    # (today's figures do not move), and nothing is reported as down-weighted.
    sc, frames = burst_1080p
    robust, plain = IncrementalStacker(), IncrementalStacker(StackConfig(robust=False))
    for f in frames[:5]:
        a, b = robust.add(f), plain.add(f)
        assert a.matrix == b.matrix and a.correlation == b.correlation
        assert a.downweighted_fraction in (None, 0.0)
    assert robust.finish().summary()["registration"]["frames_reweighted"] == 0


@pytest.fixture(scope="module")
def pitching_540p():
    # A wide-angle (f = 600 px across 960) hand-held camera that pitches and yaws 1.5 degrees.
    cfg = SimConfig(width=960, height=540, n_frames=6, shake_px=4, shake_deg=0.3, shake_tilt_deg=1.5,
                    focal_length_px=600, seed=3)
    sc = Scene(cfg)
    return sc, [sc.frame(k) for k in range(cfg.n_frames)], [sc.true_transform(k) for k in range(cfg.n_frames)]


def test_homography_burst_corners_within_0_2_px(pitching_540p):
    sc, frames, truths = pitching_540p
    assert max(abs(t[2, 0]) + abs(t[2, 1]) for t in truths) > 1e-5  # the truth really is projective
    errs, st = stack_errors(frames, truths, model=HOMOGRAPHY)
    assert rms(errs) <= 0.2, errs
    assert all(len(r.matrix) == 3 and r.model == HOMOGRAPHY for r in st.reports[1:])
    affine, _ = stack_errors(frames, truths, model="affine")
    assert rms(affine) > 2.0  # what the model is for: an affine fit is pixels off at the corners


def test_homography_with_half_the_frame_moving():
    sc = Scene(half_moving(960, 540, seed=4, shake_tilt_deg=1.5, focal_length_px=600))
    frames = [sc.frame(k) for k in range(sc.cfg.n_frames)]
    errs, _ = stack_errors(frames, [sc.true_transform(k) for k in range(sc.cfg.n_frames)], model=HOMOGRAPHY)
    # Large motion (up to 42 px) and half of it moving: a seed carried on from the previous
    # frames once started a fit in a wrong valley, and every frame after it followed.
    assert rms(errs) <= 0.2, errs


def test_auto_picks_the_simplest_model_that_fits(pitching_540p):
    sc, frames, truths = pitching_540p
    errs, st = stack_errors(frames, truths, model="auto")
    assert st.model_used == HOMOGRAPHY and rms(errs) <= 0.2
    res = st.finish()
    trials = res.registration["auto_trials"]
    assert len(trials) == 3 and all(t["chosen"] == HOMOGRAPHY and t["euclidean"]["F"] > 100 for t in trials)
    shake = Scene(SimConfig(width=960, height=540, n_frames=6, shake_px=4, shake_deg=0.3, seed=3))
    sframes = [shake.frame(k) for k in range(6)]
    errs, st = stack_errors(sframes, [shake.true_transform(k) for k in range(6)], model="auto")
    assert st.model_used == "euclidean" and rms(errs) <= 0.1
    assert all(len(r.matrix) == 2 for r in st.reports)


def test_stack_config_model_choices():
    for m in ("euclidean", "affine", "homography", "auto"):
        assert StackConfig(model=m).model == m
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="homography"):
        StackConfig(model="projective")  # the error lists the choices
    with pytest.raises(ValidationError, match="robustness"):
        StackConfig(robustness=True)


REAL = SHARED / "data" / "real"


def _real_frames(name: str, start: int = 0, n: int = 8, step: int = 2):
    from sssi_capture.drivers.fake import ReplayCamera

    if name == "rubberwhale":
        import cv2

        files = sorted((REAL / "rubberwhale").glob("frame*.png"))
        return [cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) for f in files]
    with ReplayCamera(str(REAL / name), start=start, step=step) as cam:
        return [f.pixels for f in cam.frames(n_frames=n)]


@pytest.mark.parametrize("name, start, limit_px", [("rubberwhale", 0, 0.3), ("04_coffee.mp4", 100, 0.2),
                                                    ("bedroom.mp4", 60, 0.2)])
def test_real_footage_follows_added_shake(name, start, limit_px):
    """Real clips (no truth of their own): each is registered as it is, and again with a known
    hand-held shake added; the second answer must be the first with the shake composed on.
    The clips' own moving things (hands, children, objects) must not pull either differently."""
    import cv2

    from sssi_capture.frames import RGB8, Encoding, Frame

    if not (REAL / ("rubberwhale" if name == "rubberwhale" else name)).exists():
        pytest.skip(f"real footage {REAL / name} not present (../shared/data/real is not on this machine)")
    imgs = _real_frames(name, start)
    h, w = imgs[0].shape[:2]
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    rng = np.random.default_rng(1)
    shakes = [np.eye(3)]
    for _ in imgs[1:]:
        th, t = np.radians(rng.uniform(-0.4, 0.4)), rng.uniform(-6, 6, 2) * w / 960
        r = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        s = np.eye(3)
        s[:2, :2], s[:2, 2] = r, c + t - r @ c
        shakes.append(s)
    shaken = [cv2.warpAffine(im, s[:2], (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
              for im, s in zip(imgs, shakes)]

    def register(images):
        st = IncrementalStacker()
        reps = [st.add(Frame(im, k, k / 30, 1 / 30, RGB8, Encoding.SRGB)) for k, im in enumerate(images)]
        assert all(r.accepted for r in reps), [r.detail for r in reps if not r.accepted]
        return [np.vstack([np.array(r.matrix), [0, 0, 1]]) for r in reps], reps

    own, _ = register(imgs)
    added, _ = register(shaken)
    errs = [corner_rms_error((shakes[k] @ own[k])[:2], added[k][:2], (h, w)) for k in range(1, len(imgs))]
    assert rms(errs) <= limit_px, np.round(errs, 3)


def test_every_point_weighed_out_rejects_the_frame_not_a_crash(monkeypatch):
    """Robust weights that leave no point (seen on bedroom.mp4 with --align-to subject:10,10,17,17:
    a flat, quantised corner of a blown-out window, whose residuals are almost all exactly 0, so
    their robust sigma is 0 and every other point is an outlier) are a rejected frame with a
    reason, not a ZeroDivisionError that stops the exposure."""
    import dataclasses

    import cv2

    from sssi_capture.align import AlignmentError

    rng = np.random.default_rng(0)
    ref = cv2.GaussianBlur(rng.uniform(0, 1, (120, 160)).astype(np.float32), (0, 0), 2)
    img = np.roll(ref, 1, axis=1)
    orig = Aligner._weights

    def none_left(self, lvl, err, bad):
        w = orig(self, lvl, err, bad)
        w.w[:] = 0.0
        return dataclasses.replace(w, wsum=0.0, rsum=0.0, rsq=0.0)

    monkeypatch.setattr(Aligner, "_weights", none_left)
    al = Aligner(ref, 1, ref.shape, model=HOMOGRAPHY)  # a homography's coarsest level is always weighted
    with pytest.raises(AlignmentError) as e:
        al.align(img)
    assert e.value.reason == "low_correlation"
    assert "texture" in e.value.detail
