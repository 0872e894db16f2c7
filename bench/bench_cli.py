"""The command line as a user times it: the simulated camera's delivered frame rate against the
requested one, `sssi expose --seconds 0.5` end to end, and `sssi status` / `sssi --help` wall time
(whole processes, median of 5).

    python bench/bench_cli.py [--seconds 5]
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _util import emit

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from daemon_util import running_daemon  # noqa: E402

from sssi_capture.service.config import _default_sim  # noqa: E402
from sssi_capture.sim.camera import SyntheticCamera  # noqa: E402


def camera_rate(width: int, height: int, fps: float, seconds: float) -> dict:
    """Frames delivered per second of host time by the real-time simulated camera (the daemon's
    scene: colour, sprite and rotating disc), against the rate asked for."""
    sim = _default_sim().model_copy(update={"width": width, "height": height, "interval_s": 1 / fps,
                                            "exposure_s": 0.5 / fps})
    cam = SyntheticCamera(sim=sim, realtime=True)
    with cam:
        n = int(round(seconds * fps))
        arrived = [time.monotonic() for _ in cam.frames(n_frames=n)]
    span = arrived[-1] - arrived[0]
    delivered = (len(arrived) - 1) / span if span > 0 else 0.0
    return {"size": f"{width}x{height} rgb8", "requested_fps": fps, "delivered_fps": round(delivered, 2),
            "frames_asked": n, "frames_delivered": len(arrived),
            "dropped": dict(cam.stats.dropped_reasons),  # render_behind, host_behind
            "delivered_vs_requested": round(len(arrived) / n * delivered / fps, 4), "target": 0.98}


def wall_s(argv: list[str], env: dict | None = None) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, check=False)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0, help="length of each camera-rate burst")
    a = ap.parse_args()
    out = {"benchmark": "cli", "cpus": os.cpu_count(), "load_avg_1min_at_start": round(os.getloadavg()[0], 2)}
    out["camera_1080p_rgb_30fps"] = camera_rate(1920, 1080, 30, a.seconds)
    out["camera_540p_rgb_100fps"] = camera_rate(960, 540, 100, a.seconds)
    sssi = [sys.executable, "-m", "sssi_capture.cli"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    with tempfile.TemporaryDirectory() as tmp:
        # The daemon as `sssi serve --camera fake` runs it (the default scene: 960x540 colour, 25 fps).
        with running_daemon(Path(tmp), config={"fake": {"realtime": True}}) as (proc, ready, c):
            ep = ["--connect", ready["command"], "--events", ready["events"]]
            times = [wall_s(sssi + ["expose", "--seconds", "0.5", "-q", *ep], env) for _ in range(5)]
            out["expose_0.5s_end_to_end_s"] = {"first": round(times[0], 3), "median": round(statistics.median(times), 3),
                                               "max": round(max(times), 3), "n": len(times), "target_s": 1.5}
            times = [wall_s(sssi + ["status", *ep], env) for _ in range(5)]
            out["status_wall_s"] = {"median": round(statistics.median(times), 3), "max": round(max(times), 3),
                                    "n": len(times), "target_s": 0.15}
    times = [wall_s(sssi + ["--help"], env) for _ in range(5)]
    out["help_wall_s"] = {"median": round(statistics.median(times), 3), "n": len(times)}
    out["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
    emit(out)


if __name__ == "__main__":
    main()
