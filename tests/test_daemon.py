"""The daemon as users meet it: a real process, real ZeroMQ sockets."""
import json
import signal
import time

import pytest
import zmq

from sssi_capture.service.client import Client, DaemonError

from daemon_util import collect_until, running_daemon

pytestmark = pytest.mark.slow


def start(client, **args):
    client.wait_subscribed()
    rep, _ = client.call_raw("expose", args)
    assert rep["ok"], rep
    return rep["id"], rep["result"]["name"]


def test_expose_to_result_events_in_order_with_matching_counts(tmp_path):
    with running_daemon(tmp_path) as (proc, ready, c):
        assert c.call("ping")["pong"]
        mid, name = start(c, n_frames=8, name="first")
        evs = collect_until(c, mid)
        kinds = [e["type"] for e, _ in evs]
        assert kinds[0] == "exposure_started" and kinds[-1] == "result_ready"
        assert kinds.count("frame_captured") == 8 and kinds.count("frame_aligned") == 8 and kinds.count("progress") == 8
        assert kinds.index("closing") > max(i for i, k in enumerate(kinds) if k == "progress")
        # Per frame: captured, then aligned, then progress; seq numbers in order.
        seqs = [e["data"]["seq"] for e, _ in evs if e["type"] == "frame_captured"]
        assert seqs == list(range(8))
        ev_seq = [e["seq"] for e, _ in evs]
        assert ev_seq == sorted(ev_seq)
        prog = [e["data"] for e, _ in evs if e["type"] == "progress"]
        assert [p["frames"] for p in prog] == list(range(1, 9))
        assert prog[-1]["integrated_s"] == pytest.approx(0.08)
        previews = [b for e, b in evs if e["type"] == "preview"]
        assert previews and all(b[:2] == b"\xff\xd8" for b in previews)  # JPEG frames
        res, jpeg = c.result("first", preview=True)
        assert res["partial"] is False and res["summary"]["frames_accepted"] == 8
        assert jpeg[:2] == b"\xff\xd8"
        side = json.loads(open(res["paths"]["sidecar"]).read())
        assert side["frames_accepted"] == 8
        # Second exposure works the same.
        res2 = c.expose(n_frames=3, name="second")
        assert res2["summary"]["frames_accepted"] == 3


def test_busy_then_abort_answered_fast_and_partial_result(tmp_path):
    with running_daemon(tmp_path) as (proc, ready, c):
        mid, name = start(c, n_frames=400, name="long")
        time.sleep(0.3)
        with pytest.raises(DaemonError) as e:
            c.call("expose", n_frames=2)
        assert e.value.code == "busy"
        st = c.call("status")
        assert st["state"] == "exposing" and st["exposure"]["name"] == "long"
        assert c.call("abort")["aborting"] is True  # how fast: bench/bench_daemon.py measures it
        evs = collect_until(c, mid)
        done = evs[-1][0]
        assert done["type"] == "result_ready" and done["data"]["partial"] is True
        res, _ = c.result("long")
        assert res["stop_reason"] == "aborted" and 0 < res["summary"]["frames_accepted"] < 400
        side = json.loads(open(res["paths"]["sidecar"]).read())
        assert side["partial"] is True
        # and the daemon goes on
        assert c.expose(n_frames=2, name="after")["summary"]["frames_accepted"] == 2


def test_sigterm_saves_partial_result_and_exits(tmp_path):
    with running_daemon(tmp_path) as (proc, ready, c):
        mid, name = start(c, n_frames=400, name="interrupted")
        time.sleep(0.4)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        side = json.loads((tmp_path / "out" / "interrupted.json").read_text())
        assert side["partial"] is True and side["frames_accepted"] > 0
        assert (tmp_path / "out" / "interrupted.tiff").exists()


