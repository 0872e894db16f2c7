"""Exposure timing nobody wrote down (sssi_capture/timing.py), and where the offline path uses it."""
import json

import cv2
import numpy as np
import pytest

from sssi_capture.blurfill import make_blur_fill
from sssi_capture.cli import main as cli_main
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import IncrementalStacker
from sssi_capture.timing import TimingConfig, estimate_duty

from conftest import SHARED, interior, psnr

PERIOD_S = 1 / 30


def burst_config(duty: float, **kw) -> SimConfig:
    """1080p at 30 fps: two large sprites crossing at 640 px/s (21 px per frame period) and the
    rotating disc, each exposure sampled finely enough (24 steps) that its blur is continuous."""
    cfg = dict(width=1920, height=1080, n_frames=8, interval_s=PERIOD_S, exposure_s=duty * PERIOD_S, shake_px=6,
               shake_deg=0.3, photons_full=3000, seed=5, subsamples=24, sprite=True, sprites=2,
               sprite_speed_px_s=640, sprite_radius_px=130, rotator=True)
    return SimConfig(**{**cfg, **kw})


@pytest.fixture(scope="module", params=[0.2, 0.5, 0.9], ids=lambda d: f"duty{d}")
def burst(request):
    sc = Scene(burst_config(request.param))
    return request.param, sc, [sc.frame(k) for k in range(sc.cfg.n_frames)]


@pytest.mark.slow
def test_duty_cycle_estimate_within_0_1(burst):
    duty, _, frames = burst
    est = estimate_duty(frames[:7])  # what the command line reads ahead: seven frames
    assert est.duty is not None, est.why
    assert abs(est.duty - duty) <= 0.1, (est.duty, est.per_outline)
    assert est.confidence >= TimingConfig().min_confidence and est.outlines >= 3


@pytest.mark.parametrize("duty", [0.2, 0.5])
def test_duty_cycle_estimate_within_0_1_720p(duty):
    sc = Scene(burst_config(duty, width=1280, height=720, n_frames=7, shake_px=4, sprite_radius_px=86, seed=6,
                            sprites=1, water=True))
    est = estimate_duty([sc.frame(k) for k in range(7)])
    assert est.duty is not None and abs(est.duty - duty) <= 0.1, (est.duty, est.why, est.per_outline)


def fill(frames, exposure_s: float, mode: str = "auto") -> np.ndarray:
    bf = make_blur_fill(mode)
    st = IncrementalStacker(observer=bf)
    for f in frames:
        assert st.add(f.replace(exposure_s=exposure_s)).accepted
    plain = st.finish()
    return plain.image if bf is None else bf.finish(plain)[0]


@pytest.mark.slow
def test_fill_with_the_estimate_is_as_good_as_with_the_true_timing(burst):
    duty, sc, frames = burst
    truth = sc.tripod_truth(samples_per_s=600)
    still = Scene(sc.cfg.model_copy(update={"sprite": False, "rotator": False}))
    diff = np.abs(truth - still.render(0, still.reference_pose()))
    moving = cv2.dilate((diff > 1e-3).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    moving &= interior(truth.shape, 32)
    est = estimate_duty(frames[:7])
    told = psnr(fill(frames, duty * PERIOD_S), truth, moving)
    guessed = psnr(fill(frames, est.duty * PERIOD_S), truth, moving)
    assert abs(guessed - told) <= 0.5, (told, guessed)
    if duty <= 0.5:
        # Without any timing the frames count as back to back: nothing is filled, ghosts stay.
        none = psnr(fill(frames, PERIOD_S), truth, moving)
        assert guessed >= none + 2.0, (none, guessed)


def test_nothing_moves_nothing_to_estimate():
    sc = Scene(SimConfig(width=1280, height=720, n_frames=7, interval_s=PERIOD_S, exposure_s=0.5 * PERIOD_S,
                         shake_px=4, seed=6))
    est = estimate_duty([sc.frame(k) for k in range(7)])
    assert est.duty is None and est.confidence == 0 and "nothing moves" in est.why


@pytest.mark.slow
def test_max_triples_limits_the_frames_measured(burst):
    _, _, frames = burst
    est = estimate_duty(frames[:7], TimingConfig(max_triples=1))
    assert est.per_outline and all(p["frame"] == 3 for p in est.per_outline)  # one triple: the middle one
    # Stopping early: a sure enough first triple is not followed by a second.
    est = estimate_duty(frames[:7], TimingConfig(max_triples=3, enough_confidence=0.0))
    assert {p["frame"] for p in est.per_outline} == {3}
    est = estimate_duty(frames[:7], TimingConfig(max_triples=3, enough_confidence=1.0))
    assert {p["frame"] for p in est.per_outline} > {3}


def _folder_of_pngs(frames, d):
    d.mkdir()
    for f in frames:
        cv2.imwrite(str(d / f"img_{f.seq:03d}.png"), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR))
    return d


