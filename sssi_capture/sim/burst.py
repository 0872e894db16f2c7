"""``sssi simulate``: write a simulated burst and its truths to a folder."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..output import atomic_write_bytes, write_json, write_tiff
from .scene import Scene, SimConfig


def write_burst(cfg: SimConfig, out_dir: Path, truths: bool = True, progress=None) -> dict:
    """Render ``cfg`` into ``out_dir``: frame_NNNN.png (8-bit) or .tiff (12/16-bit), burst.json,
    truth_tripod.tiff, truth_handheld.tiff (linear float32) and truth_moving.png; a panning burst
    also truth_tracking.tiff (the camera that follows the sprite) and its box in the first frame."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if any(out_dir.glob("frame_*")):
        raise FileExistsError(f"{out_dir} already holds frames; choose an empty folder")
    scene = Scene(cfg)
    files = []
    for k in range(cfg.n_frames):
        fr = scene.frame(k)
        pix = fr.pixels if fr.pixels.ndim == 2 else cv2.cvtColor(fr.pixels, cv2.COLOR_RGB2BGR)
        ext = ".png" if cfg.bit_depth == 8 else ".tiff"  # 12-bit codes go in a 16-bit TIFF; burst.json says bit_depth
        ok, buf = cv2.imencode(ext, pix)
        if not ok:
            raise OSError(f"could not encode frame {k}")
        name = f"frame_{k:04d}{ext}"
        atomic_write_bytes(out_dir / name, buf.tobytes())
        files.append(name)
        if progress:
            progress(k + 1, cfg.n_frames)
    meta = {
        "source": "sssi simulate",
        "sim": cfg.model_dump(mode="json"),
        "exposure_s": cfg.exposure_s,
        "interval_s": cfg.interval_s,
        "encoding": cfg.resolved_encoding.value,
        "bit_depth": cfg.bit_depth,
        "t_start_s": [k * cfg.interval_s for k in range(cfg.n_frames)],
        "files": files,
        "true_transforms": [scene.true_transform(k)[:2].round(6).tolist() for k in range(cfg.n_frames)],
    }
    if cfg.pan:
        meta["subject_box_px"] = [round(v, 1) for v in scene.sprite_box()]
        meta["subject_transforms"] = [scene.subject_transform(k)[:2].round(6).tolist() for k in range(cfg.n_frames)]
    if truths and cfg.stars is None:  # a star field's truth is its transforms (and stars), not an image
        write_tiff(out_dir / "truth_tripod.tiff", scene.tripod_truth())
        write_tiff(out_dir / "truth_handheld.tiff", scene.handheld_truth())
        ok, buf = cv2.imencode(".png", scene.moving_mask().astype(np.uint8) * 255)
        atomic_write_bytes(out_dir / "truth_moving.png", buf.tobytes())
        if cfg.pan:
            write_tiff(out_dir / "truth_tracking.tiff", scene.tracking_truth())
    write_json(out_dir / "burst.json", meta)
    return meta
