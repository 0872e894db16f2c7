"""The registration stage per frame, serially: ``IncrementalStacker.prepare`` alone (issue #17).

    python bench/bench_prepare.py [--quick] [--passes N] [--case NAME ...] [--against TREE]

The frames are ``bench_floor.py``'s (the real-time camera's renderer, shake 8 px / 0.4 deg,
seed 1), 40 per case; the reference is ``add(frames[0])``, then ``prepare`` runs on the other 39
in order with no commit: the registration thread of ``TwoStage``, alone. ``prepare_ms``: median
over the passes of a pass's mean per-frame time; ``align_ms``: median of the reports'
``timings_ms["align"]``; ``iterations_per_frame``: the reports' mean.

``--against TREE`` (a checkout holding ``sssi_capture/``, e.g. the main branch) times that tree's
stacker in the same process, pass for pass alternately with this one, first one then the other
(so a busy machine slows both alike), and adds per case ``against_prepare_ms``, ``saving_us_per_frame`` (median of the
pairs' differences, and their spread) and the equality of the two: the largest matrix difference
(relative to the largest entry, and in px at the frame's corners) and whether every frame's
iteration count and registration (a matrix, or refused) are the same.
"""
from __future__ import annotations

import argparse
import importlib
import os
import pickle
import shutil
import sys
import tempfile
import time

import numpy as np

from _util import emit

import cv2  # noqa: E402

from sssi_capture.sim.scene import Scene, SimConfig  # noqa: E402
from sssi_capture import stacker as this_stacker  # noqa: E402

CASES = {  # name: (SimConfig fields, StackConfig fields)
    "1080p mono8": (dict(width=1920, height=1080, color=False, bit_depth=8), {}),
    "1280x1024 mono16": (dict(width=1280, height=1024, color=False, bit_depth=16), {}),
    "1080p rgb8": (dict(width=1920, height=1080, color=True, bit_depth=8), {}),
    "1080p mono8 sprite": (dict(width=1920, height=1080, color=False, bit_depth=8, sprite=True), {}),
    "1080p mono8 pan subject": (dict(width=1920, height=1080, color=False, bit_depth=8, sprite=True, pan=True),
                                dict(align_to="subject")),
}


def load_against(tree: str):
    """``TREE/sssi_capture`` imported under another name (its modules import each other
    relatively), so that both stackers run in this process."""
    src = os.path.join(tree, "sssi_capture")
    if not os.path.isfile(os.path.join(src, "stacker.py")):
        raise SystemExit(f"--against {tree}: no sssi_capture/stacker.py there; give a checkout's top folder")
    tmp = tempfile.mkdtemp(prefix="bench_prepare_")
    shutil.copytree(src, os.path.join(tmp, "sssi_against"), ignore=shutil.ignore_patterns("__pycache__"))
    sys.path.insert(0, tmp)
    return importlib.import_module("sssi_against.stacker"), tmp


class _Renamed(pickle.Unpickler):
    def find_class(self, module, name):
        return super().find_class(module.replace("sssi_capture", "sssi_against", 1), name)


def one_pass(stacker_mod, frames, stack_cfg: dict):
    st = stacker_mod.IncrementalStacker(stacker_mod.StackConfig(**stack_cfg))
    st.add(frames[0])
    total, out = 0.0, []
    for f in frames[1:]:
        t0 = time.perf_counter()
        prep = st.prepare(f)
        total += time.perf_counter() - t0
        rep = prep.report
        # A matrix: registered (acceptance is decided at commit, which this stage does not run).
        out.append((None if prep.matrix is None else np.array(prep.matrix, float), rep.iterations,
                    prep.matrix is not None, rep.timings_ms.get("align", 0.0)))
    return total * 1e3 / (len(frames) - 1), out


def equality(a: list, b: list, shape: tuple[int, int]) -> dict:
    h, w = shape
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    rel = px = 0.0
    for x, y in zip(a, b):
        if x[0] is None or y[0] is None:
            continue
        rel = max(rel, float(np.abs(x[0] - y[0]).max() / np.abs(x[0]).max()))
        pa, pb = x[0][:2] @ corners, y[0][:2] @ corners
        if x[0].shape[0] == 3:
            pa, pb = pa / (x[0][2] @ corners), pb / (y[0][2] @ corners)
        px = max(px, float(np.abs(pa - pb).max()))
    return {"max_matrix_diff_rel": rel, "max_corner_diff_px": px,
            "iterations_identical": all(x[1] == y[1] for x, y in zip(a, b)),
            "registered_identical": all(x[2] == y[2] for x, y in zip(a, b))}


def run_case(name: str, passes: int, against) -> dict:
    sim, stack_cfg = CASES[name]
    sc = Scene(SimConfig(**sim, n_frames=40, shake_px=8, shake_deg=0.4, photons_full=2000, subsamples=3, seed=1))
    frames = [sc.fast_frame(k) for k in range(40)]
    other = None if against is None else _Renamed(__import__("io").BytesIO(pickle.dumps(frames))).load()
    one_pass(this_stacker, frames, stack_cfg)  # warm-up (first-touch buffers, OpenCV's threads)
    if against is not None:
        one_pass(against, other, stack_cfg)
    mine, theirs, res_mine, res_theirs = [], [], None, None
    for i in range(passes):
        # Which goes first swaps every pass: in trials with a fixed order the 1080p saving read
        # 0.27 ms with this tree second and 0.49 ms with it first, so the order matters.
        for who in ((0, 1) if i % 2 == 0 else (1, 0)):
            if who == 0:
                t, res_mine = one_pass(this_stacker, frames, stack_cfg)
                mine.append(t)
            elif against is not None:
                t, res_theirs = one_pass(against, other, stack_cfg)
                theirs.append(t)
    out = {"case": name, "prepare_ms": round(float(np.median(mine)), 3),
           "prepare_ms_each_pass": [round(t, 3) for t in mine],
           "align_ms": round(float(np.median([r[3] for r in res_mine])), 3),
           "iterations_per_frame": round(float(np.mean([r[1] for r in res_mine])), 2),
           "registered": sum(r[2] for r in res_mine), "frames": len(res_mine)}
    if against is not None:
        d = (np.array(theirs) - np.array(mine)) * 1e3
        out.update({"against_prepare_ms": round(float(np.median(theirs)), 3),
                    "saving_us_per_frame": round(float(np.median(d))),
                    "saving_us_min_max": [round(float(d.min())), round(float(d.max()))],
                    **equality(res_theirs, res_mine, frames[0].shape)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="3 passes, the first two cases")
    ap.add_argument("--passes", type=int, default=9)
    ap.add_argument("--case", action="append", choices=sorted(CASES), help="only these cases")
    ap.add_argument("--against", metavar="TREE", help="also time TREE's sssi_capture, alternately, and compare")
    a = ap.parse_args()
    names = a.case or (list(CASES)[:2] if a.quick else list(CASES))
    passes = 3 if a.quick else a.passes
    against, tmp = (None, None) if a.against is None else load_against(a.against)
    try:
        cases = [run_case(n, passes, against) for n in names]
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    emit({"benchmark": "registration_prepare_serial", "cpus": os.cpu_count(), "opencv_threads": cv2.getNumThreads(),
          "passes": passes, "against": a.against, "cases": cases})


if __name__ == "__main__":
    main()
