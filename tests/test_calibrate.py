"""Calibration frames (sssi_capture/calibrate.py) against the simulated sensor's truths
(sssi_capture/sim/sensor.py): masters built by `sssi master`, applied in the Bayer domain before
registration, at a dim and a bright light level; dark scaling, hot pixels, flats; mismatches;
the sidecar and the daemon's [calibration] settings."""
import json
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from sssi_capture.calibrate import Calibration, CalibrationConfig, load_master
from sssi_capture.cli import main as cli_main
from sssi_capture.frames import Frame
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.sim.sensor import SensorConfig, calibration_frame

LEVELS = {"dim": dict(brightness=0.1, photons_full=1500.0), "bright": dict(brightness=0.6, photons_full=4000.0)}
SENSOR = dict(bias=0.02, dark_e_per_s=3000.0, hot_pixels=40, bayer="RGGB")


def _scene(level="bright", w=320, h=240, exposure_s=0.02, **sensor) -> Scene:
    return Scene(SimConfig(width=w, height=h, color=True, bit_depth=16, n_frames=16, exposure_s=exposure_s,
                           interval_s=0.04, seed=4, sensor=SensorConfig(**{**SENSOR, **sensor}), **LEVELS[level]))


def write_fits(path: Path, frame: Frame, pattern: str | None = "RGGB", binning: int | None = 1) -> None:
    h = fits.Header()
    h["EXPTIME"] = frame.exposure_s
    if pattern:
        h["BAYERPAT"] = pattern
    if binning:
        h["XBINNING"] = h["YBINNING"] = binning
    fits.PrimaryHDU(frame.pixels, header=h).writeto(path)


def _folder(d: Path, frames, **kw) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        write_fits(d / f"f{i:03d}.fits", f, **kw)
    return d


def _masters(tmp: Path, scene: Scene, dark_exposure_s=None, rule="median", n=16) -> dict[str, Path]:
    tmp.mkdir(parents=True, exist_ok=True)
    """bias, dark and flat masters through `sssi master`, from the scene's sensor."""
    out = {}
    _folder(tmp / "bias", [calibration_frame(scene, "bias", i) for i in range(n)])
    _folder(tmp / "dark", [calibration_frame(scene, "dark", i, exposure_s=dark_exposure_s) for i in range(n)])
    _folder(tmp / "flat", [calibration_frame(scene, "flat", i, exposure_s=0.001) for i in range(n)])
    for kind, extra in (("bias", []), ("dark", ["--rule", rule]), ("flat", ["--bias", str(tmp / "bias.fits")])):
        out[kind] = tmp / f"{kind}.fits"
        assert cli_main(["master", kind, str(tmp / kind), "-o", str(out[kind]), "-q", *extra]) == 0
    return out


def test_sensor_with_nothing_on_renders_the_plain_frame():
    plain = SimConfig(width=160, height=120, bit_depth=16, n_frames=2, seed=3)
    a = Scene(plain).frame(1)
    b = Scene(plain.model_copy(update={"sensor": SensorConfig()})).frame(1)
    np.testing.assert_array_equal(a.pixels, b.pixels)  # same noise stream: bursts compare pixel for pixel


def test_hot_pixels_are_fixed_to_the_sensor_and_wander_in_the_scene():
    sc = _scene(hot_pixels=40, dark_e_per_s=0.0)
    idx = sc.sensor.hot_index
    a, b = sc.frame(0).pixels.ravel(), sc.frame(7).pixels.ravel()
    assert idx.size == 40 and a[idx].min() > 0.4 * 65535 and b[idx].min() > 0.4 * 65535
    assert np.median(a) < 0.3 * 65535
    assert not np.allclose(sc.true_transform(7), sc.true_transform(0), atol=0.5)  # the scene moved under them


