"""--denoise auto against the simulator's truth: dim scenes gain over the plain mean (the oracle
of a static scene's temporal merge, so the gain is the spatial filter's), a well-lit scene is
left as it was, and the noise it uses is the burst's own."""
import json

import cv2

import numpy as np
import pytest
from pydantic import ValidationError

from sssi_capture import cli
from sssi_capture.denoise import DenoiseConfig, Denoiser, _cols_dct, _rows_dct, fit_noise_model, wiener_dct
from sssi_capture.frames import AlignedFrame
from sssi_capture.sim.burst import write_burst
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import IncrementalStacker, StackConfig

from conftest import interior, psnr

BASE = dict(width=480, height=360, n_frames=10, shake_px=4, exposure_s=0.01, interval_s=0.04, seed=21)


def stacked(cfg: SimConfig, config: DenoiseConfig | None = None):
    """Plain mean and the denoised image of one burst, and the truth."""
    sc = Scene(cfg)
    d = Denoiser(config)
    st = IncrementalStacker(StackConfig(min_correlation=0.2), observer=d.meter)  # dim frames correlate less
    for k in range(cfg.n_frames):
        assert st.add(sc.frame(k)).accepted
    plain = st.finish()
    img, stats = d.apply(plain.image.copy(), plain.count, plain.gain)
    return plain.image, img, stats, sc.tripod_truth()


@pytest.fixture(scope="module")
def text_page():
    """The dim text page stacked once: its noise meter, the plain mean and the truth."""
    sc = Scene(SimConfig(**BASE, photons_full=40, brightness=0.3, texture="text"))
    d = Denoiser()
    st = IncrementalStacker(StackConfig(min_correlation=0.2), observer=d.meter)
    for k in range(sc.cfg.n_frames):
        assert st.add(sc.frame(k)).accepted
    return d.meter, st.finish(), sc.tripod_truth()


def text_gain_db(text_page, config: DenoiseConfig | None = None) -> tuple[float, dict]:
    meter, plain, truth = text_page
    d = Denoiser(config)
    d.meter = meter  # the meter is only read at close
    img, stats = d.apply(plain.image.copy(), plain.count, plain.gain)
    m = interior(truth.shape)
    return psnr(img, truth, m) - psnr(plain.image, truth, m), stats


def test_dim_static_scene_gains_over_the_plain_mean():
    off, auto, stats, truth = stacked(SimConfig(**BASE, photons_full=150, brightness=0.3))
    m = interior(truth.shape)
    gain_db = psnr(auto, truth, m) - psnr(off, truth, m)
    assert gain_db >= 2.5, gain_db  # measured +2.58 dB (+2.56 before the flat-tile gate and weights)
    assert stats["applied"] is True and stats["frames_measured"] == 10
    assert stats["mean_strength"][0] > 0.5 and "noise_model" in stats


def test_dim_text_page_gains_over_the_plain_mean(text_page):
    # The target, +1.5 dB; measured +1.87 dB (+0.98 dB with the coefficient-wise Wiener
    # alone: the blank paper between strokes kept a third of its noise's coefficients).
    gain_db, stats = text_gain_db(text_page)
    assert gain_db >= 1.5, gain_db
    assert stats["applied"] is True


def test_weighted_aggregation_beats_the_plain_average_on_the_text_page(text_page):
    weighted, _ = text_gain_db(text_page)
    plain_average, _ = text_gain_db(text_page, DenoiseConfig(weighted=False))
    assert weighted - plain_average >= 0.05, (weighted, plain_average)  # measured +0.10 dB


def test_a_flat_tile_loses_all_its_noise():
    """Pure noise on a flat field: the gate takes every AC coefficient; a coefficient-wise
    Wiener alone leaves a good part of the noise (the coefficients that exceed it by chance)."""
    rng = np.random.default_rng(7)
    sigma = 0.02
    img = (0.3 + rng.normal(0, sigma, (256, 256))).astype(np.float32)
    inv = np.full(img.shape, 1.0, np.float32)

    def noise(mean, inv_t):
        return np.full(mean.shape, sigma ** 2, np.float32)

    gated = wiener_dct(img, inv, noise, gate=(1.3, 2.5), weighted=True)
    alone = wiener_dct(img, inv, noise)
    tile_means = cv2.resize(img, (32, 32), interpolation=cv2.INTER_AREA)  # what the gate keeps: the DC
    assert np.var(alone - 0.3) > 0.1 * sigma ** 2
    assert np.var(gated - 0.3) < 0.05 * sigma ** 2
    assert np.var(gated - 0.3) <= 2 * np.var(tile_means - 0.3)


