"""The daemon over real sockets: status round trip, abort latency, and a 1080p mono camera at
200 fps through the whole pipeline.

    python bench/bench_daemon.py
"""
from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from _util import emit

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from daemon_util import collect_until, running_daemon  # noqa: E402


def main():
    out = {"benchmark": "daemon", "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        with running_daemon(Path(tmp) / "a") as (proc, ready, c):
            for _ in range(50):
                c.call("status")
            rtts = []
            for _ in range(1000):
                t0 = time.perf_counter()
                c.call("status")
                rtts.append((time.perf_counter() - t0) * 1e3)
            out["status_round_trip_ms"] = {"median": round(statistics.median(rtts), 3),
                                           "p99": round(sorted(rtts)[int(0.99 * len(rtts))], 3), "n": len(rtts),
                                           "target_median_ms": 2.0}
            aborts = []
            for i in range(10):
                c.wait_subscribed()
                rep, _ = c.call_raw("expose", {"n_frames": 5000, "name": f"ab{i}"})
                time.sleep(0.3)
                t0 = time.perf_counter()
                c.call("abort")
                aborts.append((time.perf_counter() - t0) * 1e3)
                collect_until(c, rep["id"], timeout_s=60)
            out["abort_answer_ms"] = {"median": round(statistics.median(aborts), 3), "max": round(max(aborts), 3),
                                      "n": len(aborts), "target_ms": 50.0}
        fast = {"fake": {"sim": {"width": 1920, "height": 1080, "exposure_s": 0.004, "interval_s": 0.005,
                                 "shake_px": 6, "subsamples": 1},
                         "realtime": True, "prerender": 24},
                "preview_interval_s": 1.0, "ring_capacity": 64}
        with running_daemon(Path(tmp) / "b", config=fast) as (proc, ready, c):
            c.expose(n_frames=24, name="warmup", blur_fill="off", timeout_s=120)  # renders the frame pool
            t0 = time.perf_counter()
            res = c.expose(n_frames=1000, name="fast", blur_fill="off", timeout_s=120)
            wall = time.perf_counter() - t0
            s = res["summary"]
            out["camera_1080p_mono_200fps"] = {
                "frames": 1000, "frames_accepted": s["frames_accepted"], "dropped_ring": s["dropped"]["ring"],
                "dropped_camera": s["dropped"]["camera"], "ring_high_water": s["ring_high_water"],
                "ring_capacity": 64, "frame_latency_ms_median": s["frame_latency_ms_median"],
                "capture_and_stack_s": s["timings_s"]["capture_and_stack"], "camera_time_s": 1000 * 0.005,
                "wall_s_incl_client": round(wall, 3),
                "kept_up": s["ring_high_water"] < 64 and s["dropped"]["ring"] == 0,
            }
    emit(out)


if __name__ == "__main__":
    main()