@pytest.mark.parametrize("level", ["dim", "bright"])
def test_masters_calibrate_frames_to_the_truth(level, tmp_path):
    scene = _scene(level, cosmic_rays=20)  # hits in the darks too: the kappa-sigma master drops them
    m = _masters(tmp_path, scene, rule="kappa-sigma")
    dark = load_master(m["dark"], "dark")
    assert dark.layout.value == "bayer_rggb" and dark.exposure_s == pytest.approx(0.02)
    true_dark = scene.sensor.true_dark(0.02)
    one_dark_noise = np.std(calibration_frame(scene, "dark", 99).pixels / 65535 - true_dark)
    not_hot = np.ones(true_dark.size, bool)
    not_hot[scene.sensor.hot_index] = False
    err = (dark.data - true_dark).ravel()[not_hot]
    assert abs(err.mean()) < 0.05 * one_dark_noise and err.std() < 0.5 * one_dark_noise  # residual dark < noise
    assert np.abs(err).max() < 8 * one_dark_noise  # no cosmic ray left in the master
    cal = Calibration.load(CalibrationConfig(bias=m["bias"], dark=m["dark"]))
    assert set(scene.sensor.hot_index) <= set(cal.hot_index) and cal.hot_index.size < 60
    # A light frame against the same frame from a sensor without dark, bias or hot pixels (same photon noise).
    clean = Scene(scene.cfg.model_copy(update={"sensor": SensorConfig(bayer="RGGB")})).frame(3)
    light = scene.frame(3)
    out = cal.apply(light)
    assert out.pixel_format.layout.is_bayer and out.metadata["calibrated"]
    resid = (out.pixels.astype(np.float64) - clean.pixels) / 65535
    shot = np.sqrt(np.mean(clean.pixels) / 65535 / scene.cfg.photons_full)
    dark_shot = np.sqrt(np.mean(true_dark - 0.02) / scene.cfg.photons_full)  # the light's own dark-current noise
    assert abs(resid.mean()) < 0.05 * shot, (resid.mean(), shot)
    robust = 1.4826 * np.median(np.abs(resid - np.median(resid)))  # the light's cosmic rays are not calibration's
    assert robust < 1.2 * dark_shot, (robust, dark_shot)  # what is left is the light's own dark noise
    pattern = true_dark.ravel()[not_hot] - true_dark.ravel()[not_hot].mean()

    def slope(r):  # how much of the dark's pixel pattern is left in a frame
        r = r.ravel()[not_hot]
        return float(np.dot(r - r.mean(), pattern) / np.dot(pattern, pattern))

    raw_resid = (light.pixels.astype(np.float64) - clean.pixels) / 65535
    assert abs(slope(resid)) < 0.05 and slope(raw_resid) > 0.9  # residual dark << noise; uncalibrated: all there
    assert raw_resid.mean() > 0.02
    hot = np.abs(resid.ravel()[scene.sensor.hot_index])
    assert np.median(hot) < 3 * np.hypot(shot, dark_shot)  # cosmetic correction: the hot pixels are gone


def test_flat_field_is_flat_within_one_percent(tmp_path):
    scene = _scene(vignetting=0.3, hot_pixels=0)
    m = _masters(tmp_path, scene)
    cal = Calibration.load(CalibrationConfig(bias=m["bias"], flat=m["flat"]))
    lit = calibration_frame(scene, "flat", 500, exposure_s=0.001, level=0.4)  # a uniformly lit frame
    for frame, flat_ok in ((cal.apply(lit), True), (lit, False)):
        v = frame.pixels.astype(np.float64) / 65535 - (0 if flat_ok else 0.02)
        for y in (0, 1):
            for x in (0, 1):
                site = v[y::2, x::2]
                blocks = site[:112, :160].reshape(7, 16, 10, 16).mean(axis=(1, 3))
                spread = blocks.max() / blocks.min() - 1
                assert (spread < 0.01) == flat_ok, (flat_ok, spread)
    rec = cal.record()
    assert rec["flat"] == str(m["flat"]) and len(rec["flat_levels"]) == 4