def test_tile_transform_is_the_2d_dct_and_round_trips():
    rng = np.random.default_rng(1)
    x = rng.random((48, 64), np.float32)
    c = _rows_dct(_cols_dct(x))
    assert np.allclose(c[8:16, 24:32], cv2.dct(x[8:16, 24:32]), atol=1e-5)  # one tile: OpenCV's 2-D DCT
    assert np.allclose(_cols_dct(_rows_dct(c, True), True), x, atol=1e-5)
    # No noise to take off: every gain is 1 and the filter, gate and weights included, changes nothing.
    for kw in ({}, {"gate": (1.3, 2.5), "weighted": True}):
        out = wiener_dct(x, np.ones_like(x), lambda mean, inv: np.zeros(mean.shape, np.float32), **kw)
        assert np.abs(out - x).max() < 1e-5, kw


def test_a_smooth_bright_tile_with_no_noise_to_take_off_keeps_its_detail():
    """Near full scale with faint detail (its float32 AC energy can cancel to nothing) and no noise
    to take off, the flat-tile gate must not flatten it: above snr_none nothing is filtered."""
    rng = np.random.default_rng(2)
    x = (0.95 + rng.normal(0, 1e-4, (64, 64))).astype(np.float32)
    out = wiener_dct(x, np.ones_like(x), lambda mean, inv: np.zeros(mean.shape, np.float32),
                     gate=(1.3, 2.5), weighted=True)
    assert np.abs(out - x).max() < 2e-6


def test_bright_textured_scene_is_left_as_it_was():
    off, auto, stats, truth = stacked(SimConfig(**BASE, photons_full=4000, brightness=0.6, color=True))
    m = interior(truth.shape)
    assert abs(psnr(auto, truth, m) - psnr(off, truth, m)) <= 0.1
    assert max(stats["mean_strength"]) < 0.01  # strength follows the measured SNR: almost nothing to do


def test_noise_model_is_recovered_from_samples_with_movers():
    rng = np.random.default_rng(0)
    n, a, b = 10, 2.5e-3, 4e-5
    mu = rng.uniform(0.01, 0.9, (60000, 1))
    var = (a * mu + b) * rng.chisquare(n - 1, mu.shape) / (n - 1)
    var[:9000] += rng.uniform(0.01, 0.1, (9000, 1))  # 15 % of the pixels moved: huge variance
    (ga, gb), = fit_noise_model(mu, var, n)
    assert ga == pytest.approx(a, rel=0.1) and gb == pytest.approx(b, abs=3e-5)


def test_measured_noise_matches_the_simulated_sensor():
    """The meter's model on a static burst: the photon term within a factor the warp's
    interpolation explains (bilinear resampling lowers the variance of a shifted frame)."""
    cfg = SimConfig(**BASE, photons_full=300, brightness=0.5, read_noise_e=0, bit_depth=16)
    sc = Scene(cfg)
    d = Denoiser()
    st = IncrementalStacker(observer=d.meter)
    for k in range(cfg.n_frames):
        st.add(sc.frame(k))
    (ga, gb), = fit_noise_model(*d.meter.samples(), n_frames=d.meter.n)
    assert 0.4 / 300 <= ga <= 1.1 / 300, ga * 300


def test_few_frames_or_bad_config_change_nothing_and_say_why():
    d = Denoiser()
    img = np.ones((64, 64), np.float32)
    out, stats = d.apply(img, np.ones((64, 64), np.uint16))
    assert out is img and stats["applied"] is False and "too few frames" in stats["why"]
    with pytest.raises(ValidationError, match="snr_none"):
        DenoiseConfig(snr_full=50, snr_none=10)
    with pytest.raises(ValidationError, match="gate_open"):
        DenoiseConfig(gate_flat=2.0, gate_open=1.5)
    with pytest.raises(ValidationError, match="nonsense"):
        DenoiseConfig(nonsense=1)


def test_stack_denoise_flag_reaches_the_sidecar(tmp_path, capsys):
    d = tmp_path / "burst"
    write_burst(SimConfig(width=320, height=240, n_frames=6, photons_full=150, brightness=0.3, exposure_s=0.01,
                          interval_s=0.04, shake_px=2), d, truths=False)
    out = tmp_path / "out"
    out.mkdir()
    assert cli.main(["stack", str(d), "-o", str(out / "r.tiff"), "--denoise", "auto", "-q"]) in (0, None)
    assert "; denoise auto (applied, mean strength" in capsys.readouterr().err
    side = json.loads((out / "r.json").read_text())
    assert side["denoise"]["applied"] is True and side["denoise"]["noise_model"]["per_channel"]
    assert side["request"]["denoise"] == "auto"
    assert cli.main(["stack", str(d), "-o", str(out / "p.tiff"), "-q"]) in (0, None)
    assert json.loads((out / "p.json").read_text())["denoise"] == {"mode": "off"}  # off by default


