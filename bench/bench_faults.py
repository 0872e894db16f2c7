"""How fast the failure paths end, through a real daemon: an abort with the ring full of waiting
1080p RGB frames (target: idle within 1 s), and the fault matrix (an exception, and a hang
ended by an abort, at every stage boundary; target: the exposure's last event within 2 s of
the fault or the abort).

    python bench/bench_faults.py            # both
    python bench/bench_faults.py --abort-only
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from _util import emit

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from daemon_util import SMALL_FAKE, collect_until, running_daemon, wait_for_log  # noqa: E402

from sssi_capture import faults  # noqa: E402


def wait_idle(c, timeout_s=60.0) -> float:
    t0 = time.perf_counter()
    while c.call("status")["state"] != "idle":
        if time.perf_counter() - t0 > timeout_s:
            raise TimeoutError("daemon never went idle")
        time.sleep(0.005)
    return time.perf_counter()


def abort_with_frames_waiting(tmp: Path, runs: int = 5) -> dict:
    """A camera far faster than the stacker (pre-rendered 1080p RGB, not paced): the ring is full
    (32 frames waiting) when the abort comes; time from the abort to the daemon being idle,
    with the partial result written."""
    cfg = {"fake": {"sim": {"width": 1920, "height": 1080, "color": True, "sprite": True, "exposure_s": 0.01,
                            "interval_s": 0.02}, "realtime": False, "prerender": 8},
           "ring_capacity": 32, "preview_interval_s": 1.0}
    times, waiting, stacked = [], [], []
    with running_daemon(tmp, config=cfg) as (proc, ready, c):
        c.expose(n_frames=8, name="warmup", blur_fill="off", timeout_s=120)  # renders the camera's frame pool
        for i in range(runs):
            c.wait_subscribed()
            rep, _ = c.call_raw("expose", {"n_frames": 3000, "name": f"ab{i}"})
            time.sleep(1.5)  # the camera outruns the stacker: the ring fills at once
            t0 = time.perf_counter()
            c.call("abort")
            t1 = wait_idle(c)
            times.append(t1 - t0)
            res, _ = c.result(f"ab{i}")
            s = res["summary"]
            waiting.append(s["ring_high_water"])
            stacked.append(s["frames_accepted"])
            collect_until(c, rep["id"], timeout_s=60)
    return {"abort_to_idle_s": [round(t, 3) for t in times], "median_s": round(statistics.median(times), 3),
            "max_s": round(max(times), 3), "ring_high_water": waiting, "frames_stacked": stacked,
            "target_s": 1.0}


def fault_matrix(tmp: Path) -> dict:
    """Each point x kind in a fresh daemon: seconds from the fault (raise: the log line as it is
    raised; hang: the abort sent once it hangs) to the exposure's last event."""
    at = {"driver_open": 1, "blurfill_finish": 0, "output_write": 0, "blurfill_worker": 2, "event_emit": 6}
    rows = {}
    for point in faults.POINTS:
        for kind in ("raise", "hang"):
            os.environ["SSSI_INJECT_FAULT"] = f"{point}:{kind}@{at.get(point, 3)}"
            fake = dict(SMALL_FAKE)
            if point == "driver_open":
                fake["faults"] = {"disconnect_at": 2, "reconnect_after_s": 0.0}
            try:
                with running_daemon(tmp / f"{point}_{kind}", config={"fake": fake}) as (proc, ready, c):
                    if point == "driver_open":
                        c.wait_subscribed()
                        r0, _ = c.call_raw("expose", {"n_frames": 20, "name": "drop"})
                        collect_until(c, r0["id"])
                    c.wait_subscribed()
                    t_sent = time.perf_counter()
                    rep, _ = c.call_raw("expose", {"n_frames": 20, "name": "hit"})
                    if kind == "hang":
                        wait_for_log(proc, f"sssi-fault: hanging at {point}")
                        t0 = time.perf_counter()
                        c.call("abort")
                    evs = [e for e, _ in collect_until(c, rep["id"])]
                    t1 = time.perf_counter()
                    end = evs[-1]
                    if kind == "hang":
                        ended = t1 - t0
                    else:  # on the daemon's clock: from the event naming the fault (or, when the event
                        # channel is what failed, the last event before it) to the exposure's last event
                        named = [e for e in evs[:-1] if e["type"] == "error" and e["data"].get("stage")]
                        if named or len(evs) > 1:
                            ended = end["t"] - (named[0]["t"] if named else evs[-2]["t"])
                        else:  # the exposure's only event: at most the time since it was asked for
                            ended = t1 - t_sent
                    rows[f"{point}:{kind}"] = {"ended_s": round(ended, 3), "last_event": end["type"],
                                               "stop_or_code": end["data"].get("stop_reason") or end["data"].get("code")}
            finally:
                os.environ.pop("SSSI_INJECT_FAULT", None)
    worst = max(r["ended_s"] for r in rows.values())
    return {"cases": rows, "worst_s": worst, "target_s": 2.0}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--abort-only", action="store_true")
    a = ap.parse_args()
    out = {"benchmark": "faults", "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        out["abort_with_32_waiting_1080p_rgb"] = abort_with_frames_waiting(Path(tmp) / "abort")
        if not a.abort_only:
            out["fault_matrix_daemon"] = fault_matrix(Path(tmp))
    emit(out)


if __name__ == "__main__":
    main()
