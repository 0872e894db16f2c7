"""Live-stacking sessions: an exposure that runs until stopped, a preview after every frame, star
quality in every frame report, and a new stack started (and the old one written) after a slew."""
from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest
from pydantic import ValidationError

from sssi_capture.capture import Exposure, ExposureRequest, PipelineConfig
from sssi_capture.frames import StopReason
from sssi_capture.sim.camera import SyntheticCamera
from sssi_capture.stacker import StackConfig


def star_camera(**kw) -> SyntheticCamera:
    sim = dict(width=480, height=360, stars="bright", bit_depth=16, exposure_s=2.0, interval_s=10.0,
               star_drift_px_s=(0.5, 0.2), **kw)
    return SyntheticCamera(sim)


def run_live(cam, tmp_path: Path, stop_after_seq: int, config: PipelineConfig | None = None):
    stop = threading.Event()
    events: list[tuple[str, dict]] = []

    def emit(kind, payload):
        events.append((kind, payload))
        if kind == "frame_aligned" and payload["seq"] >= stop_after_seq:
            stop.set()

    with cam:
        out = Exposure(cam, ExposureRequest(until_stopped=True, blur_fill="off", name="live"), tmp_path, config,
                       emit=emit, stop=stop).run()
    return out, events


def test_a_live_session_runs_until_stopped_and_ends_complete(tmp_path):
    before = {t for t in threading.enumerate() if t.name.startswith("sssi")}
    out, events = run_live(star_camera(), tmp_path, stop_after_seq=7)
    assert out.stop_reason == StopReason.COMPLETE and not out.partial
    aligned = [p for k, p in events if k == "frame_aligned"]
    assert len(aligned) >= 8 and out.summary["frames_accepted"] == len(aligned)  # no frame count, no time: the stop
    previews = [p for k, p in events if k == "preview"]
    assert len(previews) == out.summary["frames_accepted"]  # one after every stacked frame
    assert all(p["jpeg"][:2] == b"\xff\xd8" for p in previews)
    assert all(p["stars"] > 50 and 2.5 < p["fwhm_px"] < 4 and 0.005 < p["background"] < 0.02 for p in aligned)
    side = json.loads(Path(out.paths["sidecar"]).read_text())
    assert side["request"]["until_stopped"] is True and side["partial"] is False
    assert all("fwhm_px" in f and "stars" in f for f in side["frames"])
    assert {t for t in threading.enumerate() if t.name.startswith("sssi")} <= before


def test_a_slew_in_a_live_session_writes_the_stack_and_starts_a_new_one(tmp_path):
    out, events = run_live(star_camera(star_slew_frame=6), tmp_path, 14,
                           PipelineConfig(stack=StackConfig(slew_frames=3)))
    restarted = [p for k, p in events if k == "stack_restarted"]
    assert len(restarted) == 1
    r = restarted[0]
    assert r["reason"] == "slew" and r["seq"] == 8 and r["frames_accepted"] == 6 and "slew" in r["message"]
    part = json.loads(Path(r["paths"]["sidecar"]).read_text())
    assert part["ended_by"] == "slew" and part["frames_accepted"] == 6 and part["segment"] == 1
    assert Path(r["paths"]["tiff"]).name == "live_part1.tiff"
    side = json.loads(Path(out.paths["sidecar"]).read_text())
    assert side["segment"] == 2 and side["segments"][0]["frames_accepted"] == 6
    assert side["output"]["viewpoint"] == "reference frame seq 8"
    assert out.stop_reason == StopReason.COMPLETE


def test_until_stopped_takes_no_length_and_a_length_is_still_needed_otherwise():
    with pytest.raises(ValidationError, match="until_stopped"):
        ExposureRequest(until_stopped=True, n_frames=5)
    with pytest.raises(ValidationError, match="until_stopped for a live session"):
        ExposureRequest()
    assert ExposureRequest(until_stopped=True).n_frames is None


