"""Camera faults injected in the simulated camera (sssi_capture/sim/camera.py), seen through the real daemon: it keeps serving,
the partial result is written and marked, events and counters are exact, the next exposure works."""
import json
import time

import pytest

from daemon_util import SMALL_FAKE, collect_until, running_daemon, start_exposure

pytestmark = pytest.mark.slow


def kinds(evs):
    return [e["type"] for e, _ in evs]


def faulty(**faults):
    return {"fake": {**SMALL_FAKE, "faults": faults}}


def sidecar(tmp_path, name):
    return json.loads((tmp_path / "out" / f"{name}.json").read_text())


def test_disconnect_then_reconnect(tmp_path):
    with running_daemon(tmp_path, faulty(disconnect_at=4, reconnect_after_s=0.5)) as (proc, ready, c):
        mid = start_exposure(c, n_frames=10, name="cut")
        evs = collect_until(c, mid)
        assert kinds(evs).count("frame_captured") == 4
        done = evs[-1][0]
        assert done["type"] == "result_ready" and done["data"]["partial"] and done["data"]["stop_reason"] == "disconnected"
        side = sidecar(tmp_path, "cut")
        assert side["frames_accepted"] == 4 and side["partial"] and "disconnected" in side["errors"][0]["message"]
        assert c.call("status")["camera_open"] is False
        # While the camera is away, an exposure fails cleanly; once it is back, exposures work.
        mid = start_exposure(c, n_frames=3, name="away")
        evs = collect_until(c, mid)
        assert evs[-1][0]["type"] == "error" and evs[-1][0]["data"]["code"] == "camera_unavailable"
        time.sleep(0.6)
        res = c.expose(n_frames=5, name="back")
        assert res["summary"]["frames_accepted"] == 5 and not res["partial"]


def test_exposure_accepted_the_moment_a_disconnect_result_arrives(tmp_path):
    # The daemon closes a vanished camera before it reports the result, so a client that starts
    # again on result_ready is not told "busy" while a slow close runs.
    with running_daemon(tmp_path, faulty(disconnect_at=2, close_s=0.5)) as (proc, ready, c):
        mid = start_exposure(c, n_frames=6, name="cut")
        evs = collect_until(c, mid)
        assert evs[-1][0]["type"] == "result_ready" and evs[-1][0]["data"]["stop_reason"] == "disconnected"
        assert c.expose(n_frames=3, name="again")["summary"]["frames_accepted"] == 3


def test_corrupt_frame_is_rejected_and_reported(tmp_path):
    with running_daemon(tmp_path, faulty(corrupt_at=[2, 5])) as (proc, ready, c):
        mid = start_exposure(c, n_frames=8, name="corrupt")
        evs = collect_until(c, mid)
        aligned = [e["data"] for e, _ in evs if e["type"] == "frame_aligned"]
        assert [a["seq"] for a in aligned if not a["accepted"]] == [2, 5]
        assert all(a["reason"] == "corrupt" for a in aligned if not a["accepted"])
        side = sidecar(tmp_path, "corrupt")
        assert side["frames_accepted"] == 6 and side["rejected_by_reason"] == {"corrupt": 2}
        assert c.expose(n_frames=4, name="next")["summary"]["frames_rejected"] == 0


def test_stall_longer_than_timeout(tmp_path):
    cfg = {**faulty(stall_at=3, stall_s=3.0), "frame_timeout_s": 0.5}
    with running_daemon(tmp_path, cfg) as (proc, ready, c):
        mid = start_exposure(c, n_frames=8, name="stall")
        evs = collect_until(c, mid)
        done = evs[-1][0]
        assert done["data"]["partial"] and done["data"]["stop_reason"] == "stall"
        assert sidecar(tmp_path, "stall")["frames_accepted"] == 3
        assert c.call("ping")["pong"]
        time.sleep(3.0)  # the camera wakes up
        assert c.expose(n_frames=4, name="after")["summary"]["frames_accepted"] == 4