def test_command_line_estimates_says_so_and_records_it(tmp_path, capsys):
    sc = Scene(burst_config(0.2, width=1280, height=720, n_frames=7, shake_px=4, sprite_radius_px=86, seed=6,
                            sprites=1, water=True))
    frames = [sc.frame(k) for k in range(7)]
    src = _folder_of_pngs(frames, tmp_path / "pngs")  # a folder of PNGs: no timing anywhere
    assert cli_main(["stack", str(src), "-o", str(tmp_path / "r.tiff"), "--fps", "30"]) == 0
    err = capsys.readouterr().err
    assert "estimated from the burst's motion blur" in err
    timing = json.loads((tmp_path / "r.json").read_text())["timing"]
    assert timing["source"] == "estimated" and abs(timing["duty"] - 0.2) <= 0.1
    assert timing["confidence"] >= 0.3 and timing["estimate"]["per_outline"]
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["frames"][0]["exposure_s"] == pytest.approx(timing["duty"] * PERIOD_S, rel=1e-6)
    assert side["blur_fill"]["applied"]
    # what the folder itself says: nothing (the CLI's second open took the estimate for --exposure-s)
    assert side["input"]["timing"]["exposure"] == "default"

    # The flag always wins over the estimate ...
    assert cli_main(["stack", str(src), "-o", str(tmp_path / "f.tiff"), "--fps", "30", "--exposure-s", "0.005"]) == 0
    assert "estimated" not in capsys.readouterr().err
    side = json.loads((tmp_path / "f.json").read_text())
    assert side["timing"] == {"source": "flags", "exposure_s": 0.005, "frame_period_s": pytest.approx(PERIOD_S)}
    assert side["frames"][0]["exposure_s"] == 0.005
    # ... and so does file metadata: burst.json ...
    (src / "burst.json").write_text(json.dumps({"exposure_s": 0.004, "fps": 30}))
    assert cli_main(["stack", str(src), "-o", str(tmp_path / "b.tiff")]) == 0
    side = json.loads((tmp_path / "b.json").read_text())
    assert side["timing"]["source"] == "burst.json" and side["frames"][0]["exposure_s"] == 0.004


def test_exif_exposure_wins_over_the_estimate(tmp_path, capsys):
    from vcam import jpeg_bytes, with_exif

    sc = Scene(burst_config(0.5, n_frames=5, width=640, height=360, sprite_radius_px=43, subsamples=3))
    d = tmp_path / "jpgs"
    d.mkdir()
    for k in range(5):
        (d / f"j{k}.jpg").write_bytes(with_exif(jpeg_bytes(sc.frame(k).pixels), 1 / 250, "2024:05:01 10:00:00", None))
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "e.tiff"), "--fps", "30"]) == 0
    assert "estimated" not in capsys.readouterr().err
    side = json.loads((tmp_path / "e.json").read_text())
    assert side["timing"]["source"] == "metadata" and side["frames"][0]["exposure_s"] == pytest.approx(1 / 250)


def test_static_folder_is_not_estimated_and_says_why(tmp_path, capsys):
    sc = Scene(SimConfig(width=640, height=360, n_frames=5, shake_px=3, seed=6))
    src = _folder_of_pngs([sc.frame(k) for k in range(5)], tmp_path / "still")
    assert cli_main(["stack", str(src), "-o", str(tmp_path / "s.tiff")]) == 0
    assert "not estimated (nothing moves" in capsys.readouterr().err
    timing = json.loads((tmp_path / "s.json").read_text())["timing"]
    assert timing["source"] == "unknown" and "nothing moves" in timing["why"]


REAL = SHARED / "data" / "real"


