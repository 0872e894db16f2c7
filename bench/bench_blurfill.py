"""Blur fill: latency at shutter close, memory, speed and quality against the paper's method.

    python bench/bench_blurfill.py [--quick]

Frames are fed to the stacker at the camera's pace (the simulated burst's interval), so the
auto fill's background work overlaps capture as it does in the daemon; "latency" is the time
from the last frame's accumulation to the final image in memory (stacker finish + fill finish).
"""
from __future__ import annotations

import argparse
import gc
import os
import time

import cv2
import numpy as np

from _util import PeakRSS, emit

from sssi_capture.blurfill import BlurConfig, make_blur_fill
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import IncrementalStacker


def psnr(a, b, m):
    return float(10 * np.log10(1.0 / max(float(np.mean((a[m] - b[m]) ** 2)), 1e-20)))


def run(frames, mode, interval_s=0.0, cfg=None):
    bf = make_blur_fill(mode, cfg)
    st = IncrementalStacker(observer=bf)
    for f in frames:
        t = time.perf_counter()
        st.add(f)
        left = interval_s - (time.perf_counter() - t)
        if left > 0:
            time.sleep(left)
    t0 = time.perf_counter()
    plain = st.finish()
    img, stats = (plain.image, {}) if bf is None else bf.finish(plain)
    return img, stats, time.perf_counter() - t0


def latency_case(w, h, n, interval_s, sprite_r, px_per_gap=40.0):
    cfg = SimConfig(width=w, height=h, n_frames=n, color=True, sprite=True, rotator=True, shake_px=6,
                    sprite_speed_px_s=px_per_gap / interval_s, sprite_radius_px=sprite_r, rotator_dps=30 / (interval_s * 10),
                    exposure_s=interval_s / 4, interval_s=interval_s, subsamples=1 if w * h > 4e6 else 3, seed=7)
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(n)]
    moving = sc.moving_mask() if w * h <= 4e6 else None
    del sc
    gc.collect()
    img, stats, lat = run(frames, "auto", interval_s)
    return {"size": f"{w}x{h}", "frames": n, "interval_s": interval_s,
            "moving_fraction_truth": round(float(moving.mean()), 4) if moving is not None else None,
            "moving_fraction_detected": stats.get("moving_fraction"), "latency_s": round(lat, 4),
            "of_which_waiting_for_fill_worker_s": stats.get("wait_for_worker_s"),
            "of_which_fill_close_s": round(stats.get("time_s", 0.0) - stats.get("wait_for_worker_s", 0.0), 4),
            "fill_worker_s_total": stats.get("worker_s"), "S_max": stats.get("S_max"),
            "fill_applied": stats.get("applied"), "fill_error": stats.get("error")}


def memory_case(n=48):
    """48 frames of 24 MP RGB through the whole exposure, fill included; frames come from a small
    pool of distinct renders (kept as the camera would deliver them, uint8)."""
    cfg = SimConfig(width=6000, height=4000, n_frames=6, color=True, sprite=True, sprite_speed_px_s=300,
                    shake_px=8, subsamples=1, exposure_s=0.02, interval_s=0.2, seed=9)
    sc = Scene(cfg)
    pool = [sc.frame(k) for k in range(6)]
    del sc
    gc.collect()
    frames = (pool[k % 6].replace(seq=k, t_start_s=k * 0.2) for k in range(n))
    with PeakRSS() as rss:
        bf = make_blur_fill("auto")
        st = IncrementalStacker(observer=bf)
        for f in frames:
            st.add(f)
        plain = st.finish()
        st.release()  # as capture.run_exposure does
        img, stats = bf.finish(plain)
    pool_bytes = sum(f.pixels.nbytes for f in pool)
    return {"frames": n, "size": "6000x4000 rgb8", "rss_before_mb": round(rss.start / 2**20, 1),
            "rss_peak_mb": round(rss.peak / 2**20, 1), "of_which_input_pool_mb": round(pool_bytes / 2**20, 1),
            "exposure_peak_over_start_mb": round((rss.peak - rss.start) / 2**20, 1),
            "float32_all_frames_would_be_mb": round(n * 6000 * 4000 * 3 * 4 / 2**20, 1), "target_mb": 2048}


def burst_truth_and_moving(cfg: SimConfig):
    """The burst's frames, its tripod truth, and the moving region less a 24 px border."""
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(cfg.n_frames)]
    m = sc.moving_mask()
    m[:24] = m[-24:] = False
    m[:, :24] = m[:, -24:] = False
    return frames, sc.tripod_truth(), m


def paper_vs_auto():
    out = {}
    cfg = SimConfig(width=640, height=480, n_frames=10, sprite=True, rotator=True, shake_px=4, photons_full=3000,
                    sprite_speed_px_s=300, seed=11)
    frames, truth, m = burst_truth_and_moving(cfg)
    for mode in ("off", "paper", "auto"):
        img, stats, t = run(frames, mode)
        # For "auto" the fill works while frames arrive; count that work too, to compare like with like.
        work = t + (stats.get("worker_s", 0.0) if mode == "auto" else 0.0)
        out[mode] = {"psnr_moving_db": round(psnr(img, truth, m), 2), "fill_work_s": round(work, 3)}
    out["speedup_auto_vs_paper"] = round(out["paper"]["fill_work_s"] / out["auto"]["fill_work_s"], 1)
    return out