@pytest.mark.parametrize("color", [False, True])
def test_bands_give_the_same_image_as_one_piece(color):
    """Filtering in bands of rows (bounded memory at 24 MP) must not leave seams; a colour band's
    channels go back where they came from, and pixels no frame covered stay empty."""
    rng = np.random.default_rng(3)
    shape = (240, 320, 3) if color else (240, 320)
    truth = cv2.resize(rng.random((30, 40) + shape[2:], np.float32), (320, 240), interpolation=cv2.INTER_CUBIC) * 0.2 + 0.05
    frames = [np.clip(truth + rng.normal(0, 0.03, truth.shape).astype(np.float32), 0, 1) for _ in range(6)]
    count = np.full(truth.shape[:2], 6, np.uint16)
    count[:, :5] = 0  # the warped-in border: no data
    outs = []
    for band_px, threads in ((64 * 320, 2), (10**6, 1)):  # 64-row bands on two threads, one piece
        d = Denoiser(DenoiseConfig(band_px=band_px, threads=threads))
        for k, f in enumerate(frames):
            d.meter.observe(AlignedFrame(k, 0.0, 0.01, (f * 65535).astype(np.uint16), 65535.0, None, 1))
        mean = np.mean([np.round(f * 65535) / 65535 for f in frames], axis=0).astype(np.float32)
        mean[count == 0] = 0
        img, stats = d.apply(mean, count)
        assert stats["applied"]
        assert np.all(img[count == 0] == 0)
        inside = count > 0
        assert np.abs(img - truth)[inside].mean() < 0.8 * np.abs(mean - truth)[inside].mean()  # it did filter
        outs.append(img)
    assert np.abs(outs[0] - outs[1]).max() < 1e-6


def test_a_failing_denoise_writes_the_unfiltered_image_and_says_so(tmp_path, monkeypatch):
    from sssi_capture import denoise
    from sssi_capture.capture import Exposure, ExposureRequest
    from sssi_capture.sim.camera import SyntheticCamera

    def boom(self, image, count, gain=1.0):
        raise RuntimeError("filter exploded")

    monkeypatch.setattr(denoise.Denoiser, "apply", boom)
    events = []
    with SyntheticCamera(SimConfig(width=320, height=240, n_frames=4, photons_full=150, brightness=0.3)) as cam:
        out = Exposure(cam, ExposureRequest(n_frames=4, name="dn", denoise="auto"), tmp_path,
                       emit=lambda k, p: events.append((k, p))).run()
    dn = out.summary["denoise"]
    assert dn["applied"] is False and "filter exploded" in dn["error"]
    assert any(p.get("stage") == "denoise" for k, p in events if k == "error")
    assert (tmp_path / "dn.tiff").exists()


@pytest.mark.parametrize("weighted", [False, True])
def test_the_filter_never_reads_memory_it_did_not_write(monkeypatch, weighted):
    """`--denoise auto` on a 584x388 frame (RubberWhale) printed "RuntimeWarning: invalid value
    encountered in add": a grid's tiles were added onto the padding past the first grid's, left as
    np.empty gave it (garbage, NaN when the heap held NaN). The image was right; the warning, and the
    sum over whatever was there, were not. Here np.empty gives signalling NaNs (what the heap held
    there: adding to one raises the invalid-operation flag), and warnings are errors."""
    import warnings

    import sssi_capture.denoise as dn

    real_empty = np.empty

    def garbage(*a, **k):
        arr = real_empty(*a, **k)
        if arr.dtype == np.float32:
            arr.view(np.uint32)[...] = 0x7FA00000  # a signalling NaN's bits
        return arr

    monkeypatch.setattr(dn.np, "empty", garbage)
    rng = np.random.default_rng(3)
    img = (0.3 + rng.normal(0, 0.02, (196, 131))).astype(np.float32)  # neither side a multiple of 8
    inv = np.full(img.shape, 0.25, np.float32)

    def noise(mean, inv_t):
        return np.full(mean.shape, 0.02 ** 2, np.float32) * inv_t

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        out = wiener_dct(img, inv, noise, gate=(1.3, 2.5) if weighted else None, weighted=weighted)
    assert np.isfinite(out).all()
