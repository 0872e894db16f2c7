"""The live-view page against its targets: frame stacked -> preview visible in a real browser
(median at 1080p), stacking throughput with and without one browser watching (1080p mono,
simulated camera, the same daemon), and the page's first load in bytes.

    python bench/bench_web.py            # the figures (a few minutes; take them on a quiet machine)
    python bench/bench_web.py --quick    # one short pass of each, to see that it runs

Needs Debian's chromium and chromium-driver, and the test extra (selenium).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

from _util import emit

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from daemon_util import running_daemon, wait_for_log  # noqa: E402

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--window-size=1280,1000"]
MONO_1080P = {"width": 1920, "height": 1080, "exposure_s": 0.004, "interval_s": 0.02, "shake_px": 6, "subsamples": 1}


def browser(profile: Path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    o = webdriver.ChromeOptions()
    o.binary_location = CHROMIUM
    for f in FLAGS:
        o.add_argument(f)
    o.add_argument(f"--user-data-dir={profile}")
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=o)


def open_page(d, url: str, timeout_s: float = 30) -> None:
    d.get(url)
    deadline = time.monotonic() + timeout_s
    while not d.execute_script("return !!(window.sssiView && sssiView.wsOpen && sssiView.hello >= 1)"):
        if time.monotonic() > deadline:
            raise RuntimeError("the page did not connect")
        time.sleep(0.05)


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        f = fh.read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def browser_cpu_s(profile: Path) -> float:
    """CPU time of every chromium process of this profile (renderer, GPU, browser)."""
    total = 0.0
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                mine = str(profile).encode() in fh.read()
            if mine:
                total += cpu_s(int(pid))
        except OSError:
            pass
    return total


def web_pid(proc) -> int:
    import json

    wait_for_log(proc, '"live view started"')
    return [json.loads(ln)["pid"] for ln in proc.log if '"live view started"' in ln][-1]


def first_load(d, url: str) -> dict:
    open_page(d, url)
    time.sleep(1.0)
    entries = d.execute_script("""
        const nav = performance.getEntriesByType('navigation').map(e => ({name: e.name, bytes: e.transferSize}));
        const res = performance.getEntriesByType('resource').map(e => ({name: e.name, bytes: e.transferSize}));
        return nav.concat(res);""")
    total = sum(e["bytes"] for e in entries)
    return {"bytes": total, "target_bytes": 200_000, "files": {e["name"].split("/", 3)[-1] or "/": e["bytes"]
                                                               for e in entries}}


def latency(tmp: Path, seconds: float) -> dict:
    cfg = {"http": "127.0.0.1:0", "preview_interval_s": 0.5,
           "fake": {"sim": MONO_1080P, "realtime": True, "prerender": 24}, "ring_capacity": 64}
    with running_daemon(tmp, config=cfg) as (_proc, ready, c):
        fresh = browser(tmp / "chrome-fresh")  # a first load is one with nothing cached
        try:
            load = first_load(fresh, ready["http"])
        finally:
            fresh.quit()
        d = browser(tmp / "chrome")
        try:
            open_page(d, ready["http"])
            c.expose(n_frames=24, name="warmup", blur_fill="off", timeout_s=300)  # renders the frame pool
            time.sleep(0.5)
            d.execute_script("sssiView.previews.length = 0;")
            stacked: dict[int, float] = {}
            previews: dict[int, float] = {}
            c.wait_subscribed()
            rep, _ = c.call_raw("expose", {"total_s": seconds, "name": "latency", "blur_fill": "off"})
            my_id = rep["id"]
            deadline = time.monotonic() + seconds + 120
            done = False
            while not done and time.monotonic() < deadline:
                for ev, _blob in c.events(timeout_s=0.5):
                    if ev.get("id") != my_id:
                        continue
                    if ev["type"] == "frame_aligned":
                        stacked[ev["data"]["seq"]] = ev["t"]
                    elif ev["type"] == "preview":
                        previews[ev["data"]["seq"]] = ev["t"]
                    elif ev.get("final"):
                        done = True
            time.sleep(1.0)
            shown = d.execute_script("return sssiView.previews.map(p => [p.seq, p.shown_unix_ms]);")
        finally:
            d.quit()
    lat, enc, deliver = [], [], []
    for seq, shown_ms in shown:
        if seq in stacked:
            lat.append(shown_ms - stacked[seq] * 1e3)
            if seq in previews:
                enc.append((previews[seq] - stacked[seq]) * 1e3)
                deliver.append(shown_ms - previews[seq] * 1e3)
    med = lambda v: round(statistics.median(v), 1) if v else None  # noqa: E731
    return {"first_load": load, "stacked_to_visible_ms": {
        "median": med(lat), "max": round(max(lat), 1) if lat else None, "n": len(lat), "target_median_ms": 250,
        "preview_made_ms_median": med(enc), "published_to_visible_ms_median": med(deliver),
        "previews_published": len(previews), "frames": len(stacked), "preview_interval_s": 0.5,
        "frame": "1920x1080 mono8, 50 fps, simulated camera"}}


def throughput(tmp: Path, pairs: int, n_frames: int) -> dict:
    cfg = {"http": "127.0.0.1:0", "preview_interval_s": 0.5,
           "fake": {"sim": MONO_1080P, "realtime": False, "prerender": 24}, "ring_capacity": 64}
    fps = {"without_browser": [], "with_browser": []}
    web_cpu = {"without_browser": [], "with_browser": []}
    browser_cpu = []
    with running_daemon(tmp, config=cfg) as (proc, ready, c):
        wpid = web_pid(proc)
        c.expose(n_frames=24, name="warmup", blur_fill="off", timeout_s=300)
        d = None
        try:
            for i in range(pairs):  # ABBA: a drift in the machine's load falls on both sides alike
                for mode in ("without_browser", "with_browser")[::1 if i % 2 == 0 else -1]:
                    if mode == "with_browser":
                        d = browser(tmp / f"chrome-{i}")
                        open_page(d, ready["http"])
                        time.sleep(3.0)  # the browser's own start-up work is not the page's
                    cpu0, bcpu0 = cpu_s(wpid), browser_cpu_s(tmp / f"chrome-{i}")
                    res = c.expose(n_frames=n_frames, name=f"tp_{mode}_{i}", blur_fill="off", timeout_s=600)
                    web_cpu[mode].append(cpu_s(wpid) - cpu0)
                    if mode == "with_browser":
                        browser_cpu.append(browser_cpu_s(tmp / f"chrome-{i}") - bcpu0)
                    s = res["summary"]
                    fps[mode].append(s["frames_accepted"] / s["timings_s"]["capture_and_stack"])
                    if d is not None:  # it watched: the last reports come within a batch interval
                        deadline = time.monotonic() + 5
                        while (seen := d.execute_script("return sssiView.frames.length")) != n_frames:
                            assert time.monotonic() < deadline, f"the page saw {seen} of {n_frames} frames"
                            time.sleep(0.05)
                        d.quit()
                        d = None
        finally:
            if d is not None:
                d.quit()
    without, with_ = statistics.median(fps["without_browser"]), statistics.median(fps["with_browser"])
    return {"frames_per_run": n_frames, "pairs": pairs, "frame": "1920x1080 mono8, simulated camera as fast as it goes",
            "fps_without_browser": [round(v, 1) for v in fps["without_browser"]],
            "fps_with_browser": [round(v, 1) for v in fps["with_browser"]],
            "median_fps_without": round(without, 1), "median_fps_with": round(with_, 1),
            "fall_percent": round(100 * (1 - with_ / without), 1), "target_fall_percent": 5.0,
            "web_process_cpu_s_per_run": {k: round(statistics.median(v), 3) for k, v in web_cpu.items()},
            "browser_cpu_s_per_run": round(statistics.median(browser_cpu), 3),
            "note": "the browser runs on the daemon's machine here (on a phone it would not take the daemon's CPU)"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one short pass of each (to check that it runs)")
    a = ap.parse_args()
    if not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)):
        sys.exit("bench_web: needs chromium and chromium-driver (apt-get install chromium chromium-driver)")
    out = {"benchmark": "web", "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        out.update(latency(Path(tmp) / "lat", 5.0 if a.quick else 20.0))
        out["stacking_throughput"] = throughput(Path(tmp) / "tp", 1 if a.quick else 4, 150 if a.quick else 400)
    emit(out)


if __name__ == "__main__":
    threading.current_thread().name = "bench"
    main()
