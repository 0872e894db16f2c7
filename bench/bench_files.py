"""Camera files in and out: metadata read per file, and what the result's EXIF/XMP cost at close.

    python bench/bench_files.py [--reps 5]     # 24 MP; --quick: 6 MP, 2 reps (checks it runs)

- ``meta_read_ms``: ``metadata.read_meta`` on a 24 MP camera JPEG with EXIF (written by exiv2),
  from disk, median of 50 (target <= 5 ms, so offline stacking stays decode-bound).
- ``close``: a 4-frame 24 MP JPEG burst stacked through ``sssi stack``'s pipeline (replay, blur
  fill auto), timed from shutter close to the written result (``timings_s.total`` less
  ``capture_and_stack``: finish, fill, TIFF, preview, sidecar), for three TIFF writers, the
  same burst, in rotating order within each repetition, median of ``--reps``:
  ``plain``: tifffile with the ICC profile and no EXIF/XMP (the floor);
  ``libtiff``: the one-pass libtiff write with everything (``tiffwrite.py``, what runs now);
  ``tifffile_exiv2``: the old path, tifffile then exiv2 adding EXIF/XMP (the fallback without libtiff).
  Target: the metadata (``libtiff`` against ``plain``) adds <= 5 % to close.
- ``write``: ``output.write_result`` alone at 24 MP for the same three writers.
- ``preview_ms``: the 1600 px JPEG preview of that image, encoded and written bare against with the
  result's EXIF and its sRGB ICC profile (``output.write_preview``), median of 5 x ``--reps``.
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
WRITERS = ("plain", "libtiff", "tifffile_exiv2")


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
    global W, H
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="6 MP, 2 repetitions: checks the bench runs")
    a = ap.parse_args()
    if a.quick:
        W, H = 3000, 2000
    if output.tiff_writer() != "libtiff":
        sys.exit(f"bench_files: libtiff cannot be used here ({output.tiff_writer()}); apt-get install libtiff6")
    tmp = Path(tempfile.mkdtemp(prefix="bench-files-"))
    try:
        run(tmp, 2 if a.quick else a.reps)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # ~1 GB of 24 MP results


class writer:
    """``output`` made to write its TIFFs with one of WRITERS, for the ``with`` block."""

    def __init__(self, name: str):
        self.name = name

    def __enter__(self):
        self.saved = output.tiff_writer, output._write_tiff_to
        real_write = self.saved[1]
        if self.name != "libtiff":
            output.tiff_writer = lambda: "tifffile+exiv2"
        if self.name == "plain":  # the same write, with no EXIF and no XMP to add
            output._write_tiff_to = lambda f, img, bits, desc, exif, xmp: real_write(f, img, bits, desc, None, None)

    def __exit__(self, *exc):
        output.tiff_writer, output._write_tiff_to = self.saved


def remove(base: Path) -> None:
    for suffix in (".tiff", ".jpg", ".json"):
        Path(f"{base}{suffix}").unlink(missing_ok=True)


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

    closes = {k: [] for k in WRITERS}
    writes = {k: [] for k in WRITERS}
    img = np.random.default_rng(2).random((H, W, 3), dtype=np.float32)
    side = {"frames_accepted": 4, "integrated_exposure_s": 0.04, "frames": []}
    cam = {"make": "NIKON CORPORATION", "model": "D750", "iso": 400, "datetime_original": "2026:12:12 21:00:00"}
    out = tmp / "out"
    for rep in range(reps):
        order = WRITERS[rep % 3:] + WRITERS[:rep % 3]  # each writer first, middle and last in turn
        for mode in (order if rep % 2 == 0 else order[::-1]):
            with writer(mode):
                c, fill = close_time(src, out, f"r{rep}_{mode}")
                closes[mode].append(c)
                remove(out / f"r{rep}_{mode}")
                t = time.perf_counter()
                output.write_result(tmp / f"w{rep}_{mode}", img, side, camera=cam,
                                    start=datetime.datetime.now(datetime.timezone.utc))
                writes[mode].append(time.perf_counter() - t)
                remove(tmp / f"w{rep}_{mode}")
    close = {k: statistics.median(v) for k, v in closes.items()}
    write = {k: statistics.median(v) for k, v in writes.items()}
    exif = metadata.exif_fields(cam, 0.04, None, "sssi-capture bench")
    previews = {"bare": [], "exif_icc": []}
    for _ in range(5 * reps):
        for mode in ("bare", "exif_icc") if _ % 2 == 0 else ("exif_icc", "bare"):
            t = time.perf_counter()
            if mode == "bare":
                output.atomic_write_bytes(tmp / "p.jpg", output.encode_preview(img))
            else:
                output.write_preview(tmp / "p.jpg", img, exif=exif)
            previews[mode].append((time.perf_counter() - t) * 1000)
    preview = {k: statistics.median(v) for k, v in previews.items()}
    emit({
        "machine": "2 cores, shared with other work while measured",
        "image": f"{W}x{H} RGB float32 ({W * H * 12 / 1e6:.0f} MB)", "reps": reps,
        "meta_read_ms_camera_jpeg": {"median": round(statistics.median(reads), 3), "max": round(max(reads), 3),
                                   "target_ms": 5},
        "blur_fill": {k: fill.get(k) for k in ("applied", "why", "moving_fraction")},
        "close_s": {**{k: [round(x, 3) for x in v] for k, v in closes.items()},
                    "median": {k: round(v, 3) for k, v in close.items()},
                    "added_fraction_of_close": {k: round((close[k] - close["plain"]) / close["plain"], 4)
                                                for k in ("libtiff", "tifffile_exiv2")},
                    "target_fraction": 0.05},
        "write_result_s": {**{k: [round(x, 3) for x in v] for k, v in writes.items()},
                           "median": {k: round(v, 3) for k, v in write.items()},
                           "added_s": {k: round(write[k] - write["plain"], 3) for k in ("libtiff", "tifffile_exiv2")}},
        "preview_ms": {"median": {k: round(v, 2) for k, v in preview.items()},
                       "added_ms": round(preview["exif_icc"] - preview["bare"], 2)},
    })


if __name__ == "__main__":
    main()
