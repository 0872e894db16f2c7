"""The incremental stacker (sssi_capture/stacker.py): what it sums, what it rejects, and how."""
import json
import numpy as np
import pytest

from sssi_capture.color import frame_to_linear
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import IncrementalStacker, StackConfig

from conftest import interior, psnr


@pytest.fixture(scope="module")
def static_burst():
    cfg = SimConfig(width=640, height=480, n_frames=12, shake_px=7, shake_deg=0.5, photons_full=800, seed=5)
    sc = Scene(cfg)
    return sc, [sc.frame(k) for k in range(cfg.n_frames)], sc.tripod_truth()


def test_aligned_stack_beats_unaligned_sum_and_single_frame(static_burst):
    sc, frames, truth = static_burst
    st = IncrementalStacker()
    for f in frames:
        st.add(f)
    res = st.finish()
    m = interior(truth.shape)
    aligned = psnr(res.image, truth, m)
    unaligned = psnr(np.mean([frame_to_linear(f) for f in frames], axis=0), truth, m)
    single = psnr(frame_to_linear(frames[0]), truth, m)
    assert aligned >= unaligned + 8, (aligned, unaligned)
    assert aligned >= single + 6, (aligned, single)  # 12 frames: noise down by ~sqrt(12)
    assert res.accepted == 12 and res.rejected == 0
    assert res.count.max() == 12


def test_blank_saturated_misaligned_and_truncated_frames_are_rejected(static_burst):
    sc, frames, _ = static_burst
    st = IncrementalStacker()
    st.add(frames[0])
    blank = frames[1].replace(pixels=np.zeros_like(frames[1].pixels))
    sat = frames[2].replace(pixels=np.full_like(frames[2].pixels, 255))
    other = Scene(sc.cfg.model_copy(update={"seed": 99}))
    unrelated = frames[3].replace(pixels=other.encode(other.expose(0)))
    trunc = frames[4].pixels.copy()
    trunc[200:] = 0
    truncated = frames[4].replace(pixels=trunc)
    wrong_size = frames[5].replace(pixels=frames[5].pixels[:100, :100])
    reasons = [st.add(f).reason for f in (blank, sat, unrelated, truncated, wrong_size)]
    assert reasons[:2] == ["blank", "saturated"] and reasons[3:] == ["corrupt", "size_mismatch"]
    assert reasons[2] in ("low_correlation", "out_of_range", "divergence")  # an unrelated view never blends
    assert st.add(frames[6]).accepted
    res = st.finish()
    assert res.accepted == 2 and res.rejected == 5
    assert all(r.detail for r in res.reports if not r.accepted)


def test_first_frame_blank_makes_next_good_frame_the_reference(static_burst):
    _, frames, _ = static_burst
    st = IncrementalStacker()
    assert st.add(frames[0].replace(pixels=np.zeros_like(frames[0].pixels))).reason == "blank"
    assert st.add(frames[1]).accepted
    assert st.finish().reference_seq == 1


def test_two_stage_pipeline_matches_sequential_stacking(static_burst):
    from sssi_capture.stacker import TwoStage

    _, frames, _ = static_burst
    seq = IncrementalStacker()
    for f in frames:
        seq.add(f)
    par = IncrementalStacker()
    reps = TwoStage(par).run(frames)
    assert [r.seq for r in reps] == [f.seq for f in frames]
    assert np.array_equal(seq.finish().image, par.finish().image)


