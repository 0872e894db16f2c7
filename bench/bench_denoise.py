"""--denoise auto: time added at shutter close, and what it gains against the simulator's truth.

    python bench/bench_denoise.py [--quick] [--against /work/main]

"added_close_s" is the time of the denoiser's ``apply`` on the final image (noise-model fit and
the DCT-tile filter), the only work it adds at close; "meter_ms_per_frame" is what its observer
adds to each frame (a strided sample of the aligned frame), timed separately on the same frames.
The quality cases are small (480x360) dim / bright scenes compared with the tripod truth; the
timing cases are dim, so that the filter really runs (a bright scene skips most of it).

``--against DIR`` also runs another checkout's ``sssi_capture/denoise.py`` on the same stacked
images, its repetitions interleaved with this one's (on a loaded machine, the same minute is the
only fair comparison); its figures are under ``"against"`` in each case.
"""
from __future__ import annotations

import argparse
import gc
import importlib.util
import os
import time

import numpy as np

from _util import emit

from sssi_capture.denoise import Denoiser
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import IncrementalStacker, StackConfig


def load_denoise(checkout: str):
    """Another checkout's denoise module, imported beside this one's (its relative imports resolve
    to this checkout's package: the frames' dataclasses are the same)."""
    path = os.path.join(checkout, "sssi_capture", "denoise.py")
    if not os.path.isfile(path):
        raise SystemExit(f"--against: no {path}; give the root of a checkout")
    spec = importlib.util.spec_from_file_location("sssi_capture._denoise_against", path)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "sssi_capture"
    spec.loader.exec_module(mod)
    return mod


def timed_apply(denoiser_cls, meter, plain):
    d = denoiser_cls()
    d.meter = meter  # only read at close
    image = plain.image.copy()
    t, c = time.perf_counter(), time.process_time()
    out, stats = d.apply(image, plain.count, plain.gain)
    return out, stats, time.perf_counter() - t, time.process_time() - c


def psnr(a, b, m):
    return float(10 * np.log10(1.0 / max(float(np.mean((a[m] - b[m]) ** 2)), 1e-20)))


def stack(frames):
    d = Denoiser()
    st = IncrementalStacker(StackConfig(min_correlation=0.2), observer=d.meter)
    for f in frames:
        st.add(f)
    plain = st.finish()
    return d, plain


def timing_case(w, h, n=10, reps=3, against=None):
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
    impls = {"this": Denoiser} if against is None else {"this": Denoiser, "against": against.Denoiser}
    times, cpu, stats = {k: [] for k in impls}, {k: [] for k in impls}, {}
    for _ in range(reps):
        for k, cls in impls.items():  # interleaved: both see the same moments of the machine's load
            _, stats[k], wall, c = timed_apply(cls, d.meter, plain)
            times[k].append(wall)
            cpu[k].append(c)
    # CPU seconds (all threads) do not depend on what else runs: on an idle machine the wall time
    # lies between half of them (both threads busy throughout) and all of them.

    def figures(k):
        return {"added_close_s_median": round(float(np.median(times[k])), 4),
                "added_close_s_all": [round(x, 4) for x in times[k]], "cpu_s_median": round(float(np.median(cpu[k])), 4),
                "applied": stats[k].get("applied"), "mean_strength": stats[k].get("mean_strength")}

    out = {"size": f"{w}x{h} rgb", "frames": n, **figures("this"), "meter_ms_per_frame": round(meter_ms, 3)}
    if against is not None:
        out["against"] = figures("against")
    return out


def quality_case(name, against=None, **sim):
    cfg = SimConfig(width=480, height=360, n_frames=10, shake_px=4, exposure_s=0.01, interval_s=0.04, seed=21, **sim)
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(cfg.n_frames)]
    truth = sc.tripod_truth()
    m = np.zeros(truth.shape[:2], bool)
    m[24:-24, 24:-24] = True
    d, plain = stack(frames)
    img, stats, _, _ = timed_apply(Denoiser, d.meter, plain)
    off, auto = psnr(plain.image, truth, m), psnr(img, truth, m)
    out = {"case": name, "psnr_off_db": round(off, 2), "psnr_auto_db": round(auto, 2), "gain_db": round(auto - off, 2),
           "applied": stats.get("applied"), "median_snr_of_mean": stats.get("median_snr_of_mean")}
    if against is not None:
        img_a, stats_a, _, _ = timed_apply(against.Denoiser, d.meter, plain)
        out["against"] = {"psnr_auto_db": round(psnr(img_a, truth, m), 2), "gain_db": round(psnr(img_a, truth, m) - off, 2)}
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="skip the 24 MP case, one repetition")
    ap.add_argument("--against", metavar="DIR", help="also run this checkout's denoise.py, interleaved")
    a = ap.parse_args()
    against = load_denoise(a.against) if a.against else None
    out = {"benchmark": "denoise", "cpus": os.cpu_count()}
    if against is not None:
        out["against"] = os.path.abspath(a.against)
    out["quality"] = [
        {**quality_case("dim static, rich texture", against, photons_full=150, brightness=0.3), "target_gain_db": 1.5},
        {**quality_case("dim text page", against, photons_full=40, brightness=0.3, texture="text"), "target_gain_db": 1.5},
        {**quality_case("bright textured, colour", against, photons_full=4000, brightness=0.6, color=True),
         "target": "|gain| <= 0.1 dB"},
    ]
    out["close_1080p"] = {**timing_case(1920, 1080, reps=1 if a.quick else 3, against=against), "target_s": 0.5}
    if not a.quick:
        out["close_24mp"] = {**timing_case(6000, 4000, reps=2 if against is None else 4, against=against), "target_s": 3.0}
    emit(out)


if __name__ == "__main__":
    main()
