"""Per-frame cost of ``--align-to subject`` against ``background`` on the same 1080p panning burst.

    python bench/bench_pan.py [--quick] [--repeats N]

Prints one JSON object. Frames come from the panning simulator (``SimConfig(pan=True)``: the
camera follows a sprite, plus shake), rendered once with the real-time renderer and stacked
again and again. ``pipelined_ms_per_frame`` is the sustained cost per frame as the capture
pipeline runs it (``TwoStage``: registration overlapping warp + sum, frames back to back) from
the third frame on: the first sets the reference, and on the second ``subject`` finds the subject
once (``second_frame_ms``, a one-off, reported apart); the modes take
turns (ABC ABC ...), so that a loaded machine weighs on each alike. The target: ``subject`` adds
at most 20 % to ``background``'s per-frame cost (``ratio`` <= 1.2). Each case runs without and
with the auto blur fill observing (a subject works at twice the working resolution, so the grey
copies the fill is handed are four times larger).
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from _util import emit  # noqa: E402
from sssi_capture.blurfill import make_blur_fill  # noqa: E402
from sssi_capture.sim.scene import Scene, SimConfig  # noqa: E402
from sssi_capture.stacker import IncrementalStacker, StackConfig, TwoStage  # noqa: E402


def frames_for(width: int, height: int, color: bool, n: int, pan: bool = True):
    cfg = SimConfig(width=width, height=height, color=color, n_frames=n, sprite=True, pan=pan,
                    shake_px=8 * width / 1920, seed=5)
    sc = Scene(cfg)
    return sc, [sc.fast_frame(k) for k in range(n)]


def pipelined_ms(frames, config: StackConfig, fill: bool) -> tuple[float, float, int]:
    """Steady per-frame cost (frames 2 on, pipelined), the second frame's own cost (for ``subject``
    it finds the subject: a background registration, the flow and the subject's first fit), and
    how many frames were accepted."""
    blur = make_blur_fill("auto") if fill else None
    st = IncrementalStacker(config, observer=blur)
    st.add(frames[0])
    t0 = time.perf_counter()
    first = st.add(frames[1])
    second_ms = (time.perf_counter() - t0) * 1e3
    ts = TwoStage(st)
    t0 = time.perf_counter()
    reps = ts.run(frames[2:])
    if blur is not None:  # the fill's close is not per-frame work; its worker thread is stopped
        blur.close()
    return (time.perf_counter() - t0) * 1e3 / (len(frames) - 2), second_ms, \
        sum(r.accepted for r in reps) + 1 + first.accepted


def run_case(width, height, color, n, repeats, fill=False, pan=True):
    sc, frames = frames_for(width, height, color, n, pan)
    box = ",".join(f"{v:.0f}" for v in sc.sprite_box())
    modes = {"background": StackConfig(), "subject_box": StackConfig(align_to=f"subject:{box}"),
             "subject_detected": StackConfig(align_to="subject")}
    times = {m: [] for m in modes}
    second = {m: [] for m in modes}
    accepted = {}
    for _ in range(repeats):
        for m, c in modes.items():
            ms, ms2, acc = pipelined_ms(frames, c, fill)
            times[m].append(ms)
            second[m].append(ms2)
            accepted[m] = acc
    med = {m: float(np.median(v)) for m, v in times.items()}
    return {"size": f"{width}x{height}", "format": "rgb8" if color else "mono8", "frames": n, "repeats": repeats,
            "blur_fill": "auto (observing; its close not timed)" if fill else "off",
            "burst": "panning (the camera follows the sprite)" if pan else "hand-held, the sprite crossing",
            "pipelined_ms_per_frame": {m: round(v, 3) for m, v in med.items()},
            "pipelined_ms_all": {m: [round(x, 2) for x in v] for m, v in times.items()},
            "second_frame_ms": {m: round(float(np.median(v)), 2) for m, v in second.items()},
            "frames_accepted": accepted,
            "ratio_subject_box": round(med["subject_box"] / med["background"], 3),
            "ratio_subject_detected": round(med["subject_detected"] / med["background"], 3),
            "meets_target": max(med["subject_box"], med["subject_detected"]) <= 1.2 * med["background"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="mono only, fewer repeats")
    ap.add_argument("--no-fill", action="store_true", help="skip the cases with the blur fill observing (slow)")
    ap.add_argument("--repeats", type=int, default=None)
    a = ap.parse_args()
    import cv2

    reps = a.repeats or (2 if a.quick else 7)
    cases = [run_case(1920, 1080, False, 14, reps), run_case(1920, 1080, False, 14, reps, pan=False)]
    if not a.no_fill:
        cases.append(run_case(1920, 1080, False, 14, reps, fill=True))
    if not a.quick:
        cases += [run_case(1920, 1080, True, 14, reps), run_case(1920, 1080, True, 14, reps, pan=False)]
        if not a.no_fill:
            cases.append(run_case(1920, 1080, True, 14, reps, fill=True))
    emit({"benchmark": "align_to_subject", "target_ratio": 1.2,
          "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "opencv": cv2.__version__,
                      "numpy": np.__version__, "load_1min": os.getloadavg()[0]},
          "cases": cases})


if __name__ == "__main__":
    main()