def test_a_dark_whose_exposure_reads_0_is_subtracted_unscaled(tmp_path):
    """EXPTIME = 0 (a bias given as --dark, or a writer that put 0) must not divide by zero."""
    from astropy.io import fits

    scene = _scene(exposure_s=0.01, hot_pixels=0)
    m = _masters(tmp_path, scene, dark_exposure_s=0.04)
    with fits.open(m["dark"], mode="update") as h:
        h[0].header["EXPTIME"] = 0.0
    cal = Calibration.load(CalibrationConfig(dark=m["dark"]))
    out = cal.apply(scene.frame(2))
    assert "calibration_error" not in out.metadata and cal.record()["frames_refused"] == 0


def test_a_dark_of_another_exposure_is_scaled_with_the_bias(tmp_path):
    scene = _scene(exposure_s=0.01, hot_pixels=0)
    m = _masters(tmp_path, scene, dark_exposure_s=0.04)
    cal = Calibration.load(CalibrationConfig(bias=m["bias"], dark=m["dark"]))
    clean = Scene(scene.cfg.model_copy(update={"sensor": SensorConfig(bayer="RGGB")})).frame(2)
    out = cal.apply(scene.frame(2))
    resid = (out.pixels.astype(np.float64) - clean.pixels) / 65535
    shot = np.sqrt(np.mean(clean.pixels) / 65535 / scene.cfg.photons_full)
    assert abs(resid.mean()) < 0.05 * shot
    assert cal.record()["dark_scale"] == {"0.01": 0.25}
    # Without a bias the dark cannot be scaled: the frame is refused, saying how to fix it.
    no_bias = Calibration.load(CalibrationConfig(dark=m["dark"]))
    refused = no_bias.apply(scene.frame(2))
    assert "needs a master bias (--bias" in refused.metadata["calibration_error"]
    assert no_bias.record()["frames_refused"] == 1


def _lights(tmp: Path, scene: Scene, n: int, **kw) -> Path:
    return _folder(tmp / "lights", [scene.frame(k) for k in range(n)], **kw)


@pytest.mark.parametrize("case", ["size", "pattern", "binning"])
def test_mismatched_masters_are_an_error_naming_both_files(case, tmp_path, capsys):
    scene = _scene()
    dark = _folder(tmp_path / "dark", [calibration_frame(scene, "dark", i) for i in range(3)],
                   pattern="BGGR" if case == "pattern" else "RGGB", binning=2 if case == "binning" else 1)
    assert cli_main(["master", "dark", str(dark), "-o", str(tmp_path / "dark.fits"), "-q"]) == 0
    if case == "size":
        other = _scene(w=352)
        lights = _lights(tmp_path, other, 3)
    else:
        lights = _lights(tmp_path, scene, 3)
    out = tmp_path / "o"
    out.mkdir()
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(lights), "-o", str(out / "r.fits"), "--dark", str(tmp_path / "dark.fits"), "-q"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "dark.fits" in err and "f000.fits" in err
    assert {"size": "352x240", "pattern": "Bayer pattern", "binning": "binned 1x1"}[case] in err
    assert not list(out.iterdir())  # nothing written
    # Two masters that disagree: named both, at load.
    bias = _folder(tmp_path / "bias", [calibration_frame(_scene(w=352), "bias", i) for i in range(3)])
    assert cli_main(["master", "bias", str(bias), "-o", str(tmp_path / "bias.fits"), "-q"]) == 0
    with pytest.raises(SystemExit):
        cli_main(["stack", str(lights), "-o", str(out / "r.fits"), "--dark", str(tmp_path / "dark.fits"),
                  "--bias", str(tmp_path / "bias.fits"), "-q"])
    err = capsys.readouterr().err
    assert "bias.fits" in err and "dark.fits" in err


