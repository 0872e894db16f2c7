"""Camera files in and out: metadata read per file, and what the result's ICC + EXIF cost at close.

    python bench/bench_files.py [--reps 3]

- ``meta_read_ms``: ``metadata.read_meta`` on a 24 MP camera JPEG with EXIF (written by exiv2),
  from disk, median of 50 (target <= 5 ms, so offline stacking stays decode-bound).
- ``close``: a 4-frame 24 MP JPEG burst stacked through ``sssi stack``'s pipeline (replay, blur
  fill auto), timed from shutter close to the written result (``timings_s.total`` less
  ``capture_and_stack``: finish, fill, TIFF, preview, sidecar),
  with the EXIF/XMP written by exiv2 and without (``metadata.embed`` replaced by a no-op); the
  ICC profile is written by tifffile in both. Target: the metadata adds <= 5 % to close.
- ``write``: ``output.write_result`` alone at 24 MP, with and without the EXIF/XMP step.
"""
from __future__ import annotations

import argparse
import os
import datetime
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from _util import emit

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from camera_files import camera_fields, exif_jpeg  # noqa: E402  (the tests' camera JPEGs: EXIF by libexiv2)

from sssi_capture import metadata, output
from sssi_capture.capture import Exposure, ExposureRequest, PipelineConfig
from sssi_capture.drivers.fake import ReplayCamera

W, H = 6000, 4000


def burst(folder: Path, n: int = 4) -> None:
    rng = np.random.default_rng(1)
    base = cv2.resize((rng.random((H // 16, W // 16, 3)) * 255).astype(np.uint8), (W + 64, H + 64),
                      interpolation=cv2.INTER_CUBIC)
    t0 = datetime.datetime(2026, 12, 12, 21, 0, 0, 0)
    for k in range(n):
        img = np.ascontiguousarray(base[8 + k * 3:8 + k * 3 + H, 8 + k * 2:8 + k * 2 + W])
        x = 1000 + 150 * k
        img[1500:2100, x:x + 600] = (230, 40, 40)  # something that moves between frames
        (folder / f"DSC_{k:04d}.jpg").write_bytes(
            exif_jpeg(img, camera_fields(t0 + datetime.timedelta(seconds=0.05 * k)), quality=92))


def close_time(folder: Path, out: Path, name: str) -> tuple[float, dict]:
    """Shutter close (the last frame stacked) to the result on disk: finish, fill, TIFF, preview, sidecar."""
    cam = ReplayCamera(str(folder))
    with cam:
        o = Exposure(cam, ExposureRequest(n_frames=4, name=name, blur_fill="auto"), out, PipelineConfig()).run()
    t = o.summary["timings_s"]
    return t["total"] - t["capture_and_stack"], o.summary["blur_fill"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-files-"))
    try:
        run(tmp, a.reps)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # ~1 GB of 24 MP results


def run(tmp: Path, reps: int) -> None:
    src = tmp / "in"
    src.mkdir()
    burst(src)
    f0 = src / "DSC_0000.jpg"
    m = metadata.read_meta(f0)  # loads libexiv2
    assert m.error is None and m.subsec and m.exposure_s == 0.01 and m.model == "D750", m
    reads = []
    for _ in range(50):
        t = time.perf_counter()
        metadata.read_meta(f0)
        reads.append((time.perf_counter() - t) * 1000)

    real_write = output._write_tiff_to  # "without": the same write, with no EXIF and no XMP to add

    def plain_write(f, img, bits, description, exif, xmp):
        return real_write(f, img, bits, description, None, None)
    closes = {"with_exif": [], "without_exif": []}
    writes = {"with_exif": [], "without_exif": []}
    img = np.random.default_rng(2).random((H, W, 3), dtype=np.float32)
    side = {"frames_accepted": 4, "integrated_exposure_s": 0.04, "frames": []}
    cam = {"make": "NIKON CORPORATION", "model": "D750", "iso": 400, "datetime_original": "2026:12:12 21:00:00"}
    for rep in range(reps):
        for mode in (("with_exif", "without_exif") if rep % 2 == 0 else ("without_exif", "with_exif")):
            output._write_tiff_to = real_write if mode == "with_exif" else plain_write
            try:
                c, fill = close_time(src, tmp / "out", f"r{rep}_{mode}")
                closes[mode].append(c)
                t = time.perf_counter()
                output.write_result(tmp / f"w{rep}_{mode}", img, side, camera=cam,
                                    start=datetime.datetime.now(datetime.timezone.utc))
                writes[mode].append(time.perf_counter() - t)
            finally:
                output._write_tiff_to = real_write
    cw, co = statistics.median(closes["with_exif"]), statistics.median(closes["without_exif"])
    ww, wo = statistics.median(writes["with_exif"]), statistics.median(writes["without_exif"])
    emit({
        "machine": "2 cores, shared with other work while measured",
        "meta_read_ms_24mp_jpeg": {"median": round(statistics.median(reads), 3), "max": round(max(reads), 3),
                                   "target_ms": 5},
        "blur_fill": {k: fill.get(k) for k in ("applied", "why", "moving_fraction")},
        "close_s_24mp": {"with_exif": [round(x, 3) for x in closes["with_exif"]],
                         "without_exif": [round(x, 3) for x in closes["without_exif"]],
                         "added_fraction_of_close": round((cw - co) / co, 4), "target_fraction": 0.05},
        "write_result_s_24mp": {"with_exif": [round(x, 3) for x in writes["with_exif"]],
                                "without_exif": [round(x, 3) for x in writes["without_exif"]],
                                "added_s": round(ww - wo, 3)},
    })


if __name__ == "__main__":
    main()
