"""Machine-vision throughput: Aravis's in-process fake at its highest rate into the live
stacker (1920x1080 Mono8, 1280x1024 Mono16, BayerRG8 demosaicked), and the GigE fake over
loopback at 1080p 30 fps for 10 s.

    python bench/bench_aravis.py [--sweep-only | --bayer-only]

``stage_ms_median``: registration (align), warp + sum (accumulate), and total = from the start
of registration to the frame being summed, waits between the two stages included.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path


import numpy as np

from _util import emit

from sssi_capture.capture import ExposureRequest, run_exposure
from sssi_capture.drivers.aravis import AravisCamera, list_cameras
from sssi_capture.stacker import StackConfig


def fake_case(fmt, w, h, fps, n, bayer="demosaic"):
    cam = AravisCamera("Fake_1", n_buffers=64)
    with cam:
        cam.configure(width=w, height=h, pixel_format=fmt, interval_s=1 / fps, exposure_s=0.5 / fps)
        # Raw camera rate with nobody stacking, for reference.
        t0 = time.perf_counter()
        for _ in cam.frames(n_frames=200):
            pass
        raw_fps = 200 / (time.perf_counter() - t0)
        cam.stats.dropped = 0
        cam.stats.dropped_reasons.clear()
        res = run_exposure(cam, ExposureRequest(n_frames=n, blur_fill="off", name=f"{fmt}_{time.time_ns()}"),
                           Path(tempfile.mkdtemp()), ring_capacity=64, stack_config=StackConfig(bayer=bayer))
    s = res.summary
    cs = s["timings_s"]["capture_and_stack"]
    side = json.loads(Path(res.paths["sidecar"]).read_text())
    acc = [r for r in side["frames"] if r["accepted"]]
    stages = {k: round(float(np.median([r["timings_ms"].get(k, 0.0) for r in acc])), 2)
              for k in ("align", "accumulate", "total")} if acc else {}
    return {"stage_ms_median": stages, "format": fmt, "bayer": bayer if fmt.startswith("Bayer") else None, "size": f"{w}x{h}", "requested_fps": fps, "camera_alone_fps": round(raw_fps, 1),
            "stacked_live_fps": round(n / cs, 1), "frames": n, "accepted": s["frames_accepted"],
            "dropped_by_us_ring": s["dropped"]["ring"], "dropped_camera_or_stream": s["dropped"]["camera"],
            "ring_high_water": s["ring_high_water"], "camera_stream_stats": {k: v for k, v in cam.last_stream_stats.items()
                                                                            if k in ("n_underruns", "n_failures", "n_missing_frames")}}


def fake_pop_push_fps(w=1920, h=1080, fps=240.0, n=600):
    """The fake's own ceiling: buffers popped and pushed straight back, no copy, no stacking."""
    from gi.repository import Aravis

    Aravis.enable_interface("Fake")
    cam = Aravis.Camera.new("Fake_1")
    cam.set_region(0, 0, w, h)
    cam.set_pixel_format_from_string("Mono8")
    cam.set_frame_rate(fps)
    stream = cam.create_stream(None, None)
    for _ in range(64):
        stream.push_buffer(Aravis.Buffer.new_allocate(cam.get_payload()))
    cam.start_acquisition()
    got, t0 = 0, time.perf_counter()
    while got < n:
        buf = stream.timeout_pop_buffer(1_000_000)
        if buf is not None:
            got += 1
            stream.push_buffer(buf)
    rate = got / (time.perf_counter() - t0)
    cam.stop_acquisition()
    return round(rate, 1)


def rate_sweep(rates=(100, 125, 150, 175, 200, 240), n=600):
    """The highest camera rate stacked live with nothing dropped: the fake's frame generator and
    our stacker share this machine's cores, so this is the figure a user here would see."""
    rows = []
    for fps in rates:
        r = fake_case("Mono8", 1920, 1080, fps, n)
        rows.append({"requested_fps": fps, "camera_alone_fps": r["camera_alone_fps"],
                     "stacked_live_fps": r["stacked_live_fps"],
                     "dropped": r["dropped_by_us_ring"] + r["dropped_camera_or_stream"]})
    clean = [x["stacked_live_fps"] for x in rows if x["dropped"] == 0]
    return {"size": "1920x1080 Mono8", "frames_each": n, "rows": rows,
            "max_stacked_live_fps_with_0_dropped": max(clean) if clean else None}


def gige_case(seconds=10.0):
    exe = shutil.which("arv-fake-gv-camera-0.8")
    if exe is None:
        return {"skipped": "arv-fake-gv-camera-0.8 not installed"}
    proc = subprocess.Popen([exe, "-i", "127.0.0.1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(50):
            ids = [c["id"] for c in list_cameras() if c["protocol"] == "GigEVision"]
            if ids:
                break
            time.sleep(0.2)
        cam = AravisCamera(ids[0], n_buffers=32)
        with cam:
            cam.configure(width=1920, height=1080, pixel_format="Mono8", interval_s=1 / 30, exposure_s=0.01)
            res = run_exposure(cam, ExposureRequest(total_s=seconds, blur_fill="off", name=f"gige_{time.time_ns()}"),
                               Path(tempfile.mkdtemp()))
        s = res.summary
        return {"size": "1920x1080 Mono8", "fps": 30, "seconds": seconds, "frames": s["frames_seen"],
                "accepted": s["frames_accepted"], "dropped": s["dropped"]["camera"] + s["dropped"]["ring"],
                "dropped_reasons": s["dropped"]["camera_reasons"], "packet_size": 1400,
                "stream": {k: v for k, v in cam.last_stream_stats.items()
                           if k in ("n_missing_packets", "n_resent_packets", "n_underruns", "n_completed_buffers")}}
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def main():
    out = {"benchmark": "aravis", "cpus": os.cpu_count()}
    if "--sweep-only" in __import__("sys").argv:
        emit({"fake_alone_pop_push_only_fps": fake_pop_push_fps(), **rate_sweep()})
        return
    if "--bayer-only" in __import__("sys").argv:
        emit({k: fake_case("BayerRG8", 1920, 1080, 100, 300, bayer=k) for k in ("demosaic", "half")})
        return
    out["fake_1080p_mono8"] = fake_case("Mono8", 1920, 1080, 240, 1000)
    out["fake_1080p_mono8"]["target_fps"] = 200
    out["fake_1080p_mono8"]["fake_alone_pop_push_only_fps"] = fake_pop_push_fps()
    out["fake_1080p_mono8_rate_sweep"] = rate_sweep()
    out["fake_1280x1024_mono16"] = fake_case("Mono16", 1280, 1024, 240, 600)
    out["fake_1080p_bayerrg8_demosaic"] = fake_case("BayerRG8", 1920, 1080, 100, 300)
    out["fake_1080p_bayerrg8_half"] = fake_case("BayerRG8", 1920, 1080, 100, 300, bayer="half")
    out["gige_loopback_1080p_30fps"] = gige_case()
    emit(out)


if __name__ == "__main__":
    main()
