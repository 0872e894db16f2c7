"""The stacker's per-frame cost against the hardware's floor, in one process and one run.

    python bench/bench_floor.py [--quick] [--reps N] [--no-aravis]

The floor is the work no implementation can skip: one ``cv2.warpAffine`` of the frame as linear
uint16 (its size and channels) into the reference view, plus one ``cv2.accumulate`` into a float32
sum, with the OpenCV threads the stacker uses. The stacker's cost is the pipelined per-frame time
(``TwoStage``: registration of frame k+1 beside the warp and sum of frame k), frames fed back to
back from memory. ``ratio`` = stacker / floor is the figure to quote; the milliseconds move with
the machine's load, the ratio much less (both are timed alternately, in the same minute).

``aravis_driver_ms``: the Aravis driver's own per-frame work (pop a filled buffer, check and wrap
it as a Frame, push it back), as CPU time of the thread that runs the driver, so that the fake
camera's generator (another thread) and the waits for it are not counted. ``stacker_plus_driver_ms``
= pipelined stacker + driver, for "keeps up with a 200 fps camera" (5 ms per frame).

``1080p mono12`` (Mono12 in 16 bits, the common machine-vision format) is ours, beside the issue's
four cases: it is held to the mono16 target, since its floor is the same warp.

``stage_ms_median``: per-frame stage times; ``early_warp`` is the registration thread's part of the
warp (``StageBalance``), and ``early_warp_share`` the share of frames it had one.

``ratio`` is the median over the reps of each rep's stacker / floor (the two timed back to back);
``ratio_of_fastest`` is the fastest stacker run over the fastest floor run. ``align_rms_px`` is
on these frames (the real-time camera's renderer); ``bench_stack.py`` gives the figure on frames
rendered in linear light, the one the issue quotes.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from _util import emit

import cv2  # noqa: E402

from sssi_capture.align import corner_rms_error  # noqa: E402
from sssi_capture.frames import Encoding, Frame, PixelFormat, Layout  # noqa: E402
from sssi_capture.sim.scene import Scene, SimConfig  # noqa: E402
from sssi_capture.stacker import IncrementalStacker, TwoStage  # noqa: E402

CASES = {  # name: (width, height, colour, bit depth, frames)
    "1080p mono8": (1920, 1080, False, 8, 40),
    "1080p mono16": (1920, 1080, False, 16, 40),
    "1080p mono12": (1920, 1080, False, 12, 40),  # Mono12 in 16 bits: the common machine-vision format
    "1280x1024 mono16": (1280, 1024, False, 16, 40),
    "1080p rgb8": (1920, 1080, True, 8, 40),
    "24MP rgb8": (6000, 4000, True, 8, 6),
}
TARGET_RATIO = {"1080p mono8": 1.5, "1080p mono16": 1.5, "1080p mono12": 1.5, "1280x1024 mono16": 1.5, "1080p rgb8": 2.0, "24MP rgb8": 2.0}


def floor_ms(frames: list[Frame], matrices: list[np.ndarray], reps: int) -> float:
    """Median per-frame time of warpAffine (uint16, the stacker's flags) + accumulate (float32)."""
    shape = frames[0].pixels.shape
    lin = [np.ascontiguousarray((f.pixels.astype(np.uint16) * (257 if f.pixels.dtype == np.uint8 else 1)))
           for f in frames]
    acc = np.zeros(shape, np.float32)
    warped = np.empty(shape, np.uint16)
    # One untimed pass, so that first-touch page faults of the two buffers (hundreds of MB at
    # 24 MP) are not counted: the stacker's are paid on its untimed reference frame too.
    cv2.warpAffine(lin[1], matrices[1].astype(np.float32), (shape[1], shape[0]), dst=warped,
                   flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    cv2.accumulate(warped, acc)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for src, m in zip(lin[1:], matrices[1:]):
            cv2.warpAffine(src, m.astype(np.float32), (shape[1], shape[0]), dst=warped,
                           flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            cv2.accumulate(warped, acc)
        times.append((time.perf_counter() - t0) * 1e3 / (len(lin) - 1))
    return float(np.median(times))


def stacker_ms(frames: list[Frame], reps: int) -> tuple[float, list[np.ndarray], dict[str, float]]:
    """Median pipelined per-frame time, the matrices found, and median per-stage timings."""
    times, matrices, stages = [], [], {}
    for _ in range(reps):
        st = IncrementalStacker()
        st.add(frames[0])
        ts = TwoStage(st)
        t0 = time.perf_counter()
        reps_ = ts.run(frames[1:])
        times.append((time.perf_counter() - t0) * 1e3 / (len(frames) - 1))
        assert all(r.accepted for r in reps_), [r.detail for r in reps_ if not r.accepted]
        matrices = [np.eye(3)[:2]] + [np.array(r.matrix) for r in reps_]
        for k in ("align", "accumulate", "observe", "total", "early_warp"):
            stages.setdefault(k, []).extend(r.timings_ms.get(k, 0.0) for r in reps_)
        stages.setdefault("early_warp_share", []).extend(float("early_warp" in r.timings_ms) for r in reps_)
    return float(np.median(times)), matrices, {k: round(float(np.mean(v) if k.endswith("_share") else np.median(v)), 3)
                                                for k, v in stages.items()}


def aravis_driver_ms(width: int, height: int, fmt: str, n: int = 300) -> float | None:
    """CPU ms per frame on the driver's thread: pop, check and wrap, push back (Aravis Fake camera)."""
    try:
        from sssi_capture.drivers.aravis import AravisCamera
    except Exception:  # PyGObject or Aravis missing: say so in the output instead
        return None
    cam = AravisCamera("Fake_1", n_buffers=64)
    with cam:
        cam.configure(width=width, height=height, pixel_format=fmt, interval_s=1 / 100, exposure_s=1 / 200)
        it = cam.frames(n_frames=n + 5)
        for _ in range(5):  # stream started, buffers circulating
            next(it)
        t0 = time.thread_time()
        got = sum(1 for _ in it)
        cpu = time.thread_time() - t0
    return cpu * 1e3 / max(got, 1)


def run_case(name: str, reps: int, aravis: bool) -> dict:
    w, h, color, bits, n = CASES[name]
    cfg = SimConfig(width=w, height=h, color=color, bit_depth=bits, n_frames=n, shake_px=8, shake_deg=0.4,
                    photons_full=2000, subsamples=1 if w * h > 4e6 else 3, seed=1)
    sc = Scene(cfg)
    # The real-time camera's renderer: the same sizes and motion as the camera frames, fast
    # enough that each timed run is long (bench_stack.py measures the alignment error on
    # frames rendered in linear light).
    frames = [sc.fast_frame(k) for k in range(n)]
    stack, matrices, stages = stacker_ms(frames, 1)  # warm-up, and the matrices for the floor
    floors, stacks = [], []
    for _ in range(reps):  # alternate, so that load changes hit both alike
        floors.append(floor_ms(frames, matrices, 1))
        s, matrices, stages = stacker_ms(frames, 1)
        stacks.append(s)
    errs = [corner_rms_error(m, sc.true_transform(k), frames[k].shape) for k, m in enumerate(matrices) if k]
    floor, stack = float(np.median(floors)), float(np.median(stacks))
    ratios = [s / f for s, f in zip(stacks, floors)]
    ratio = float(np.median(ratios))  # each rep's pair was timed back to back
    out = {"case": name, "size": f"{w}x{h}", "format": f"{'rgb' if color else 'mono'}{bits}",
           "floor_ms": round(floor, 3), "stacker_pipelined_ms": round(stack, 3), "ratio": round(ratio, 3),
           "ratio_of_fastest": round(min(stacks) / min(floors), 3),
           "target_ratio": TARGET_RATIO[name], "meets_target": ratio <= TARGET_RATIO[name],
           "ratios_each_rep": [round(r, 3) for r in ratios],
           "stage_ms_median": stages, "align_rms_px": round(float(np.sqrt(np.mean(np.square(errs)))), 4)}
    if aravis and name in ("1080p mono8", "1280x1024 mono16"):
        drv = aravis_driver_ms(w, h, "Mono8" if bits == 8 else "Mono16")
        out["aravis_driver_ms"] = None if drv is None else round(drv, 3)
        if drv is not None:
            out["stacker_plus_driver_ms"] = round(stack + drv, 3)
            out["stacker_plus_driver_target_ms"] = 5.0
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="skip the 24 MP case")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--no-aravis", action="store_true", help="skip the Aravis driver's buffer path")
    ap.add_argument("--case", action="append", choices=sorted(CASES), help="only these cases")
    a = ap.parse_args()
    names = a.case or [n for n in CASES if not (a.quick and n.startswith("24MP"))]
    cases = [run_case(n, a.reps if not n.startswith("24MP") else max(2, a.reps // 2), not a.no_aravis) for n in names]
    emit({"benchmark": "per_frame_floor", "cpus": os.cpu_count(), "opencv_threads": cv2.getNumThreads(),
          "opencv": cv2.__version__, "cases": cases})


if __name__ == "__main__":
    main()
