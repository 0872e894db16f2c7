"""Star fields: detection and match cost per frame, the stacker's per-frame cost on a star field,
and the registration success rate and error on the dim field.

    python bench/bench_stars.py [--quick] [--bayer]

``--bayer``: the same fields through an RGGB mosaic with 40 uncorrected hot pixels (a colour
camera without darks), demosaicked by the stacker; "mosaic_check" is
``stars.drop_mosaic_hot_pixels`` (the hot pixels the demosaic spreads 3x3 are not stars).

Sizes: 1304x976 (a common astronomy camera, e.g. an ASI 120/290 class sensor binned) and 1080p,
dim and bright fields, 16-bit mono. "detect" is ``stars.detect_stars`` on the frame's linear
grey copy, "match" ``stars.match_stars`` against the reference; "stack" is the whole per-frame
path of the stacker (``IncrementalStacker.add``: detection, match, gradient refinement, warp and
sum). Also: what ``stars = "auto"`` costs a burst that is not a star field (once, on its first frame).
Success: the frames with at least 8 stars above 5 sigma (the simulator's truth) that were
registered, and their corner RMS error against the true transform.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from _util import emit

from sssi_capture.align import corner_rms_error, small_grey
from sssi_capture.frames import Encoding
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import IncrementalStacker, StackConfig, default_align_factor
from sssi_capture.starreg import linear_grey, looks_like_stars
from sssi_capture.color import demosaic
from sssi_capture.sim.sensor import SensorConfig
from sssi_capture.stars import detect_stars, drop_mosaic_hot_pixels, match_stars


def case(w: int, h: int, level: str, n: int, reps: int, bayer: bool = False) -> dict:
    # ~300 px of drift and 20 degrees of field rotation over the session (scaled to n frames)
    interval = 45.0
    span = (n - 1) * interval
    cfg = SimConfig(width=w, height=h, stars=level, n_frames=n, bit_depth=16, exposure_s=5.0, interval_s=interval,
                    star_drift_px_s=(280.0 / span, 100.0 / span), star_rotation_dps=20.0 / span,
                    star_rotation_center=(0.4, 0.55), encoding=Encoding.LINEAR)
    if bayer:
        cfg = cfg.model_copy(update={"color": True, "sensor": SensorConfig(bayer="RGGB", hot_pixels=40, hot_e_per_s=2000.0)})
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(n)]
    shown = [demosaic(f) if bayer else f.pixels for f in frames]
    greys = [linear_grey(p, f) for p, f in zip(shown, frames)]
    check_ms = []
    if bayer:
        for _ in range(reps):
            for g, f in zip(greys[1:], frames[1:]):
                s = detect_stars(g)
                t = time.perf_counter()
                drop_mosaic_hot_pixels(s, f.pixels)
                check_ms.append((time.perf_counter() - t) * 1e3)
    det_ms, match_ms = [], []
    ref = detect_stars(greys[0])
    for _ in range(reps):
        for g in greys[1:]:
            t = time.perf_counter()
            s = detect_stars(g)
            t1 = time.perf_counter()
            match_stars(ref, s)
            t2 = time.perf_counter()
            det_ms.append((t1 - t) * 1e3)
            match_ms.append((t2 - t1) * 1e3)
    st = IncrementalStacker(StackConfig())
    stack_ms, reps_out = [], []
    for f in frames:
        t = time.perf_counter()
        reps_out.append(st.add(f))
        stack_ms.append((time.perf_counter() - t) * 1e3)
    eligible = [r for r in reps_out if sc.starfield.n_above(r.seq) >= 8]
    ok = [r for r in eligible if r.accepted]
    errs = [corner_rms_error(np.array(r.matrix), sc.true_transform(r.seq)[:2], (h, w)) for r in reps_out if r.accepted]
    extra = {"mosaic_check_ms_median": round(float(np.median(check_ms)), 2)} if bayer else {}
    return {"size": f"{w}x{h}", "level": level, "frames": n, "bayer": bayer, **extra, "stars_detected_median": int(np.median([r.stars for r in reps_out])),
            "stars_above_5_sigma_median": int(np.median([sc.starfield.n_above(k) for k in range(n)])),
            "detect_ms_median": round(float(np.median(det_ms)), 2), "match_ms_median": round(float(np.median(match_ms)), 2),
            "stack_ms_per_frame_median": round(float(np.median(stack_ms[1:])), 2),
            "frames_with_8_stars_above_5_sigma": len(eligible), "of_which_registered": len(ok),
            "success_rate": round(len(ok) / max(1, len(eligible)), 4),
            "registered_by": {k: sum(r.registered_by == k for r in reps_out) for k in ("stars", "stars+gradient", "gradient")},
            "error_px_rms_mean": round(float(np.mean(errs)), 4), "error_px_max": round(float(np.max(errs)), 4),
            "final_shift_px": round(float(reps_out[-1].shift_px or 0), 1),
            "final_rotation_deg": round(float(reps_out[-1].rotation_deg or 0), 3)}


def first_frame_overhead(reps: int) -> dict:
    """What a burst that is not a star field pays, once, for ``stars = "auto"``: the star-field
    test on its first frame's working copy (1080p hand-held scene)."""
    sc = Scene(SimConfig(width=1920, height=1080, n_frames=1))
    fr = sc.frame(0)
    small = small_grey(fr.pixels, default_align_factor(fr.pixels.shape[:2]))
    ms = []
    for _ in range(max(5, reps * 5)):
        t = time.perf_counter()
        verdict = looks_like_stars(small, 5.0)
        ms.append((time.perf_counter() - t) * 1e3)
    return {"scene": "1920x1080 textured, working copy " + "x".join(map(str, small.shape)), "star_field": verdict,
            "ms_median": round(float(np.median(ms)), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames, one repetition (checks that it runs)")
    ap.add_argument("--bayer", action="store_true", help="also the fields through an RGGB mosaic with hot pixels")
    a = ap.parse_args()
    n, reps = (8, 1) if a.quick else (40, 3)
    out = {"bench": "stars", "quick": a.quick, "auto_test_on_a_textured_first_frame": first_frame_overhead(reps),
           "cases": []}
    for w, h in ((1304, 976), (1920, 1080)):
        for level in ("dim", "bright"):
            out["cases"].append(case(w, h, level, n, reps))
            if a.bayer:
                out["cases"].append(case(w, h, level, n, reps, bayer=True))
    emit(out)


if __name__ == "__main__":
    main()
