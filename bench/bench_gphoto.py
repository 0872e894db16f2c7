"""24 MP JPEG and DNG through libgphoto2's virtual camera: frames per second with download,
decode, align and accumulate, and where the time goes.

    python bench/bench_gphoto.py [--frames 30]

The virtual camera serves whatever bytes are in its one file at download time; a feeder
writes frame k there just before the driver fetches frame k (tests/vcam.py).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _util import emit

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
import vcam  # noqa: E402
from dng import dng_bytes, mosaic_rggb  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=30)
    a = ap.parse_args()
    d = Path(tempfile.mkdtemp(prefix="vcam-"))
    (d / vcam.SLOT).write_bytes(b"\0" * 16)
    vcam.enable(d)
    from sssi_capture.color import frame_to_linear
    from sssi_capture.decode import decode_bytes
    from sssi_capture.drivers import gphoto as gdrv
    from sssi_capture.sim.scene import Scene, SimConfig
    from sssi_capture.capture import ExposureRequest, run_exposure

    cfg = SimConfig(width=6000, height=4000, color=True, n_frames=4, shake_px=10, subsamples=1, seed=5)
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(4)]
    del sc
    jpegs = [vcam.jpeg_bytes(f.pixels, 90) for f in frames]
    dngs = [dng_bytes(mosaic_rggb(frame_to_linear(f))) for f in frames]
    from sssi_capture import decode as _decode

    out = {"benchmark": "gphoto_virtual_camera", "frames": a.frames, "cpus": os.cpu_count(),
           "jpeg_decoder": "pyturbojpeg" if _decode._turbo() else "opencv",
           "jpeg_bytes": len(jpegs[0]), "dng_bytes": len(dngs[0])}
    for label, payloads in (("jpeg_24mp", jpegs), ("dng_24mp", dngs)):
        # Decode cost alone, per frame (and full demosaic for comparison with half-size RAW).
        t0 = time.perf_counter()
        for p in payloads:
            decode_bytes(p, "x.jpg" if label.startswith("jpeg") else "x.dng")
        dec_ms = (time.perf_counter() - t0) / len(payloads) * 1e3
        if label.startswith("dng"):
            t0 = time.perf_counter()
            decode_bytes(payloads[0], "x.dng", raw_half_size=False)
            out["dng_full_demosaic_decode_ms"] = round((time.perf_counter() - t0) * 1e3, 1)
        feeder = vcam.VirtualCamFeeder(d, payloads)
        cam = gdrv.GPhotoCamera(before_download=feeder.before_download)
        cam.open()
        stage = {"trigger": 0.0, "wait": 0.0, "download": 0.0}

        def timed(name, fn):
            def w(*args, **kw):
                t = time.perf_counter()
                try:
                    return fn(*args, **kw)
                finally:
                    stage[name] += time.perf_counter() - t
            return w

        cam._trigger = timed("trigger", cam._trigger)
        cam._wait_file = timed("wait", cam._wait_file)
        cam._download = timed("download", cam._download)
        # The real pipeline: camera thread -> ring buffer -> two-stage stacker (as the daemon runs it).
        res = run_exposure(cam, ExposureRequest(n_frames=a.frames, blur_fill="off", name=f"{label}_{time.time_ns()}"),
                           Path(tempfile.mkdtemp()))
        cam.close()
        side = json.loads(Path(res.paths["sidecar"]).read_text())
        acc = [r for r in side["frames"] if r["accepted"]]
        cs = res.summary["timings_s"]["capture_and_stack"]
        out[label] = {"fps_capture_to_stacked": round(a.frames / cs, 2), "capture_and_stack_s": cs,
                      "close_and_write_s": res.summary["timings_s"]["close"], "accepted": len(acc),
                      "decode_ms_per_frame_alone": round(dec_ms, 1),
                      "camera_thread_ms_per_frame": {k: round(v / a.frames * 1e3, 1) for k, v in stage.items()},
                      "align_ms_median": round(float(np.median([r["timings_ms"].get("align", 0) for r in acc])), 1),
                      "accumulate_ms_median": round(float(np.median([r["timings_ms"]["accumulate"] for r in acc])), 1),
                      "target_fps": 5.0 if label.startswith("jpeg") else 3.0,
                      "output_shape": side["output"]["shape"]}
    emit(out)


if __name__ == "__main__":
    main()
