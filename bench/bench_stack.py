"""Per-frame align + accumulate time and alignment accuracy (issue: stacking engine).

    python bench/bench_stack.py [--quick]

Prints one JSON object. Frames come from the simulated camera. ``ms_per_frame_*`` is the
latency of one ``IncrementalStacker.add`` (small grey copy, registration, linearise, warp,
accumulate) on one thread; ``pipelined_ms_per_frame`` is the sustained cost per frame as
``capture.run_exposure`` runs it (``TwoStage``: registration overlapping warp + sum), which
is what decides whether the stacker keeps up with a camera. Targets are judged on that.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from sssi_capture.align import corner_rms_error  # noqa: E402
from sssi_capture.sim.scene import Scene, SimConfig  # noqa: E402
from sssi_capture.stacker import IncrementalStacker, TwoStage  # noqa: E402


def run_case(width, height, color, n_frames, repeats, seed=1):
    cfg = SimConfig(width=width, height=height, color=color, n_frames=n_frames, shake_px=8, shake_deg=0.4,
                    photons_full=2000, subsamples=1 if width * height > 4e6 else 3, seed=seed)
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(n_frames)]
    truths = [sc.true_transform(k) for k in range(n_frames)]
    times, errs = [], []
    for _ in range(repeats):
        st = IncrementalStacker()
        for k, f in enumerate(frames):
            t0 = time.perf_counter()
            rep = st.add(f)
            dt = time.perf_counter() - t0
            if k:
                times.append(dt * 1e3)
                errs.append(corner_rms_error(np.array(rep.matrix), truths[k], f.shape))
            assert rep.accepted, rep.detail
        st.finish()
    # Sustained rate the way the capture pipeline runs it: registration on a helper
    # thread overlapping warp + accumulate (TwoStage), frames fed back to back.
    rates = []
    for _ in range(repeats):
        st = IncrementalStacker()
        st.add(frames[0])
        ts = TwoStage(st)
        t0 = time.perf_counter()
        ts.run(frames[1:])
        rates.append((time.perf_counter() - t0) * 1e3 / (len(frames) - 1))
    return {"pipelined_ms_per_frame": round(float(np.median(rates)), 3),"size": f"{width}x{height}", "format": "rgb8" if color else "mono8", "frames_timed": len(times),
            "ms_per_frame_median": round(float(np.median(times)), 3),
            "ms_per_frame_p90": round(float(np.percentile(times, 90)), 3),
            "align_rms_px": round(float(np.sqrt(np.mean(np.square(errs)))), 4),
            "align_max_px": round(float(np.max(errs)), 4)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="skip the 24 MP case")
    a = ap.parse_args()
    import cv2

    cases = [run_case(1920, 1080, False, 12, 5), run_case(1920, 1080, True, 12, 5)]
    if not a.quick:
        cases.append(run_case(6000, 4000, True, 5, 2))
    targets = {"1920x1080 mono8": 5.0, "1920x1080 rgb8": 10.0, "6000x4000 rgb8": 150.0}
    for c in cases:
        c["target_ms"] = targets[f"{c['size']} {c['format']}"]
        c["meets_target"] = c["pipelined_ms_per_frame"] <= c["target_ms"]
    print(json.dumps({"benchmark": "align_accumulate", "machine": {"cpus": os.cpu_count(),
                      "python": platform.python_version(), "opencv": cv2.__version__, "numpy": np.__version__},
                      "cases": cases, "align_rms_target_px": 0.1}, indent=2))


if __name__ == "__main__":
    main()
