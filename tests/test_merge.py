"""Outlier rejection in the merge (sssi_capture/merge.py): satellite trails, wandering hot pixels
and cosmic rays vanish with kappa-sigma and winsorized merges, a clean burst loses almost
nothing against the mean, and the mean stays the default, untouched."""
import numpy as np
import pytest

from sssi_capture.merge import HIGH, MIN_FRAMES, RejectingMerge
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.sim.sensor import SensorConfig
from sssi_capture.stacker import IncrementalStacker, StackConfig

from conftest import interior, psnr

LEVELS = {"dim": dict(brightness=0.12, photons_full=1000.0), "bright": dict(brightness=0.6, photons_full=4000.0)}


def _burst(level: str, sensor: SensorConfig, color: bool = False) -> Scene:
    # 640x480 mono (registration at half size, where single hot pixels no longer lead it), 320x240 colour
    w, h = (320, 240) if color else (640, 480)
    return Scene(SimConfig(width=w, height=h, n_frames=16, bit_depth=16, color=color, seed=11, shake_px=5,
                           shake_deg=0.3, sensor=sensor, **LEVELS[level]))


def _stack(scene: Scene, merge: str) -> tuple[float, dict]:
    st = IncrementalStacker(StackConfig(merge=merge))
    for k in range(scene.cfg.n_frames):
        assert st.add(scene.frame(k)).accepted
    r = st.finish()
    truth = scene.tripod_truth()
    return psnr(r.image, truth, interior(truth.shape, 20)), r.merge


DIRTY = dict(hot_pixels=40, cosmic_rays=30)


@pytest.mark.parametrize("level,trail_frame", [("dim", 0), ("bright", 9)])  # the reference's outliers go too
def test_kappa_sigma_removes_trail_hot_pixels_and_cosmic_rays(level, trail_frame):
    clean_db, _ = _stack(_burst(level, SensorConfig()), "mean")
    dirty = _burst(level, SensorConfig(trail_frames=(trail_frame,), **DIRTY))
    mean_db, _ = _stack(dirty, "mean")
    kappa_db, stats = _stack(dirty, "kappa-sigma")
    assert mean_db < clean_db - 1.0  # the mean keeps the trail and the hits: the test can tell
    assert kappa_db >= clean_db - 0.3, (kappa_db, clean_db)
    assert stats["rule"] == "kappa-sigma" and stats["samples_rejected_high"] > 300  # the trail's pixels at least


def test_winsorized_removes_them_too_in_colour():
    clean_db, _ = _stack(_burst("bright", SensorConfig(), color=True), "mean")
    dirty = _burst("bright", SensorConfig(trail_frames=(4,), **DIRTY), color=True)
    mean_db, _ = _stack(dirty, "mean")
    wins_db, stats = _stack(dirty, "winsorized")
    assert mean_db < clean_db - 1.0
    assert wins_db >= clean_db - 0.3 and stats["rule"] == "winsorized"


@pytest.mark.parametrize("level", ["dim", "bright"])
def test_rejection_on_a_clean_burst_costs_at_most_0p3_db(level):
    scene = _burst(level, SensorConfig())
    mean_db, _ = _stack(scene, "mean")
    for rule in ("kappa-sigma", "winsorized"):
        db, stats = _stack(_burst(level, SensorConfig()), rule)
        assert db >= mean_db - 0.3, (rule, db, mean_db)
        assert stats["rejected_fraction"] < 0.03


def test_mean_is_the_default_and_keeps_its_path():
    st = IncrementalStacker()
    assert st.config.merge == "mean"
    scene = _burst("bright", SensorConfig())
    for k in range(4):
        st.add(scene.frame(k))
    assert st._merge is None  # no extra per-frame work for the default
    r = st.finish()
    assert r.merge == {"rule": "mean"} and r.summary()["merge"] == {"rule": "mean"}
    img, count = st.mean()
    np.testing.assert_array_equal(r.image, img)


def test_rejecting_merge_drops_exactly_the_outliers_and_keeps_the_noise():
    rng = np.random.default_rng(0)
    n, shape = 16, (200, 200)
    m = RejectingMerge(shape, np.float32, kappa=3.0)
    total = np.zeros(shape, np.float32)
    frames = []
    for i in range(n):
        x = (0.5 + 0.01 * rng.standard_normal(shape)).astype(np.float32)
        if i in (3, 7):
            x[10, 10] = 0.9  # two high outliers on one pixel (a trail and a hot pixel)
        if i == 5:
            x[20, 20] = 0.1  # a dead pixel's sample
        frames.append(x)
        total += x
        m.add(x)
    img, stats = m.result(total, np.full(shape, n, np.uint16), scale=1.0, unit=1.0)
    stack = np.stack(frames)
    assert img[10, 10] == pytest.approx(np.delete(stack[:, 10, 10], [3, 7]).mean(), abs=1e-5)
    assert img[20, 20] == pytest.approx(np.delete(stack[:, 20, 20], [5]).mean(), abs=1e-5)
    plain = total / n
    rise = (img - 0.5).std() / (plain - 0.5).std()
    assert rise < 1.03  # Gaussian noise: at most a few percent more than the mean
    assert stats["samples_rejected"] >= 3 and stats["max_high_rejected_per_pixel"] == HIGH


def test_too_few_frames_keep_the_plain_mean():
    m = RejectingMerge((8, 8), np.uint16)
    total = np.zeros((8, 8), np.float32)
    for i in range(MIN_FRAMES - 1):
        x = np.full((8, 8), 1000 + i, np.uint16)
        x[0, 0] = 60000 if i == 0 else x[0, 0]
        total += x
        m.add(x)
    img, stats = m.result(total, np.full((8, 8), MIN_FRAMES - 1, np.uint16), scale=1.0, unit=65535.0)
    np.testing.assert_allclose(img, total / (MIN_FRAMES - 1), rtol=1e-6)
    assert stats["samples_rejected"] == 0 and stats["pixels_not_judged"] == 64
