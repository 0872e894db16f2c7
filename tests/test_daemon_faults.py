"""The fault matrix through a real daemon process (sssi_capture/service/daemon.py): an exception
and a hang at every stage boundary. Each exposure ends (a hang once it is aborted), names the
stage, writes what was stacked, leaves no thread behind, and the daemon goes on serving."""
import time
from contextlib import contextmanager

import pytest

from daemon_util import SMALL_FAKE, collect_until, running_daemon, wait_for_log
from sssi_capture import faults
from sssi_capture.service.client import Client

pytestmark = pytest.mark.slow

# driver_open is passed when the camera is opened again after it dropped off (it drops off at
# frame 2 of the first exposure); the fault then hits the second exposure's open.
AT = {"driver_open": 1, "blurfill_finish": 0, "output_write": 0, "blurfill_worker": 2, "event_emit": 6}
RAISE_END = {  # point: (type of the final event, stop_reason or error code, partial)
    "driver_open": ("error", "camera_unavailable", None),
    "driver_frames": ("result_ready", "camera_error", True),
    "ring_put": ("result_ready", "failed", True),
    "ring_get": ("result_ready", "failed", True),
    "registration": ("result_ready", "failed", True),
    "warp_sum": ("result_ready", "failed", True),
    "blurfill_worker": ("result_ready", "complete", False),
    "blurfill_finish": ("result_ready", "complete", False),
    "output_write": ("error", "write_failed", None),
    "event_emit": ("result_ready", "failed", True),
}


def config(point):
    fake = dict(SMALL_FAKE)
    if point == "driver_open":
        fake["faults"] = {"disconnect_at": 2, "reconnect_after_s": 0.0}
    return {"fake": fake, "frame_timeout_s": 5.0}


def expose(c, **args):
    c.wait_subscribed()
    rep, _ = c.call_raw("expose", {"n_frames": 20, "blur_fill": "auto", **args})
    assert rep["ok"], rep
    return rep["id"]


def wait_idle_and_threads(c, threads_before, timeout_s=10.0):
    """Idle, and the daemon's Python threads back to what they were (the worker may take a moment)."""
    deadline = time.monotonic() + timeout_s
    while True:
        st = c.call("status")
        if st["state"] == "idle" and set(st["threads"]) <= threads_before:
            return st
        if time.monotonic() > deadline:
            raise AssertionError(f"state {st['state']}, threads {st['threads']} (before: {sorted(threads_before)})")
        time.sleep(0.05)


def first_exposure_if_needed(c, point):
    if point == "driver_open":  # the camera drops off; the next exposure opens it again
        end = collect_until(c, expose(c, name="drop"))[-1][0]
        assert end["data"]["stop_reason"] == "disconnected"


def still_serving(c, name):
    end = collect_until(c, expose(c, name=name))[-1][0]
    assert end["type"] == "result_ready" and end["data"]["stop_reason"] == "complete", end


@contextmanager
def exposure_with_fault(point, kind, tmp_path, monkeypatch):
    """A daemon with the fault armed, its threads at rest, and the exposure that meets the fault."""
    monkeypatch.setenv("SSSI_INJECT_FAULT", f"{point}:{kind}@{AT.get(point, 3)}")
    with running_daemon(tmp_path, config(point)) as (proc, ready, c):
        threads_before = set(c.call("status")["threads"])
        first_exposure_if_needed(c, point)
        yield proc, c, threads_before, expose(c, name="hit")
        wait_idle_and_threads(c, threads_before)
        still_serving(c, "after")
        assert proc.poll() is None


@pytest.mark.parametrize("point", faults.POINTS)
def test_fault_matrix_daemon_raise(point, tmp_path, monkeypatch):
    with exposure_with_fault(point, "raise", tmp_path, monkeypatch) as (proc, c, threads_before, mid):
        evs = collect_until(c, mid)
        end = evs[-1][0]
        kind, what, partial = RAISE_END[point]
        assert end["type"] == kind and end["final"], end
        if kind == "result_ready":
            assert end["data"]["stop_reason"] == what and end["data"]["partial"] is partial
            res, _ = c.result("hit")
            stages = [e.get("stage") for e in res["summary"]["errors"]]
            assert point in stages, res["summary"]["errors"]
            if partial:
                assert res["summary"]["frames_accepted"] >= 1
        else:
            assert end["data"]["code"] == what and faults.STAGE_NAMES[point] + " failed" in end["data"]["message"]
        if point != "event_emit":  # with a broken event channel the error is in the result only
            named = [e for e, _ in evs if e["type"] == "error" and e["data"].get("stage") == point]
            assert named, [e["data"] for e, _ in evs if e["type"] == "error"]


@pytest.mark.parametrize("point", faults.POINTS)
def test_fault_matrix_daemon_hang_then_abort(point, tmp_path, monkeypatch):
    with exposure_with_fault(point, "hang", tmp_path, monkeypatch) as (proc, c, threads_before, mid):
        wait_for_log(proc, f"sssi-fault: hanging at {point}")
        assert c.call("status")["state"] != "idle"
        assert c.call("abort")["aborting"] is True
        end = collect_until(c, mid)[-1][0]
        assert end["final"] and end["type"] in ("result_ready", "error"), end


def test_sigterm_while_a_stage_hangs_stops_the_daemon(tmp_path, monkeypatch):
    monkeypatch.setenv("SSSI_INJECT_FAULT", "registration:hang@3")
    with running_daemon(tmp_path, config("registration")) as (proc, ready, c):
        expose(c, name="term")
        wait_for_log(proc, "sssi-fault: hanging at registration")
        proc.terminate()
        assert proc.wait(timeout=20) == 0
        assert (tmp_path / "out" / "term.tiff").exists()  # the partial result was saved


def test_a_client_that_disconnects_mid_exposure_changes_nothing(tmp_path):
    with running_daemon(tmp_path, {"fake": SMALL_FAKE}) as (proc, ready, c):
        gone = Client(ready["command"], ready["events"], timeout_s=5)
        gone.subscribe()
        gone.wait_subscribed()
        rep, _ = gone.call_raw("expose", {"n_frames": 15, "name": "left"})
        assert rep["ok"]
        gone.close()  # the photographer's phone drops off the network
        deadline = time.monotonic() + 30
        while c.call("status")["state"] != "idle":
            assert time.monotonic() < deadline, "the exposure never ended"
            time.sleep(0.05)
        res, _ = c.result("left")
        assert res["stop_reason"] == "complete" and res["summary"]["frames_accepted"] == 15
        still_serving(c, "next")
