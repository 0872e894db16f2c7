"""The rotating disc (the paper's Figure 5 set-up): plain aligned sum vs the blur fill vs the
tripod truth, side by side, written to docs/rotation_before_after.png, with the arc metric.

    python bench/make_figures.py
"""
from __future__ import annotations

import os

import cv2
import numpy as np

from _util import emit

from sssi_capture.blurfill import make_blur_fill
from sssi_capture.color import linear_to_srgb
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import IncrementalStacker


def arc_step_energy(img, center, radius):
    th = np.linspace(0, 2 * np.pi, 2048, endpoint=False, dtype=np.float32)
    xs = (center[0] + radius * np.cos(th)).astype(np.float32)[None, :]
    ys = (center[1] + radius * np.sin(th)).astype(np.float32)[None, :]
    prof = cv2.remap(img.astype(np.float32), xs, ys, cv2.INTER_LINEAR)[0]
    if prof.ndim > 1:
        prof = prof.mean(axis=-1)
    return float(np.mean(np.diff(np.r_[prof, prof[:1]], axis=0) ** 2))


def main():
    cfg = SimConfig(width=480, height=360, n_frames=10, shake_px=4, photons_full=3000, rotator=True, rotator_dps=120,
                    color=True, seed=14)
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(cfg.n_frames)]
    truth = sc.tripod_truth()
    out = {}
    for mode in ("off", "paper", "auto"):
        bf = make_blur_fill(mode)
        st = IncrementalStacker(observer=bf)
        for f in frames:
            st.add(f)
        plain = st.finish()
        out[mode] = plain.image if bf is None else bf.finish(plain)[0]
    inv = np.linalg.inv(sc.camera_matrix(sc.reference_pose()))
    c = (inv @ np.r_[sc.rot_center, 1.0])[:2]
    r = sc.rot_r
    x0, y0 = int(c[0] - r - 6), int(c[1] - r - 6)
    crop = lambda im: im[max(0, y0):y0 + int(2 * r + 12), max(0, x0):x0 + int(2 * r + 12)]  # noqa: E731
    tiles = [crop(out["off"]), crop(out["paper"]), crop(out["auto"]), crop(truth)]
    h = min(t.shape[0] for t in tiles)
    w = min(t.shape[1] for t in tiles)
    strip = np.concatenate([t[:h, :w] for t in tiles], axis=1)
    strip = np.round(linear_to_srgb(strip / max(float(np.percentile(strip, 99.5)), 1e-6)) * 255).astype(np.uint8)
    strip = cv2.resize(strip, (strip.shape[1] * 2, strip.shape[0] * 2), interpolation=cv2.INTER_NEAREST)
    labels = ["plain aligned sum", "paper (3.3)", "auto (ours)", "tripod truth"]
    for i, text in enumerate(labels):
        cv2.putText(strip, text, (i * w * 2 + 8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
    path = os.path.join(os.path.dirname(__file__), "..", "docs", "rotation_before_after.png")
    cv2.imwrite(path, cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
    emit({"figure": os.path.relpath(path), "arc_step_energy_at_0.7r": {
        k: round(arc_step_energy(v, c, 0.7 * r) * 1e6, 2) for k, v in {**out, "truth": truth}.items()},
        "units": "1e-6 (mean squared angular derivative along the circle; steps make it large)"})


if __name__ == "__main__":
    main()