def test_a_master_from_mixed_frames_names_the_odd_file(tmp_path, capsys):
    scene = _scene()
    d = _folder(tmp_path / "dark", [calibration_frame(scene, "dark", i) for i in range(3)])
    write_fits(d / "odd.fits", calibration_frame(_scene(w=352), "dark", 0))
    with pytest.raises(SystemExit) as e:
        cli_main(["master", "dark", str(d), "-o", str(tmp_path / "m.fits")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "odd.fits" in err and "f000.fits" in err
    assert not (tmp_path / "m.fits").exists()


def test_stack_with_calibration_and_kappa_sigma_end_to_end(tmp_path, capsys):
    scene = _scene(vignetting=0.25, trail_frames=(5,), w=480, h=360)
    m = _masters(tmp_path, scene)
    lights = _lights(tmp_path, scene, 16)
    clean = Scene(scene.cfg.model_copy(update={"sensor": SensorConfig(bayer="RGGB")}))
    clean_lights = _folder(tmp_path / "clean", [clean.frame(k) for k in range(16)])
    truth = scene.tripod_truth()
    r = {}
    runs = (("plain", lights, []), ("clean", clean_lights, []),
            ("cal", lights, ["--dark", str(m["dark"]), "--bias", str(m["bias"]), "--flat", str(m["flat"]),
                             "--merge", "kappa-sigma"]))
    for name, src, extra in runs:
        out = tmp_path / f"{name}.fits"
        assert cli_main(["stack", str(src), "-o", str(out), "--no-blur", "-q", *extra]) == 0
        img = np.moveaxis(fits.getdata(out), 0, -1)
        if name == "cal":  # the flat is normalised to 1 at its median: the result is that much darker
            img = img / np.median(scene.sensor.true_flat())
        d = (img - truth)[30:-30, 30:-30]
        r[name] = 10 * np.log10(1 / np.mean(d * d))
    # Bias, dark, hot pixels, vignetting and the trail gone: as good as the burst of a perfect sensor.
    assert r["cal"] > r["clean"] - 0.3 and r["plain"] < r["clean"] - 2, r  # (the demosaic limits all three)
    err = capsys.readouterr().err
    assert "sssi: calibrated 16 frames (bias, dark, flat;" in err and "sssi: kappa-sigma: " in err
    side = json.loads((tmp_path / "cal.json").read_text())
    c = side["calibration"]
    assert c["dark"] == str(m["dark"]) and c["flat"] == str(m["flat"]) and c["bias"] == str(m["bias"])
    assert c["frames_calibrated"] == 16 and c["hot_pixels"] >= 40 and c["hot_pixels_corrected"] == 16 * c["hot_pixels"]
    assert c["dark_scale"] == {"0.02": 1.0} and c["domain"] == "bayer mosaic"
    assert side["merge"]["rule"] == "kappa-sigma" and side["merge"]["samples_rejected"] > 0
    assert side["calibration_config"]["dark"] == str(m["dark"])
    plain = json.loads((tmp_path / "plain.json").read_text())
    assert plain["merge"] == {"rule": "mean"} and "calibration" not in plain


def test_daemon_settings_take_a_calibration_section(tmp_path):
    from sssi_capture.service.config import SettingsError, load_settings

    scene = _scene()
    m = _masters(tmp_path, scene, n=3)
    cfg = tmp_path / "sssi.toml"
    cfg.write_text(f'[stack]\nmerge = "winsorized"\n[calibration]\ndark = "{m["dark"]}"\nflat = "{m["flat"]}"\n')
    p = load_settings(cfg).pipeline
    assert p.calibration.dark == m["dark"] and p.calibration.flat == m["flat"] and p.stack.merge == "winsorized"
    cfg.write_text(f'[calibration]\ndark = "{tmp_path / "none.fits"}"\n')
    with pytest.raises(SettingsError, match="sssi master dark"):
        load_settings(cfg)
    cfg.write_text('[calibration]\ndarks = "x.fits"\n')
    with pytest.raises(SettingsError, match="unknown setting 'calibration.darks'"):
        load_settings(cfg)


@pytest.mark.slow
def test_a_real_daemon_calibrates_and_rejects_from_its_toml(tmp_path):
    from daemon_util import running_daemon

    from sssi_capture.service.client import DaemonError

    sim = dict(width=320, height=240, color=True, bit_depth=16, exposure_s=0.02, interval_s=0.04, seed=4,
               sensor={**SENSOR, "trail_frames": [3]})
    scene = Scene(SimConfig(**sim))
    m = _masters(tmp_path, scene, n=5)
    cfg = {"fake": {"sim": sim, "realtime": False}, "stack": {"merge": "kappa-sigma"},
           "calibration": {"dark": str(m["dark"]), "bias": str(m["bias"]), "flat": str(m["flat"])}}
    with running_daemon(tmp_path / "d", cfg) as (proc, ready, c):
        res = c.expose(n_frames=12, name="cal", blur_fill="off")
        s = res["summary"]
        assert s["frames_accepted"] == 12 and s["calibration"]["frames_calibrated"] == 12
        assert s["calibration"]["dark"] == str(m["dark"]) and s["calibration"]["hot_pixels"] >= 40
        assert s["merge"]["rule"] == "kappa-sigma" and s["merge"]["samples_rejected_high"] > 0
    # Masters that do not fit each other: the exposure is refused naming both, the daemon goes on.
    other = _masters(tmp_path / "small", _scene(w=160, h=120), n=3)
    cfg["calibration"]["bias"] = str(other["bias"])
    with running_daemon(tmp_path / "e", cfg) as (proc, ready, c):
        with pytest.raises(DaemonError) as e:
            c.expose(n_frames=3, name="bad", blur_fill="off")
        assert e.value.code == "bad_calibration" and "bias.fits" in e.value.message and "dark.fits" in e.value.message
        assert c.call("ping")["pong"]


def test_rgb_frames_from_16_bit_pngs_are_calibrated_per_colour_plane(tmp_path):
    import cv2

    scene = _scene(bayer=None, vignetting=0.2, hot_pixels=20)
    for kind, n in (("bias", 5), ("dark", 8), ("flat", 8)):
        d = tmp_path / kind
        d.mkdir()
        for i in range(n):
            f = calibration_frame(scene, kind, i, exposure_s=0.001 if kind == "flat" else None)
            cv2.imwrite(str(d / f"{i:02d}.png"), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR))
        extra = ["--bias", str(tmp_path / "bias.fits")] if kind == "flat" else []
        assert cli_main(["master", kind, str(d), "-o", str(tmp_path / f"{kind}.fits"), "-q", *extra]) == 0
    cal = Calibration.load(CalibrationConfig(bias=tmp_path / "bias.fits", dark=tmp_path / "dark.fits",
                                             flat=tmp_path / "flat.fits"))
    assert cal.record()["domain"] == "rgb" and len(cal.flat_levels) == 3
    # PNG carries no exposure: the dark is applied as it is, and said so (no scale)
    lit = calibration_frame(scene, "flat", 77, exposure_s=0.02, level=0.4)
    out = cal.apply(lit.replace(pixels=lit.pixels.copy()))
    v = out.pixels.astype(np.float64) / 65535
    blocks = v[:224, :320].reshape(7, 32, 10, 32, 3).mean(axis=(1, 3))
    assert (blocks.max(axis=(0, 1)) / blocks.min(axis=(0, 1)) - 1).max() < 0.01  # flat per colour within 1 %
    assert cal.record()["dark_exposure_s"] is None and cal.record()["dark_scale"] == {}
    hot = np.unravel_index(scene.sensor.hot_index, v.shape[:2])
    assert np.abs(v[hot] - np.median(v, axis=(0, 1))).max() < 0.05  # hot pixels corrected in every plane


def test_masters_that_cannot_say_they_are_a_mosaic_take_the_frames_pattern(tmp_path):
    import cv2

    scene = _scene(vignetting=0.2)
    for kind in ("bias", "dark", "flat"):
        d = tmp_path / kind
        d.mkdir()
        for i in range(5):  # 16-bit PNGs: no BAYERPAT
            f = calibration_frame(scene, kind, i, exposure_s=0.001 if kind == "flat" else None)
            cv2.imwrite(str(d / f"{i:02d}.png"), f.pixels)
        extra = ["--bias", str(tmp_path / "bias.fits")] if kind == "flat" else []
        assert cli_main(["master", kind, str(d), "-o", str(tmp_path / f"{kind}.fits"), "-q", *extra]) == 0
    cal = Calibration.load(CalibrationConfig(**{k: tmp_path / f"{k}.fits" for k in ("bias", "dark", "flat")}))
    assert cal.record()["domain"] == "mono" and len(cal.flat_levels) == 1
    out = cal.apply(scene.frame(1))
    assert out.metadata["calibrated"] and out.pixel_format.layout.value == "bayer_rggb"
    rec = cal.record()
    assert rec["domain"] == "bayer mosaic" and len(rec["flat_levels"]) == 4  # per Bayer site, from the frame
    assert set(scene.sensor.hot_index) <= set(cal.hot_index)


def test_masters_from_raw_files_in_the_domain_libraw_gives(tmp_path):
    pytest.importorskip("pidng")
    from dng import dng_bytes, mosaic_rggb

    rng = np.random.default_rng(1)
    d = tmp_path / "dark"
    d.mkdir()
    for i in range(4):
        rgb = np.clip(0.05 + 0.01 * rng.standard_normal((64, 96, 3)), 0, 1)
        (d / f"d{i}.dng").write_bytes(dng_bytes(mosaic_rggb(rgb)))
    assert cli_main(["master", "dark", str(d), "-o", str(tmp_path / "dark.fits"), "-q"]) == 0
    m = load_master(tmp_path / "dark.fits", "dark")
    assert m.data.shape == (32, 48, 3) and m.layout.value == "rgb"  # half-size RGB, as `stack` decodes RAW
    cal = Calibration.load(CalibrationConfig(dark=tmp_path / "dark.fits"))
    cal.check_file(d / "d0.dng")  # a light of the same camera fits
    (tmp_path / "big.dng").write_bytes(dng_bytes(mosaic_rggb(np.full((80, 96, 3), 0.3))))
    with pytest.raises(ValueError, match=r"big\.dng is 48x40x3 but .*dark\.fits is 48x32x3"):
        cal.check_file(tmp_path / "big.dng")


def _with_temp(folder: Path, temp_c: float) -> Path:
    for f in folder.glob("*.fits"):
        with fits.open(f, mode="update") as h:
            h[0].header["CCD-TEMP"] = temp_c
    return folder


def test_a_dark_of_another_sensor_temperature_is_named_in_a_warning(tmp_path, capsys):
    """Dark current doubles every ~6 degC: darks of a cooled camera taken warm do not fit its lights.
    The master kept no CCD-TEMP and the dark was applied without a word (as Siril's own, which
    carries it, too)."""
    scene = _scene()
    dark = _with_temp(_folder(tmp_path / "dark", [calibration_frame(scene, "dark", i) for i in range(3)]), 20.0)
    assert cli_main(["master", "dark", str(dark), "-o", str(tmp_path / "dark.fits"), "-q"]) == 0
    assert fits.getheader(tmp_path / "dark.fits")["CCD-TEMP"] == pytest.approx(20.0)
    lights = _with_temp(_lights(tmp_path, scene, 3), -10.0)
    capsys.readouterr()
    assert cli_main(["stack", str(lights), "-o", str(tmp_path / "r.fits"), "--dark", str(tmp_path / "dark.fits"),
                     "--no-blur", "-q"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "dark.fits" in err and "20" in err and "-10" in err, err
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["calibration"]["dark_temperature_c"] == pytest.approx(20.0)
    # lights at the dark's temperature: no warning
    _with_temp(lights, 19.0)
    assert cli_main(["stack", str(lights), "-o", str(tmp_path / "r2.fits"), "--dark", str(tmp_path / "dark.fits"),
                     "--no-blur", "-q"]) == 0
    assert "temperature" not in capsys.readouterr().err


def test_a_master_from_a_kept_12_bit_burst_is_in_the_cameras_full_scale(tmp_path, capsys):
    """Darks taken with the daemon (``keep_raw``) are kept as 16-bit TIFFs holding the camera's
    12-bit counts, with ``bit_depth`` 12 and the Bayer layout in burst.json, which `sssi stack`
    reads; `sssi master` did not: the master dark was 16x too faint (a fraction of 65535, where
    the lights' full scale is 4095) and called mono, so the lights were under-subtracted silently."""
    from sssi_capture.capture import _RawKeeper

    sc = Scene(SimConfig(width=160, height=120, color=True, bit_depth=12, n_frames=4, exposure_s=0.02,
                         interval_s=0.04, seed=4, sensor=SensorConfig(bias=0.02, dark_e_per_s=3000.0, bayer="RGGB")))
    keeper = _RawKeeper(tmp_path / "darks.burst", lambda *a: None)
    for i in range(5):
        keeper.keep(calibration_frame(sc, "dark", i))
    keeper.close()
    assert json.loads((tmp_path / "darks.burst" / "burst.json").read_text())["bit_depth"] == 12
    assert cli_main(["master", "dark", str(tmp_path / "darks.burst"), "-o", str(tmp_path / "dark.fits"), "-q"]) == 0
    m = load_master(tmp_path / "dark.fits", "dark")
    true = sc.sensor.true_dark(0.02)
    assert np.median(m.data) == pytest.approx(np.median(true), rel=0.05), (np.median(m.data), np.median(true))
    assert m.layout.value == "bayer_rggb" and fits.getheader(tmp_path / "dark.fits")["BAYERPAT"] == "RGGB"
    assert m.exposure_s == pytest.approx(0.02)  # from burst.json: a TIFF of a buffer says none


def test_a_master_from_a_kept_mono_12_bit_burst_is_in_the_cameras_full_scale(tmp_path):
    """The same for a Mono12 camera, whose burst.json records bit_depth 12 but no layout."""
    from sssi_capture.capture import _RawKeeper
    from sssi_capture.frames import Encoding, Frame, Layout, PixelFormat

    keeper = _RawKeeper(tmp_path / "darks.burst", lambda *a: None)
    for i in range(3):
        keeper.keep(Frame(pixels=np.full((24, 32), 2000 + i, np.uint16), seq=i, t_start_s=i * 0.1, exposure_s=0.05,
                          pixel_format=PixelFormat(Layout.MONO, 12), encoding=Encoding.LINEAR))
    keeper.close()
    assert cli_main(["master", "dark", str(tmp_path / "darks.burst"), "-o", str(tmp_path / "dark.fits"), "-q"]) == 0
    m = load_master(tmp_path / "dark.fits", "dark")
    assert np.median(m.data) == pytest.approx(2001 / 4095, rel=1e-3) and m.layout.value == "mono"


def test_sssi_master_on_a_folder_that_is_not_there_says_so(tmp_path, capsys):
    """`sssi master dark darks -o dark.fits` with no folder `darks` said "darks is not a folder of
    dark frames", as if the files in it were the wrong kind: it says the folder is not there, or
    that a file was given, and writes nothing."""
    from sssi_capture.cli import main as cli_main

    with pytest.raises(SystemExit) as e:
        cli_main(["master", "dark", str(tmp_path / "darks"), "-o", str(tmp_path / "dark.fits")])
    assert e.value.code == 2 and f"{tmp_path / 'darks'}: no such folder" in capsys.readouterr().err
    (tmp_path / "one.fits").write_bytes(b"")
    with pytest.raises(SystemExit) as e:
        cli_main(["master", "dark", str(tmp_path / "one.fits"), "-o", str(tmp_path / "dark.fits")])
    assert e.value.code == 2 and "is a file: give the folder holding the dark frames" in capsys.readouterr().err
    assert not (tmp_path / "dark.fits").exists()
