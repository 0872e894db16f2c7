"""Registration (sssi_capture/align.py): the estimated motion against the simulator's true shake."""
import numpy as np
import pytest

from sssi_capture.align import Aligner, corner_rms_error, small_grey
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import IncrementalStacker, StackConfig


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
