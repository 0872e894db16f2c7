"""Registration with moving content and perspective, and the exposure-timing estimate (issue 12).

    python bench/bench_registration.py [--quick]

Prints one JSON object, each figure beside its target:

- ``align_ms_per_frame``: registration alone (small grey copy -> matrix) of 1080p mono frames,
  today's plain least squares (``robust=False``) and the robust fit, timed frame by frame
  alternately in one run (so a busy machine slows both alike); the target is on the median of
  the per-frame differences. On a static burst the gate keeps the plain fit (the difference is
  the gate's own cost); with half the frame moving the robust fit does the work.
- ``registration_rms_px``: corner RMS error against the simulator's true transforms, 1080p.
- ``timing_estimate``: ``estimate_duty`` on seven 1080p frames, per burst (median of runs).

``bench_stack.py`` has the stacking engine's per-frame targets (align + accumulate, pipelined).
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from bench._util import emit  # noqa: E402
from sssi_capture.align import Aligner, corner_rms_error, small_grey  # noqa: E402
from sssi_capture.sim.scene import Scene, SimConfig, half_moving, moving_share  # noqa: E402
from sssi_capture.stacker import default_align_factor  # noqa: E402
from sssi_capture.timing import estimate_duty  # noqa: E402


def render(cfg: SimConfig):
    sc = Scene(cfg)
    return sc, [sc.frame(k) for k in range(cfg.n_frames)]


def align_case(name: str, cfg: SimConfig, model: str, repeats: int) -> dict:
    sc, frames = render(cfg)
    f = default_align_factor(frames[0].shape)
    smalls = [small_grey(fr.pixels, f) for fr in frames]
    plain = Aligner(smalls[0], f, frames[0].shape, model=model, robust=False)
    robust = Aligner(smalls[0], f, frames[0].shape, model=model, robust=True)
    t_plain, t_robust, diffs = [], [], []
    for _ in range(repeats):
        for s in smalls[1:]:
            t0 = time.perf_counter()
            plain.align(s)
            t1 = time.perf_counter()
            robust.align(s)
            t2 = time.perf_counter()
            t_plain.append((t1 - t0) * 1e3)
            t_robust.append((t2 - t1) * 1e3)
            diffs.append((t2 - t1 - (t1 - t0)) * 1e3)
    truths = [sc.true_transform(k) for k in range(cfg.n_frames)]
    errs = {}
    for label, a in (("plain", Aligner(smalls[0], f, frames[0].shape, model=model, robust=False)),
                     ("robust", Aligner(smalls[0], f, frames[0].shape, model=model, robust=True))):
        e = []
        for k, s in enumerate(smalls[1:], 1):
            e.append(corner_rms_error(a.align(s).matrix, truths[k], frames[0].shape))
        errs[label] = round(float(np.sqrt(np.mean(np.square(e)))), 4)
    return {"case": name, "model": model, "size": f"{cfg.width}x{cfg.height}", "frames_timed": len(diffs),
            "moving_share": round(moving_share(sc, cfg.n_frames // 2), 3),
            "plain_ms_median": round(float(np.median(t_plain)), 3),
            "robust_ms_median": round(float(np.median(t_robust)), 3),
            "extra_ms_median": round(float(np.median(diffs)), 3), "extra_ms_target": 1.5,
            "meets_target": bool(np.median(diffs) <= 1.5) if model == "euclidean" else None,
            "rms_px": errs}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    a = ap.parse_args()
    import cv2

    reps = 2 if a.quick else 5
    static = SimConfig(width=1920, height=1080, n_frames=12, shake_px=8, shake_deg=0.4, photons_full=2000, seed=1)
    pitching = SimConfig(width=1920, height=1080, n_frames=8, shake_px=8, shake_deg=0.4, photons_full=2000, seed=3,
                         shake_tilt_deg=1.5, focal_length_px=1200)
    cases = [align_case("static (bench_stack's burst)", static, "euclidean", reps),
             align_case("half the frame moving", half_moving(1920, 1080), "euclidean", reps),
             align_case("pitching wide angle", pitching, "homography", reps),
             align_case("pitching, half moving", half_moving(1920, 1080, shake_tilt_deg=1.5, focal_length_px=1200),
                        "homography", max(1, reps // 2))]
    rms_targets = {"half the frame moving": 0.15, "pitching wide angle": 0.2}
    registration = {c["case"]: {"rms_px": c["rms_px"]["robust"], "target_px": rms_targets.get(c["case"]),
                                "meets_target": (c["rms_px"]["robust"] <= rms_targets[c["case"]]
                                                 if c["case"] in rms_targets else None)} for c in cases}
    # Timing: seven frames of a 1080p burst with its exposure half the period (0.5).
    period = 1 / 30
    tcfg = SimConfig(width=1920, height=1080, n_frames=7, interval_s=period, exposure_s=0.5 * period, shake_px=6,
                     shake_deg=0.3, photons_full=3000, seed=5, subsamples=24, sprite=True, sprites=2,
                     sprite_speed_px_s=640, sprite_radius_px=130, rotator=True)
    _, tframes = render(tcfg)
    from sssi_capture.timing import TimingConfig

    timing = {"size": "1920x1080", "frames": 7, "true_duty": 0.5, "ms_target": 50.0}
    for label, tc in (("default (up to 3 triples, stops at confidence 0.6)", TimingConfig()),
                      ("one triple", TimingConfig(max_triples=1))):
        estimate_duty(tframes, tc)  # warm-up (flow objects, caches)
        runs, est = [], None
        for _ in range(3 if a.quick else 7):
            t0 = time.perf_counter()
            est = estimate_duty(tframes, tc)
            runs.append((time.perf_counter() - t0) * 1e3)
        timing[label] = {"duty": est.duty, "confidence": est.confidence, "outlines": est.outlines,
                         "triples": len({p["frame"] for p in est.per_outline}),
                         "ms_per_burst_median": round(float(np.median(runs)), 2),
                         "ms_per_burst_min": round(float(np.min(runs)), 2),
                         "meets_target": bool(np.median(runs) <= 50.0)}
    emit({"benchmark": "registration", "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                                                    "opencv": cv2.__version__, "numpy": np.__version__,
                                                    "load_1min": round(os.getloadavg()[0], 2)},
          "align_ms_per_frame": cases, "registration_rms_px": registration, "timing_estimate": timing})


if __name__ == "__main__":
    main()
