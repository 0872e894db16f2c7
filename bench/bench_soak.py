"""Soak: many consecutive exposures through one daemon; RSS and open file descriptors of the
daemon process at the start and the end.

    python bench/bench_soak.py [--exposures 300]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from _util import emit, open_fds, rss_bytes

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from daemon_util import running_daemon  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--exposures", type=int, default=300)
    a = ap.parse_args()
    cfg = {"fake": {"sim": {"width": 320, "height": 240, "sprite": True, "exposure_s": 0.005, "interval_s": 0.005},
                    "realtime": False}, "preview_interval_s": 0.5}
    samples = []
    with tempfile.TemporaryDirectory() as tmp, running_daemon(Path(tmp), cfg) as (proc, ready, c):
        warm = 10
        t0 = time.time()
        for i in range(a.exposures + warm):
            res = c.expose(n_frames=4, name=f"s{i:04d}", blur_fill="auto" if i % 2 else "off")
            assert res["summary"]["frames_accepted"] == 4
            if i == warm - 1:
                start = (rss_bytes(proc.pid), open_fds(proc.pid))
            if i >= warm and (i - warm) % 50 == 0:
                samples.append({"exposure": i - warm, "rss_mb": round(rss_bytes(proc.pid) / 2**20, 2),
                                "fds": open_fds(proc.pid)})
        end = (rss_bytes(proc.pid), open_fds(proc.pid))
        wall = time.time() - t0
    emit({"benchmark": "soak", "exposures": a.exposures, "after_warmup_of": warm, "wall_s": round(wall, 1),
          "rss_start_mb": round(start[0] / 2**20, 2), "rss_end_mb": round(end[0] / 2**20, 2),
          "rss_growth_pct": round(100 * (end[0] - start[0]) / start[0], 2), "fds_start": start[1], "fds_end": end[1],
          "target": "RSS growth < 5%, 0 leaked fds", "samples": samples})


if __name__ == "__main__":
    main()
