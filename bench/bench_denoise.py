"""--denoise auto: time added at shutter close, and what it gains against the simulator's truth.

    python bench/bench_denoise.py [--quick]

"added_close_s" is the time of the denoiser's ``apply`` on the final image (noise-model fit and
the DCT-tile filter), the only work it adds at close; "meter_ms_per_frame" is what its observer
adds to each frame (a strided sample of the aligned frame), timed separately on the same frames.
The quality cases are small (480x360) dim / bright scenes compared with the tripod truth; the
timing cases are dim, so that the filter really runs (a bright scene skips most of it).
"""
from __future__ import annotations

import argparse
import gc
import os
import time

import numpy as np

from _util import emit

from sssi_capture.denoise import Denoiser
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import IncrementalStacker, StackConfig


def psnr(a, b, m):
    return float(10 * np.log10(1.0 / max(float(np.mean((a[m] - b[m]) ** 2)), 1e-20)))


def stack(frames):
    d = Denoiser()
    st = IncrementalStacker(StackConfig(min_correlation=0.2), observer=d.meter)
    for f in frames:
        st.add(f)
    plain = st.finish()
    return d, plain


def timing_case(w, h, n=10, reps=3):
    cfg = SimConfig(width=w, height=h, n_frames=min(n, 4), color=True, photons_full=150, brightness=0.3,
                    shake_px=4, subsamples=1, seed=5)
    sc = Scene(cfg)
    pool = [sc.frame(k) for k in range(cfg.n_frames)]
    del sc
    gc.collect()
    frames = [pool[k % len(pool)].replace(seq=k, t_start_s=k * cfg.interval_s) for k in range(n)]
    d, plain = stack(frames)
    from sssi_capture.frames import AlignedFrame
    from sssi_capture.denoise import NoiseMeter
    meter = NoiseMeter()
    img16 = (np.clip(plain.image, 0, 1) * 65535).astype(np.uint16)
    t = time.perf_counter()
    for k in range(n):
        meter.observe(AlignedFrame(k, 0.0, 0.01, img16, 65535.0, None, 1))
    meter_ms = (time.perf_counter() - t) / n * 1e3
    times, cpu, stats = [], [], None
    for _ in range(reps):
        image = plain.image.copy()
        t, c = time.perf_counter(), time.process_time()
        _, stats = d.apply(image, plain.count, plain.gain)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    # CPU seconds (all threads) do not depend on what else runs: on an idle machine the wall time
    # lies between half of them (both threads busy throughout) and all of them.
    return {"size": f"{w}x{h} rgb", "frames": n, "added_close_s_median": round(float(np.median(times)), 4),
            "added_close_s_all": [round(x, 4) for x in times], "cpu_s_median": round(float(np.median(cpu)), 4),
            "meter_ms_per_frame": round(meter_ms, 3),
            "applied": stats.get("applied"), "mean_strength": stats.get("mean_strength")}


def quality_case(name, **sim):
    cfg = SimConfig(width=480, height=360, n_frames=10, shake_px=4, exposure_s=0.01, interval_s=0.04, seed=21, **sim)
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(cfg.n_frames)]
    truth = sc.tripod_truth()
    m = np.zeros(truth.shape[:2], bool)
    m[24:-24, 24:-24] = True
    d, plain = stack(frames)
    img, stats = d.apply(plain.image.copy(), plain.count, plain.gain)
    off, auto = psnr(plain.image, truth, m), psnr(img, truth, m)
    return {"case": name, "psnr_off_db": round(off, 2), "psnr_auto_db": round(auto, 2), "gain_db": round(auto - off, 2),
            "applied": stats.get("applied"), "median_snr_of_mean": stats.get("median_snr_of_mean")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="skip the 24 MP case, one repetition")
    a = ap.parse_args()
    out = {"benchmark": "denoise", "cpus": os.cpu_count()}
    out["quality"] = [
        {**quality_case("dim static, rich texture", photons_full=150, brightness=0.3), "target_gain_db": 1.5},
        {**quality_case("dim text page", photons_full=40, brightness=0.3, texture="text"), "target_gain_db": 1.5},
        {**quality_case("bright textured, colour", photons_full=4000, brightness=0.6, color=True),
         "target": "|gain| <= 0.1 dB"},
    ]
    out["close_1080p"] = {**timing_case(1920, 1080, reps=1 if a.quick else 3), "target_s": 0.5}
    if not a.quick:
        out["close_24mp"] = {**timing_case(6000, 4000, reps=2), "target_s": 3.0}
    emit(out)


if __name__ == "__main__":
    main()