@pytest.mark.parametrize("payload,code", [
    (b"{not json", "bad_json"),
    (b"\xff\xfe", "bad_json"),
    (b"[1, 2]", "bad_request"),
    (json.dumps({"v": 1, "id": "a", "cmd": "frobnicate"}).encode(), "bad_request"),
    (json.dumps({"v": 2, "id": "a", "cmd": "ping"}).encode(), "bad_request"),
    (json.dumps({"v": 1, "id": "a", "cmd": "expose", "args": {"n_frames": "ten"}}).encode(), "bad_args"),
    (json.dumps({"v": 1, "id": "a", "cmd": "expose", "args": {"n_frames": 5, "exposure_s": -1}}).encode(), "bad_args"),
    (json.dumps({"v": 1, "id": "a", "cmd": "expose", "args": {"n_frames": 1000000}}).encode(), "bad_args"),
    (json.dumps({"v": 1, "id": "a", "cmd": "expose", "args": {"n_frames": 5, "name": ""}}).encode(), "bad_args"),
    (json.dumps({"v": 1, "id": "a", "cmd": "expose", "args": {"n_frames": 5, "name": "../etc"}}).encode(), "bad_name"),
    (json.dumps({"v": 1, "id": "a", "cmd": "expose", "args": {"n_frames": 5, "colour": 1}}).encode(), "bad_args"),
    (json.dumps({"v": 1, "id": "a", "cmd": "set_config", "args": {"values": {"exposure_s": 99.0}}}).encode(), "unsupported"),
    (json.dumps({"v": 1, "id": "a", "cmd": "set_config", "args": {"values": {"shutter": 1}}}).encode(), "bad_args"),
    (b"[" * 5000 + b"]" * 5000, "too_deep"),
])
def test_bad_input_gets_structured_error_and_daemon_keeps_serving(tmp_path, payload, code):
    with running_daemon(tmp_path) as (proc, ready, c):
        s = c.ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.connect(ready["command"])
        s.send(payload)
        assert s.poll(5000)
        rep = json.loads(s.recv())
        s.close()
        assert rep["ok"] is False and rep["error"]["code"] == code, rep
        assert rep["error"]["message"]
        assert c.call("ping")["pong"] is True
        assert c.call("status")["state"] == "idle"


def test_config_get_set_round_trip_and_cli(tmp_path):
    with running_daemon(tmp_path) as (proc, ready, c):
        got = c.call("get_config")["settings"]
        assert got["exposure_s"]["min"] > 0 and "pixel_format" in got
        c.call("set_config", values={"exposure_s": 0.005, "pixel_format": "mono16"})
        got = c.call("get_config")["settings"]
        assert got["exposure_s"]["value"] == 0.005 and got["pixel_format"]["value"] == "mono16"
        import subprocess
        import sys

        out = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "expose", "--frames", "3", "--name", "cli",
                              "--connect", ready["command"], "--events", ready["events"]],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip().splitlines()[-1].endswith("cli.tiff")
        st = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "status", "--json", "--connect", ready["command"]],
                            capture_output=True, text=True, timeout=60)
        assert json.loads(st.stdout)["last_result"] == "cli"


def test_unknown_config_key_is_named(tmp_path):
    import subprocess
    import sys

    conf = tmp_path / "bad.toml"
    conf.write_text('camera = "fake"\nshutter_speed = 3\n')
    out = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "serve", "--config", str(conf)],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "shutter_speed" in out.stderr


def test_client_times_out_cleanly_without_daemon(tmp_path):
    c = Client(f"ipc:///tmp/sssi-none-{time.time_ns()}.sock", "ipc:///tmp/none-ev.sock", timeout_s=0.2)
    with pytest.raises(DaemonError) as e:
        c.call("ping")
    assert e.value.code == "timeout" and "sssi serve" in e.value.message
    c.close()


def test_expose_with_denoise_says_what_it_did_and_refuses_a_bad_mode(tmp_path):
    with running_daemon(tmp_path) as (proc, ready, c):
        res = c.expose(n_frames=4, name="dn", denoise="auto")
        side = json.loads(open(res["paths"]["sidecar"]).read())
        assert side["request"]["denoise"] == "auto" and side["denoise"]["mode"] == "auto"
        assert "applied" in side["denoise"] and side["denoise"]["frames_measured"] == 4
        rep, _ = c.call_raw("expose", {"n_frames": 2, "denoise": "strong"})
        assert rep["ok"] is False and rep["error"]["code"] == "bad_args" and "denoise" in rep["error"]["message"]
        assert c.call("status")["state"] == "idle"
