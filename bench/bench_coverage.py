"""The mean's border weights at shutter close: ``coverage_map`` (the frames' summed warp weight
in the border strips) against ``count_map`` (whole frames), which it is added to.

    python bench/bench_coverage.py [--quick] [--reps N]

The maps are made from hand-held-like transforms (shift up to ``shake_px``, roll up to 0.5 deg),
as ``IncrementalStacker.mean`` makes them; nothing per frame changes, so this is the whole cost.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from _util import PeakRSS, emit

from sssi_capture.stacker import IncrementalStacker


def matrices(n: int, w: int, h: int, shake_px: float, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = [np.eye(3)[:2]]
    for _ in range(n - 1):
        a = np.deg2rad(rng.uniform(-0.5, 0.5))
        c, s = np.cos(a), np.sin(a)
        cx, cy = (w - 1) / 2, (h - 1) / 2
        dx, dy = rng.uniform(-shake_px, shake_px, 2)
        out.append(np.array([[c, -s, cx - c * cx + s * cy + dx], [s, c, cy - s * cx - c * cy + dy]]))
    return out


def case(name: str, w: int, h: int, n: int, shake_px: float, reps: int) -> dict:
    st = IncrementalStacker()
    st._shape = (h, w)
    st._matrices = matrices(n, w, h, shake_px)
    counts, covers = [], []
    with PeakRSS() as mem:
        for _ in range(reps):
            t = time.perf_counter()
            count = st.count_map()
            counts.append((time.perf_counter() - t) * 1e3)
            t = time.perf_counter()
            st.coverage_map(count)
            covers.append((time.perf_counter() - t) * 1e3)
    return {"case": name, "frames": n, "count_map_ms_median": round(float(np.median(counts)), 2),
            "coverage_map_ms_median": round(float(np.median(covers)), 2),
            "coverage_map_ms_max": round(float(np.max(covers)), 2),
            "peak_rss_above_start_mb": round((mem.peak - mem.start) / 2 ** 20, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1080p only, 3 repetitions")
    ap.add_argument("--reps", type=int, default=7)
    a = ap.parse_args()
    reps = 3 if a.quick else a.reps
    rows = [case("1080p, 16 frames, 7 px shake", 1920, 1080, 16, 7.0, reps)]
    if not a.quick:
        rows.append(case("24 MP, 48 frames, 12 px shake", 6000, 4000, 48, 12.0, reps))
        rows.append(case("2048x16 strip, 16 frames, 1.5 px shake", 2048, 16, 16, 1.5, reps))
    emit({"bench": "coverage", "reps": reps, "results": rows})


if __name__ == "__main__":
    main()
