"""The blur fill of a subject-tracked pan: affine warps (rigid.py) against the general renderer.

    python bench/bench_rigid.py [--quick] [--flow-scale]

Panning bursts (the camera follows the sprite, plus shake) are stacked with ``align_to subject``
and the auto fill, once with ``[blur] rigid`` (the default) and once without, and compared with
the tracking camera's truth: PSNR on the background (away from the subject and the borders) and
on the subject's disc, and the energy of neighbour differences along the pan relative to the
truth's (copies of the background, one per frame, raise it; a smooth streak keeps it near 1).
``worker_s`` is the fill worker's own time over the burst (all gaps), run serially in this
process, so the two renderers' costs can be compared; the per-frame cost in the pipeline is
``bench_pan.py``'s.

``--flow-scale``: the pan that goes on (the gaps after the first) fitted on grey copies at
``[blur] rigid_flow_short_side`` (the default, half the usual flow resolution) against the usual
flow scale (``rigid_flow_short_side = flow_short_side``): PSNR on the background and the whole
frame against the tracking truth, and the fill worker's time per gap (``worker_ms_per_gap``).
"""
from __future__ import annotations

import argparse
import os

import cv2
import numpy as np

from _util import emit

from sssi_capture.blurfill import BlurConfig, make_blur_fill  # noqa: E402
from sssi_capture.sim.scene import Scene, SimConfig  # noqa: E402
from sssi_capture.stacker import IncrementalStacker, StackConfig  # noqa: E402
from sssi_capture.subject import KeepSubject  # noqa: E402

SIZES = [(640, 480, 1), (960, 540, 2), (1920, 1080, 5)]  # width, height, seed


def psnr(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / max(float(np.mean((a[m] - b[m]) ** 2)), 1e-20)))


def along_pan(img: np.ndarray, mask: np.ndarray) -> float:
    d = np.diff(cv2.GaussianBlur(img, (0, 0), 1.0), axis=1)
    return float(np.mean(d[mask[:, 1:] & mask[:, :-1]] ** 2))


def stack(frames, cfg: BlurConfig):
    fill = make_blur_fill("auto", cfg)
    st = IncrementalStacker(StackConfig(align_to="subject"), observer=fill)
    for f in frames:
        st.add(f)
    plain = st.finish()
    region = st.subject_region()
    keep = KeepSubject(plain.image, region) if region is not None else None
    img, stats = fill.finish(plain)
    return (keep.apply(img) if keep is not None else img), stats


def pan_burst(w: int, h: int, seed: int, color: bool):
    """A panning burst of 8 frames, its tracking truth, the background mask (away from the subject
    and the borders) and each pixel's distance from the subject's centre."""
    cfg = SimConfig(width=w, height=h, color=color, n_frames=8, sprite=True, pan=True,
                    shake_px=8 * w / 1920 if w > 640 else 4, seed=seed)
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(cfg.n_frames)]
    x, y, bw, bh = sc.sprite_box()
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(xx - (x + bw / 2), yy - (y + bh / 2))
    back = np.zeros((h, w), bool)
    back[h // 12:-h // 12, w // 10:-w // 10] = True
    back &= r >= sc.sprite_r + 8
    return sc, frames, sc.tracking_truth(), back, r


def run_case(w: int, h: int, seed: int, color: bool) -> dict:
    sc, frames, truth, back, r = pan_burst(w, h, seed, color)
    disc = r < sc.sprite_r - 2
    e_truth = along_pan(truth, back)
    out = {"size": f"{w}x{h}", "format": "rgb8" if color else "mono8", "frames": len(frames)}
    for name, bc in (("affine", BlurConfig()), ("general", BlurConfig(rigid=False))):
        img, stats = stack(frames, bc)
        regions = [rg for g in stats["gaps"] for rg in g.get("regions", [])]
        out[name] = {"background_psnr_db": round(psnr(img, truth, back), 2),
                     "subject_psnr_db": round(psnr(img, truth, disc), 2),
                     "along_pan_energy_vs_truth": round(along_pan(img, back) / e_truth, 3),
                     "worker_s": round(stats["worker_s"], 3),
                     "regions_affine": sum(rg.get("trajectory") == "affine" for rg in regions),
                     "regions": len(regions)}
    out["background_db_affine_minus_general"] = round(out["affine"]["background_psnr_db"]
                                                      - out["general"]["background_psnr_db"], 2)
    out["worker_general_over_affine"] = round(out["general"]["worker_s"] / max(out["affine"]["worker_s"], 1e-9), 2)
    return out


def run_flow_scale(w: int, h: int, seed: int, color: bool) -> dict:
    _sc, frames, truth, back, _r = pan_burst(w, h, seed, color)
    every = np.ones((h, w), bool)
    out = {"size": f"{w}x{h}", "format": "rgb8" if color else "mono8", "frames": len(frames)}
    usual = BlurConfig().flow_short_side
    for name, bc in (("coarse", BlurConfig()), ("usual_scale", BlurConfig(rigid_flow_short_side=usual))):
        img, stats = stack(frames, bc)
        out[name] = {"background_psnr_db": round(psnr(img, truth, back), 2),
                     "frame_psnr_db": round(psnr(img, truth, every), 2),
                     "worker_ms_per_gap": round(1e3 * stats["worker_s"] / max(len(stats["gaps"]), 1), 1),
                     "flow_sizes": sorted({tuple(rg["flow_size"]) for g in stats["gaps"]
                                           for rg in g.get("regions", []) if "flow_size" in rg})}
    out["background_db_coarse_minus_usual"] = round(out["coarse"]["background_psnr_db"]
                                                    - out["usual_scale"]["background_psnr_db"], 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="640x480 and 960x540 mono only")
    ap.add_argument("--flow-scale", action="store_true", help="the pan that goes on: coarser flow against the usual")
    a = ap.parse_args()
    if a.flow_scale:
        sizes = [SIZES[0]] if a.quick else SIZES[1:]
        cases = [run_flow_scale(w, h, s, False) for w, h, s in sizes]
        if not a.quick:
            cases.append(run_flow_scale(1920, 1080, 5, True))
        emit({"benchmark": "rigid_flow_scale", "cpus": os.cpu_count(), "load_1min": os.getloadavg()[0],
              "cases": cases})
        return
    cases = [run_case(w, h, s, False) for w, h, s in (SIZES[:2] if a.quick else SIZES)]
    if not a.quick:
        cases.append(run_case(960, 540, 2, True))
    emit({"benchmark": "rigid_fill", "cpus": os.cpu_count(), "load_1min": os.getloadavg()[0], "cases": cases})


if __name__ == "__main__":
    main()