def test_ring_overflow_drops_are_counted_exactly(tmp_path):
    cfg = {"fake": {"sim": {**SMALL_FAKE["sim"], "width": 1280, "height": 960}, "realtime": False, "prerender": 8},
           "ring_capacity": 2, "ring_policy": "drop_oldest", "preview_interval_s": 0}
    with running_daemon(tmp_path, cfg) as (proc, ready, c):
        mid = start_exposure(c, n_frames=300, name="flood", blur_fill="off")
        evs = collect_until(c, mid, timeout_s=60)
        dropped = [e["data"]["seq"] for e, _ in evs if e["type"] == "error" and e["data"]["code"] == "frame_dropped"]
        captured = [e["data"]["seq"] for e, _ in evs if e["type"] == "frame_captured"]
        side = sidecar(tmp_path, "flood")
        assert dropped, "the camera outran the stacker, so frames must have been dropped"
        assert side["dropped"]["ring"] == len(dropped) and side["dropped"]["ring_seqs"] == dropped
        assert sorted(captured + dropped) == list(range(300))  # every frame accounted for, none twice
        assert side["frames_seen"] == len(captured)
        assert side["partial"] is False or side["stop_reason"] == "complete"


def test_alignment_fails_on_several_frames(tmp_path):
    with running_daemon(tmp_path, faulty(misalign_at=[2, 4, 6], blank_at=[7])) as (proc, ready, c):
        mid = start_exposure(c, n_frames=9, name="shaky")
        evs = collect_until(c, mid)
        aligned = {e["data"]["seq"]: e["data"] for e, _ in evs if e["type"] == "frame_aligned"}
        assert sorted(s for s, a in aligned.items() if not a["accepted"]) == [2, 4, 6, 7]
        assert aligned[7]["reason"] == "blank"
        side = sidecar(tmp_path, "shaky")
        assert side["frames_accepted"] == 5 and side["frames_rejected"] == 4
        assert all(f.get("detail") for f in side["frames"] if not f["accepted"])
        assert c.expose(n_frames=4, name="fine")["summary"]["frames_rejected"] == 0


def test_frames_slower_than_the_frame_timeout_are_no_stall(tmp_path):
    # A frame every 1.5 s with frame_timeout_s = 1 (as a frame every 12 s with the default 10 s:
    # README's `expose --live --exposure-s 10 --interval-s 12`): the exposure ended as "stall" after
    # its first frame ("no frame for 1.0 s; the camera stopped delivering").
    with running_daemon(tmp_path, {"frame_timeout_s": 1.0}) as (proc, ready, c):
        mid = start_exposure(c, n_frames=3, exposure_s=0.5, interval_s=1.5, name="slow", blur_fill="off")
        evs = collect_until(c, mid, timeout_s=30)
        assert kinds(evs)[-1] == "result_ready"
        side = sidecar(tmp_path, "slow")
        assert side["stop_reason"] == "complete" and not side["partial"], (side["stop_reason"], side["errors"])
        assert side["frames_accepted"] == 3


def test_a_camera_lost_before_its_first_frame_is_said_as_lost(tmp_path, capsys):
    # The camera gone at the start of the burst: "no frame was accepted, so there is nothing to write:
    # ... (no_frames)", as if frames had come and all been rejected.
    from sssi_capture.cli import main as cli_main

    with running_daemon(tmp_path, faulty(disconnect_at=0)) as (proc, ready, c):
        capsys.readouterr()
        rc = cli_main(["expose", "--frames", "4", "--name", "gone", "-q", "--connect", ready["command"],
                       "--events", ready["events"]])
        err = capsys.readouterr().err
        assert rc == 1, err
        assert "no frame was accepted" not in err and "(disconnected)" in err, err
        assert c.call("status")["last_error"]["code"] == "disconnected"