def test_a_live_session_through_the_daemon_ends_complete_on_stop(tmp_path):
    """A real daemon: ``expose`` with until_stopped runs with no length, every stacked frame gives a
    preview and its star quality, and ``stop`` (not ``abort``) ends it with a complete result."""
    from daemon_util import collect_until, running_daemon

    fake = {"sim": {"width": 320, "height": 240, "stars": "bright", "bit_depth": 16, "exposure_s": 0.05,
                    "interval_s": 0.1, "star_drift_px_s": (5.0, 2.0)}, "realtime": True}
    with running_daemon(tmp_path, {"fake": fake}) as (_proc, _ready, c):
        c.wait_subscribed()
        rep, _ = c.call_raw("expose", {"until_stopped": True, "blur_fill": "off", "name": "night"})
        assert rep["ok"], rep
        mid = rep["id"]
        seen: list[tuple[dict, bytes | None]] = []
        while sum(ev["type"] == "frame_aligned" for ev, _ in seen) < 6:
            seen += [(ev, blob) for ev, blob in c.events(timeout_s=0.5) if ev.get("id") == mid]
        assert c.call("status")["state"] == "exposing"  # no frame count, no time: still going
        assert c.call("stop")["ending"] is True
        seen += collect_until(c, mid)
        done = seen[-1][0]
        assert done["type"] == "result_ready" and done["data"]["partial"] is False
        assert done["data"]["stop_reason"] == "complete"
        aligned = [ev["data"] for ev, _ in seen if ev["type"] == "frame_aligned"]
        previews = [blob for ev, blob in seen if ev["type"] == "preview"]
        assert len(previews) == sum(a["accepted"] for a in aligned) >= 6
        assert all(a["stars"] > 20 and a["fwhm_px"] > 2 for a in aligned)
        assert c.call("stop") == {"ending": False, "state": "idle"}


def test_expose_live_on_the_command_line_ends_complete_on_ctrl_c_or_sssi_stop(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from daemon_util import running_daemon

    with running_daemon(tmp_path) as (_proc, ready, c):
        ends = ["--connect", ready["command"], "--events", ready["events"]]
        for name, how in (("cc", "ctrl-c"), ("st", "stop")):
            p = subprocess.Popen([sys.executable, "-m", "sssi_capture.cli", "expose", "--live", "--name", name,
                                  "--blur-fill", "off", *ends], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and (c.call("status").get("exposure") or {}).get("frames", 0) < 5:
                time.sleep(0.05)
            if how == "ctrl-c":
                p.send_signal(signal.SIGINT)
            else:
                stop = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "stop", *ends], capture_output=True,
                                      text=True, timeout=30)
                assert stop.returncode == 0 and stop.stdout.startswith(f"ending exposure {name}:"), stop.stdout
            out, err = p.communicate(timeout=60)
            assert p.returncode == 0, err
            assert out.strip().splitlines()[-1].endswith(f"{name}.tiff")
            res, _ = c.result(name)
            assert res["stop_reason"] == "complete" and not res["partial"] and res["summary"]["frames_accepted"] >= 5
        idle = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "stop", "--json", *ends], capture_output=True,
                              text=True, timeout=30)
        assert idle.returncode == 0 and json.loads(idle.stdout) == {"ending": False, "state": "idle"}
        bad = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "expose", "--live", "--frames", "3", *ends],
                             capture_output=True, text=True, timeout=30)
        assert bad.returncode == 2 and "--live runs until stopped" in bad.stderr


def test_sssi_stack_registers_a_simulated_star_field_with_long_drift(tmp_path):
    """`sssi simulate --stars` then `sssi stack`: the offline path takes the star route too, and
    the sidecar has every frame's quality figures."""
    import subprocess
    import sys

    import numpy as np

    from sssi_capture.align import corner_rms_error

    burst, out = tmp_path / "b", tmp_path / "r.tiff"
    sim = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "simulate", str(burst), "--stars", "dim",
                          "--frames", "10", "--bit-depth", "16", "--exposure-s", "5", "--interval-s", "60",
                          "--star-drift", "0.5", "0.2", "--field-rotation-dps", "0.01", "-q"],
                         capture_output=True, text=True, timeout=120)
    assert sim.returncode == 0, sim.stderr
    assert not (burst / "truth_tripod.tiff").exists()
    st = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "stack", str(burst), "-o", str(out), "-q"],
                        capture_output=True, text=True, timeout=120)
    assert st.returncode == 0, st.stderr
    side = json.loads(out.with_suffix(".json").read_text())
    truth = json.loads((burst / "burst.json").read_text())["true_transforms"]
    assert side["frames_accepted"] == 10 and side["registration"]["stars"]["star_field"] is True
    for f in side["frames"]:
        assert f["stars"] >= 8 and f["fwhm_px"] > 2 and f["background"] > 0
        assert corner_rms_error(np.array(f["matrix"]), np.array(truth[f["seq"]]), (480, 640)) < 1.0
    assert side["frames"][-1]["shift_px"] > 250  # beyond the 120 px search range of the gradient alone
    # The fill (on by default) would smear the stars along the drift: skipped, and said so.
    assert side["blur_fill"]["applied"] is False and "star field" in side["blur_fill"]["why"]