def turning_disc(w=480, h=360, dps_list=(220, 300, 350)):
    """Curved motion: a disc turning 9-14 degrees per gap, in-betweens along straight lines
    (``trajectory = linear``, the fill before arcs) against arcs (``auto``), moving-region PSNR
    against the tripod truth, and the fill's work (worker + close) for each."""
    out = []
    for dps in dps_list:
        cfg = SimConfig(width=w, height=h, n_frames=10, shake_px=4, photons_full=3000, exposure_s=0.01,
                        interval_s=0.04, rotator=True, rotator_dps=dps, seed=14)
        frames, truth, m = burst_truth_and_moving(cfg)
        row = {"size": f"{w}x{h}", "turn_deg_per_gap": round(dps * cfg.interval_s, 1)}
        for name, bc in (("off", None), ("linear", BlurConfig(trajectory="linear")), ("arcs", BlurConfig())):
            img, stats, t = run(frames, "off" if bc is None else "auto", cfg=bc)
            row[f"psnr_moving_{name}_db"] = round(psnr(img, truth, m), 2)
            if bc is not None:
                row[f"fill_work_{name}_s"] = round(t + stats.get("worker_s", 0.0), 3)
            if name == "arcs":
                regions = [r for g in stats.get("gaps", []) for r in g.get("regions", [])]
                row["regions_on_arcs"] = f"{sum(r.get('trajectory') == 'rotation' for r in regions)}/{len(regions)}"
        row["gain_arcs_over_linear_db"] = round(row["psnr_moving_arcs_db"] - row["psnr_moving_linear_db"], 2)
        out.append(row)
    return {"cases": out, "target_gain_db": 1.0}


def real_footage(step=3, n=10):
    path = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "real", "bedroom.mp4")
    if not os.path.exists(path):
        return {"skipped": "bedroom.mp4 not present"}
    from sssi_capture.drivers.fake import ReplayCamera

    with ReplayCamera(path, step=step, max_frames=n) as cam:
        frames = list(cam.frames())
    res = {}
    for mode in ("off", "auto"):
        t0 = time.perf_counter()
        img, stats, _ = run(frames, mode)
        res[mode] = {"img": img, "s": time.perf_counter() - t0, "stats": stats}
    # Static-region sharpness: Laplacian energy where the auto fill left the plain sum alone
    # versus a single frame; "kept" is the ratio of the stacked image to the frame's.
    from sssi_capture.color import frame_to_linear

    single = frame_to_linear(frames[0])
    def lap(x, mask):
        g = cv2.cvtColor(np.sqrt(np.clip(x, 0, 1)).astype(np.float32), cv2.COLOR_RGB2GRAY)
        return float(np.mean(cv2.Laplacian(g, cv2.CV_32F)[mask] ** 2))
    diff = np.abs(res["auto"]["img"] - res["off"]["img"]).max(axis=2)
    static = diff < 1e-6
    static[:20] = static[-20:] = False
    static[:, :20] = static[:, -20:] = False
    return {"burst": f"bedroom.mp4 every {step}th frame, {n} frames", "static_fraction": round(float(static.mean()), 3),
            "static_sharpness_kept_plain": round(lap(res["off"]["img"], static) / lap(single, static), 3),
            "static_sharpness_kept_auto": round(lap(res["auto"]["img"], static) / lap(single, static), 3),
            "time_s_plain": round(res["off"]["s"], 3), "time_s_auto": round(res["auto"]["s"], 3),
            "auto_moving_fraction": res["auto"]["stats"].get("moving_fraction"),
            "auto_max_motion_px": res["auto"]["stats"].get("max_motion_px")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="skip the 24 MP cases")
    ap.add_argument("--only", choices=["latency_24mp", "memory_48x24mp", "turning_disc"], help="run just one case")
    a = ap.parse_args()
    if a.only == "turning_disc":
        emit({"benchmark": "blurfill", "turning_disc": turning_disc()})
        return
    if a.only == "memory_48x24mp":
        emit({"benchmark": "blurfill", "memory_48x24mp": memory_case()})
        return
    if a.only == "latency_24mp":
        emit({"benchmark": "blurfill", "latency_24mp": {**latency_case(6000, 4000, 10, 0.2, 400), "target_s": 3.0}})
        return
    out = {"benchmark": "blurfill", "cpus": os.cpu_count()}
    out["latency_1080p"] = latency_case(1920, 1080, 10, 0.04, 130)
    out["latency_1080p"]["target_s"] = 0.3
    out["paper_vs_auto_640x480"] = paper_vs_auto()
    out["turning_disc"] = turning_disc()
    out["real_footage"] = real_footage()
    if not a.quick:
        out["latency_24mp"] = latency_case(6000, 4000, 10, 0.2, 400)
        out["latency_24mp"]["target_s"] = 3.0
        out["memory_48x24mp"] = memory_case()
    emit(out)


if __name__ == "__main__":
    main()