def test_count_map_equals_full_rasterisation():
    import cv2

    sc = Scene(SimConfig(width=320, height=240, n_frames=8, shake_px=8, shake_deg=1.0, seed=3))
    st = IncrementalStacker()
    for k in range(8):
        st.add(sc.frame(k))
    h, w = 240, 320
    ref = np.zeros((h, w), np.uint16)
    mask = np.zeros((h, w), np.uint8)
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, h - 1, 1], [0, h - 1, 1]], float).T
    for m in st.matrices:
        q = (np.linalg.inv(np.vstack([m, [0, 0, 1]])) @ corners)[:2].T
        mask[:] = 0
        cv2.fillConvexPoly(mask, np.round(q * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
        cv2.add(ref, mask, dst=ref, dtype=cv2.CV_16U)
    got = st.count_map()
    assert got.min() < 8 and np.array_equal(got, ref)  # borders really vary, and match exactly


def test_importing_the_package_limits_blas_to_one_thread():
    # BLAS threads spin against the pipeline's own (measured slower); fresh process, package first.
    import subprocess
    import sys

    code = ("import sssi_capture, sssi_capture.stacker; from threadpoolctl import threadpool_info; "
            "print([i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    threads = json.loads(out)
    assert threads and all(n == 1 for n in threads), threads



# --- homographies (issue 12) -------------------------------------------------------------------


@pytest.fixture(scope="module")
def pitching_burst():
    # Wide angle (f = 400 px across 640), pitching and yawing 2 degrees: warps far from affine.
    cfg = SimConfig(width=640, height=480, n_frames=8, shake_px=5, shake_deg=0.5, shake_tilt_deg=2.0,
                    focal_length_px=400, photons_full=800, seed=5)
    sc = Scene(cfg)
    return sc, [sc.frame(k) for k in range(cfg.n_frames)], sc.tripod_truth()


def test_homography_stack_is_warped_in_perspective(pitching_burst):
    sc, frames, truth = pitching_burst
    m = interior(truth.shape, 48)
    images = {}
    for model in ("homography", "affine"):
        st = IncrementalStacker(StackConfig(model=model))
        assert all(st.add(f).accepted for f in frames)
        images[model] = st.finish().image
    # Perspective warps (cv2.warpPerspective) line the frames up; affine ones leave them smeared.
    assert psnr(images["homography"], truth, m) >= psnr(images["affine"], truth, m) + 3


def test_count_map_under_a_homography_matches_the_warps(pitching_burst):
    import cv2

    sc, frames, _ = pitching_burst
    st = IncrementalStacker(StackConfig(model="homography"))
    for f in frames:
        st.add(f)
    h, w = frames[0].shape
    ones = np.ones((h, w), np.float32)
    ref = np.zeros((h, w), np.int32)
    for m in st.matrices:
        m3 = m if m.shape[0] == 3 else np.vstack([m, [0, 0, 1]])
        # Where each warp reads inside its frame: the pixels that frame covers in the output.
        ref += cv2.warpPerspective(ones, m3, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    got = st.count_map().astype(np.int32)
    assert got.min() < len(frames) - 1  # the borders really vary (perspective quads, not strips)
    agree = got == ref
    # Pixel centres exactly on a quad's edge may round either way; nothing else may differ.
    assert agree.mean() > 0.995 and np.abs(got - ref).max() <= 1
    # Under the affine part alone the borders would be wrong by far more than that.
    aff = np.zeros((h, w), np.int32)
    for m in st.matrices:
        a = (m[:2] / m[2, 2]) if m.shape[0] == 3 else m
        aff += cv2.warpAffine(ones, a.astype(np.float32), (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    assert (aff != ref).mean() > 0.02


def test_blur_fill_under_a_homography():
    from sssi_capture.blurfill import make_blur_fill

    cfg = SimConfig(width=480, height=360, n_frames=10, shake_px=4, shake_tilt_deg=1.5, focal_length_px=360,
                    photons_full=3000, exposure_s=0.01, interval_s=0.04, sprite=True, sprite_speed_px_s=300, seed=11)
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(cfg.n_frames)]
    truth = sc.tripod_truth()
    moving = sc.moving_mask() & interior(truth.shape, 32)
    out = {}
    for mode in ("off", "auto"):
        bf = make_blur_fill(mode)
        st = IncrementalStacker(StackConfig(model="homography"), observer=bf)
        assert all(st.add(f).accepted for f in frames)
        plain = st.finish()
        out[mode] = plain.image if bf is None else bf.finish(plain)[0]
    # The fill works on the aligned frames, so it must gain as it does on affine bursts (>= 2 dB).
    assert psnr(out["auto"], truth, moving) >= psnr(out["off"], truth, moving) + 2.0


def test_reports_say_model_and_down_weighting(pitching_burst):
    _, frames, _ = pitching_burst
    st = IncrementalStacker(StackConfig(model="homography"))
    reps = [st.add(f) for f in frames]
    d = reps[1].to_dict()
    assert d["model"] == "homography" and "downweighted_fraction" in d and "outlier_fraction" in d
    reg = st.finish().summary()["registration"]
    assert reg["model"] == reg["model_used"] == "homography" and reg["robust"] is True


# --- the warp shared between the two threads (issue 17) ----------------------------------------


def test_the_balance_gives_the_registration_thread_rows_only_when_it_is_the_lighter_stage():
    from sssi_capture.stacker import StageBalance

    def two(**ms):
        return StageBalance(**ms, two_threads=True)

    b = two(register_ms=2.0, sum_ms=0.5, lut_ms=0.5, warp_ms=3.0)
    # Both threads end up at 2.0 + 0.5 + 3.0 s = 0.5 + 3.0 (1 - s): s = 1/6 of the rows.
    assert b.lut_early() and b.early_rows(1080) == 176
    assert two(register_ms=4.0, sum_ms=0.5, lut_ms=0.5, warp_ms=3.0).early_rows(1080) == 0
    assert not two(register_ms=4.0, sum_ms=0.5, lut_ms=0.5, warp_ms=3.0).lut_early()
    assert two(register_ms=3.2, sum_ms=0.5, lut_ms=0.2, warp_ms=3.0).early_rows(1080) == 0  # < 1/16
    assert two(register_ms=0.1, sum_ms=5.0, lut_ms=0.0, warp_ms=3.0).early_rows(1000) == 896  # 0.9
    assert two().early_rows(1080) == 0  # nothing measured yet: commit does it all
    # One thread (add()): moving rows would only cost a second call.
    assert StageBalance(register_ms=2.0, sum_ms=0.5, lut_ms=0.5, warp_ms=3.0).early_rows(1080) == 0


def test_only_the_two_thread_pipeline_splits_the_warp(static_burst):
    from sssi_capture.stacker import TwoStage

    _, frames, _ = static_burst
    st = IncrementalStacker()
    for f in frames[:6]:
        st.add(f)
    # add(): registration here is lighter than warp + sum, yet one thread does it all.
    st.balance.register_ms, st.balance.sum_ms, st.balance.warp_ms = 0.5, 0.5, 3.0
    assert not any("early_warp" in st.add(f).timings_ms for f in frames[6:])
    par = IncrementalStacker()
    stage = TwoStage(par)
    assert par.balance.two_threads
    stage.close()


def _split(rows):
    """A StageBalance that always hands the registration thread the bottom ``rows`` rows."""
    from sssi_capture.stacker import StageBalance

    class Split(StageBalance):
        def lut_early(self):
            return True

        def early_rows(self, n):
            return rows

    return Split()


@pytest.mark.parametrize("kind", ["srgb8", "linear16", "homography"])
def test_a_warp_split_between_the_threads_gives_the_whole_frame_s_warp(kind, static_burst, pitching_burst,
                                                                       monkeypatch):
    import sssi_capture.stacker as stacker_mod
    from sssi_capture.stacker import TwoStage

    if kind == "linear16":
        sc = Scene(SimConfig(width=640, height=480, n_frames=8, bit_depth=16, shake_px=7, shake_deg=0.5, seed=5))
        frames = [sc.frame(k) for k in range(8)]
    else:
        frames = (static_burst if kind == "srgb8" else pitching_burst)[1][:8]
    cfg = StackConfig(model="homography" if kind == "homography" else "euclidean")
    whole = IncrementalStacker(cfg)
    whole.balance = _split(0)  # every row in commit
    for f in frames:
        whole.add(f)
    calls = []
    real = stacker_mod.warp_rows

    def counted(src, matrix, dst, y0=0, y1=None):
        calls.append((y0, dst.shape[0] if y1 is None else y1))
        return real(src, matrix, dst, y0, y1)

    monkeypatch.setattr(stacker_mod, "warp_rows", counted)
    split = IncrementalStacker(cfg)
    split.balance = _split(160)
    reps = TwoStage(split).run(frames)
    h = frames[0].pixels.shape[0]
    assert all(r.accepted for r in reps)
    # Each frame after the reference: the bottom 160 rows on the registration thread, the rest in commit.
    assert sorted(calls) == sorted([(h - 160, h), (0, h - 160)] * 7)
    assert all("early_warp" in r.timings_ms for r in reps[1:])
    assert np.array_equal(whole.finish().image, split.finish().image)
    assert 1 <= len(split._warped_pool) <= 2  # the buffers go back and are used again


@pytest.mark.parametrize("shape", [(241, 333), (480, 640), (240, 320, 3)])
def test_warp_rows_bands_of_an_affine_map_add_up_to_its_whole_warp_bit_for_bit(shape):
    # What the split rests on: the registration thread's bottom band and commit's top band are
    # the one whole-frame warpAffine, whatever the map and the split row.
    from sssi_capture.stacker import warp_rows

    rng = np.random.default_rng(17)
    h = shape[0]
    src = rng.integers(0, 65536, shape, dtype=np.uint16)
    for _ in range(8):
        a, s = np.deg2rad(rng.uniform(-5, 5)), rng.uniform(0.97, 1.03)
        m = np.array([[s * np.cos(a), -s * np.sin(a), rng.uniform(-60, 60)],
                      [s * np.sin(a), s * np.cos(a), rng.uniform(-60, 60)]])
        m[:, :2] += rng.uniform(-0.01, 0.01, (2, 2))  # a little shear: affine, not only euclidean
        whole = warp_rows(src, m, np.empty(shape, np.uint16))
        for rows in (16, 48, int(0.9 * h) // 16 * 16):
            split = np.zeros(shape, np.uint16)
            warp_rows(src, m, split, h - rows)
            warp_rows(src, m, split, 0, h - rows)
            assert np.array_equal(split, whole), (m, rows)


def test_the_observer_sees_the_whole_split_frame_and_its_buffers_stay_out_of_the_pools(static_burst):
    # The blur fill and the denoiser read the aligned frame in observe(): it must be both threads'
    # bands together, and no pooled buffer it lives in may be free for the next frame meanwhile.
    from sssi_capture.stacker import TwoStage

    frames = static_burst[1][:8]

    class Seen:
        def __init__(self):
            self.images, self.pooled = [], 0
            self.st = None

        def observe(self, fr):
            self.images.append(fr.image.copy())
            pools = self.st._warped_pool + self.st._lin_pool
            self.pooled += sum(np.shares_memory(b, fr.image) for b in pools)

    runs = []
    for rows in (0, 160):
        seen = Seen()
        st = seen.st = IncrementalStacker(observer=seen)
        st.balance = _split(rows)
        reps = TwoStage(st).run(frames)
        assert all(r.accepted for r in reps) and len(seen.images) == 8
        runs.append(seen)
    assert runs[0].pooled == runs[1].pooled == 0
    assert all(np.array_equal(a, b) for a, b in zip(runs[0].images, runs[1].images))