@pytest.mark.parametrize("name, start", [("04_coffee.mp4", 100), ("bedroom.mp4", 60)])
def test_real_video_gets_an_answer_with_its_reason(name, start, tmp_path, capsys):
    """Real clips have no recorded exposure (a video container keeps none) and no truth: the
    estimate must either be a duty cycle in (0, 1] with its confidence, or say why not; and the
    command line must record which in the sidecar."""
    if not (REAL / name).exists():
        pytest.skip(f"real footage {REAL / name} not present (../shared/data/real is not on this machine)")
    from sssi_capture.drivers.fake import ReplayCamera

    with ReplayCamera(str(REAL / name), start=start) as cam:
        frames = list(cam.frames(n_frames=7))
    est = estimate_duty(frames)
    assert (est.duty is not None and 0 < est.duty <= 1 and 0 <= est.confidence <= 1) or est.why
    out = tmp_path / "v.tiff"
    assert cli_main(["stack", str(REAL / name), "-o", str(out), "--start", str(start), "--step", "3",
                     "--max-frames", "6"]) == 0
    timing = json.loads((tmp_path / "v.json").read_text())["timing"]
    assert timing["source"] in ("estimated", "unknown") and ("duty" in timing or timing["why"])
    assert timing["frame_period_s"] == pytest.approx(1 / 30, rel=0.01)


def test_ramp_fit_finds_a_known_blur_length():
    """The blurred-step fit (prefix sums over every candidate ramp) on rows made exactly as it
    models them: y = (1 - ramp) * g, a ramp 9 px long at a different place in each row."""
    from sssi_capture.timing import _matte_fit

    rng = np.random.default_rng(3)
    n, rows, b_true = 121, 24, 9.0
    u = np.arange(n) - (n - 1) / 2
    g = rng.normal(0, 1, (rows, n))  # the background's own difference: texture drives the fit
    centres = rng.uniform(-5, 5, rows)[:, None]
    y = (np.clip((u[None, :] - centres) / b_true + 0.5, 0, 1) * g + rng.normal(0, 0.02, (rows, n)))
    b, explained = _matte_fit(y, g, v=30.0, max_width=20.0, centre_px=10.0, gap=2)
    assert abs(b - b_true) < 0.3 and explained > 0.99, (b, explained)
    b2, _ = _matte_fit(np.clip((u[None, :] - centres) / 4.0 + 0.5, 0, 1) * g, g, v=30.0, max_width=20.0,
                       centre_px=10.0, gap=2)
    assert abs(b2 - 4.0) < 0.3, b2


def test_the_estimate_reads_past_damaged_files_for_seven_frames_in_a_row():
    """A damaged file among the first frames is skipped over: the estimate still gets seven
    consecutive undamaged frames when the burst has them, else the longest run it has."""
    from types import SimpleNamespace

    from sssi_capture.cli import _undamaged_run

    def burst(damaged, n=21):
        return (SimpleNamespace(seq=i, metadata={"corrupt": "x"} if i in damaged else {}) for i in range(n))

    assert [f.seq for f in _undamaged_run(burst({2}), 7)] == list(range(3, 10))
    assert [f.seq for f in _undamaged_run(burst(set()), 7)] == list(range(7))
    assert [f.seq for f in _undamaged_run(burst({3, 7, 11, 15, 19}), 7)] == [0, 1, 2]  # the first longest


def test_unestimated_exposure_with_a_step_says_the_frames_stacked_have_gaps(tmp_path, capsys):
    """Without a stated or estimated exposure each source frame counts as exposed for its whole period;
    with --step 2 the frames stacked are two periods apart, and the message says so rather than
    calling the stacked frames back to back."""
    sc = Scene(SimConfig(width=640, height=360, n_frames=6, shake_px=3, seed=6))
    src = _folder_of_pngs([sc.frame(k) for k in range(6)], tmp_path / "still")
    assert cli_main(["stack", str(src), "-o", str(tmp_path / "s.tiff"), "--step", "2"]) == 0
    err = capsys.readouterr().err
    assert "whole frame period (back to back); with --step 2 the frames stacked are 2 periods apart" in err
    assert cli_main(["stack", str(src), "-o", str(tmp_path / "t.tiff")]) == 0
    err = capsys.readouterr().err
    assert "whole frame period (back to back); give --exposure-s" in err and "--step" not in err
