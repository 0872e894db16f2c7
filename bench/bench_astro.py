"""Astro targets of issue 14 (calibration frames, outlier rejection).

    python bench/bench_astro.py [--quick] [--repeats N]

Prints one JSON object with two parts:

* ``speed``: 1304x976 Bayer RGGB 12-bit frames (an ASI224-class camera) from the simulated
  sensor (bias, dark current, 40 hot pixels, vignetting, a trail), calibrated (bias, dark, flat,
  hot-pixel correction), registered and stacked, pipelined through ``TwoStage`` as the capture
  pipeline runs it; ms per frame for the mean and for kappa-sigma, demosaicked and Bayer-half.
  Calibration alone (``Calibration.apply``) is timed too, and the same frames uncalibrated with
  the mean (what calibration adds). Target: <= 50 ms per frame, calibrated.
* ``quality``: a 16-frame burst with a trail in one frame and 40 hot pixels against the same burst
  without them (same photon noise), PSNR against the noise-free tripod truth. Targets: kappa-sigma
  on the dirty burst within 0.3 dB of the clean burst's mean; kappa-sigma on the clean burst at
  most 0.3 dB below its mean. Mono 16-bit, so that the demosaic does not cap the PSNR.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from _util import emit  # noqa: E402
from sssi_capture.calibrate import Calibration, CalibrationConfig, build_master, write_master  # noqa: E402
from sssi_capture.sim.scene import Scene, SimConfig  # noqa: E402
from sssi_capture.sim.sensor import SensorConfig, calibration_frame  # noqa: E402
from sssi_capture.stacker import IncrementalStacker, StackConfig, TwoStage  # noqa: E402

W, H = 1304, 976
SENSOR = dict(bias=0.02, dark_e_per_s=800.0, hot_pixels=40, vignetting=0.25, trail_frames=(5,), bayer="RGGB")


def _masters(scene: Scene, folder: Path, n: int) -> CalibrationConfig:
    from astropy.io import fits

    paths = {}
    for kind in ("bias", "dark", "flat"):
        d = folder / kind
        d.mkdir()
        for i in range(n):
            f = calibration_frame(scene, kind, i, exposure_s=0.001 if kind == "flat" else None)
            h = fits.Header({"EXPTIME": f.exposure_s, "BAYERPAT": "RGGB"})
            fits.PrimaryHDU(f.pixels, header=h).writeto(d / f"{i:03d}.fits")
        extra = {"bias": paths["bias"]} if kind == "flat" else {}
        master, info = build_master(sorted(d.iterdir()), kind, **extra)
        paths[kind] = write_master(folder / f"{kind}.fits", master, info)
    return CalibrationConfig(**paths)


def speed(n_frames: int, repeats: int) -> dict:
    cfg = SimConfig(width=W, height=H, color=True, bit_depth=12, n_frames=n_frames, exposure_s=0.02, interval_s=0.04,
                    shake_px=6, shake_deg=0.3, photons_full=4000, subsamples=1, seed=2, sensor=SensorConfig(**SENSOR))
    scene = Scene(cfg)
    frames = [scene.frame(k) for k in range(n_frames)]
    out: dict = {"size": f"{W}x{H}", "format": "bayer_rggb12", "frames_timed": n_frames - 1}
    with tempfile.TemporaryDirectory() as tmp:
        cal_cfg = _masters(scene, Path(tmp), 8)
        cal = Calibration.load(cal_cfg)
        ts = []
        for f in frames * max(1, repeats):
            t0 = time.perf_counter()
            cal.apply(f)
            ts.append((time.perf_counter() - t0) * 1e3)
        out["calibrate_only_ms_median"] = round(float(np.median(ts)), 3)
        for bayer in ("demosaic", "half"):
            for merge in ("uncalibrated", "mean", "kappa-sigma"):
                rates = []
                for _ in range(repeats):
                    # "uncalibrated": the same frames, mean, no calibration: what calibration adds
                    plain = merge == "uncalibrated"
                    st = IncrementalStacker(StackConfig(bayer=bayer, merge="mean" if plain else merge),
                                            calibration=None if plain else Calibration.load(cal_cfg))
                    assert st.add(frames[0]).accepted
                    two = TwoStage(st)
                    t0 = time.perf_counter()
                    reps = two.run(frames[1:])
                    rates.append((time.perf_counter() - t0) * 1e3 / (n_frames - 1))
                    assert all(r.accepted for r in reps), [r.detail for r in reps if not r.accepted]
                    t1 = time.perf_counter()
                    st.finish()
                    close_ms = (time.perf_counter() - t1) * 1e3
                out[f"pipelined_ms_per_frame_{bayer}_{merge}"] = round(float(np.median(rates)), 3)
                out[f"finish_ms_{bayer}_{merge}"] = round(close_ms, 1)
    out["target_ms"] = 50.0
    out["meets_target"] = all(v <= 50.0 for k, v in out.items()
                              if k.startswith("pipelined_ms_per_frame") and "uncalibrated" not in k)
    return out


def _psnr(img: np.ndarray, truth: np.ndarray, margin: int = 30) -> float:
    d = (img - truth)[margin:-margin, margin:-margin]
    return float(10 * np.log10(1.0 / np.mean(d.astype(np.float64) ** 2)))


def quality(width: int, height: int) -> dict:
    def burst(**sensor):
        return Scene(SimConfig(width=width, height=height, n_frames=16, bit_depth=16, seed=7, shake_px=6,
                               shake_deg=0.3, photons_full=2000, brightness=0.5, sensor=SensorConfig(**sensor)))

    def stack(scene: Scene, merge: str) -> tuple[float, dict]:
        st = IncrementalStacker(StackConfig(merge=merge))
        for k in range(16):
            st.add(scene.frame(k))
        r = st.finish()
        return _psnr(r.image, truth), r.merge

    clean, dirty = burst(), burst(hot_pixels=40, trail_frames=(5,))
    truth = clean.tripod_truth()
    res: dict = {"size": f"{width}x{height}", "frames": 16, "format": "mono16",
                 "dirty": "a trail in frame 5 of 16 and 40 hot pixels (fixed to the sensor)"}
    for name, scene in (("clean", clean), ("dirty", dirty)):
        for merge in ("mean", "kappa-sigma", "winsorized"):
            db, stats = stack(scene, merge)
            res[f"{name}_{merge}_db"] = round(db, 3)
            if merge != "mean":
                res[f"{name}_{merge}_rejected_fraction"] = stats["rejected_fraction"]
    base = res["clean_mean_db"]
    res["dirty_kappa_sigma_vs_clean_mean_db"] = round(res["dirty_kappa-sigma_db"] - base, 3)
    res["clean_kappa_sigma_vs_clean_mean_db"] = round(res["clean_kappa-sigma_db"] - base, 3)
    res["dirty_mean_vs_clean_mean_db"] = round(res["dirty_mean_db"] - base, 3)
    res["meets_targets"] = (res["dirty_kappa_sigma_vs_clean_mean_db"] >= -0.3
                            and res["clean_kappa_sigma_vs_clean_mean_db"] >= -0.3)
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer frames, one repeat, the quality case at half size")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    import cv2

    sp = speed(6 if a.quick else 17, 1 if a.quick else a.repeats)
    q = quality(W // 2, H // 2) if a.quick else quality(W, H)
    emit({"benchmark": "astro", "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                                            "opencv": cv2.__version__, "numpy": np.__version__},
          "speed": sp, "quality": q})


if __name__ == "__main__":
    main()
