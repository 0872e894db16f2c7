"""Who may connect, where results may go, and that nothing is half-written."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from daemon_util import collect_until, running_daemon, write_toml

ROOT = Path(__file__).resolve().parents[1]


def serve(tmp_path, cfg, timeout=20):
    conf = tmp_path / "s.toml"
    write_toml(conf, {"output_dir": str(tmp_path / "out"), "runtime_dir": str(tmp_path / "rt"), **cfg})
    return subprocess.run([sys.executable, "-m", "sssi_capture.cli", "serve", "--config", str(conf)],
                          capture_output=True, text=True, timeout=timeout)


def test_refuses_network_bind_without_curve(tmp_path):
    out = serve(tmp_path, {"bind": "tcp://0.0.0.0:5599", "events": "tcp://127.0.0.1:5598"})
    assert out.returncode == 2
    assert "refusing to bind tcp://0.0.0.0:5599" in out.stderr and "CURVE" in out.stderr


def test_default_binds_only_ipc(tmp_path):
    with running_daemon(tmp_path) as (proc, ready, c):
        assert ready["command"].startswith("ipc://") and ready["events"].startswith("ipc://")


@pytest.mark.slow
def test_curve_client_without_the_key_gets_nothing(tmp_path):
    import zmq.auth

    keys = tmp_path / "keys"
    clients = tmp_path / "clients"
    keys.mkdir()
    clients.mkdir()
    server_pub, server_sec = zmq.auth.create_certificates(str(keys), "server")
    client_pub, client_sec = zmq.auth.create_certificates(str(keys), "client")
    os.rename(client_pub, clients / "client.key")
    _, stranger_sec = zmq.auth.create_certificates(str(keys), "stranger")
    port = 20000 + os.getpid() % 20000
    cfg = {"bind": f"tcp://127.0.0.1:{port}", "events": f"tcp://127.0.0.1:{port + 1}",
           "curve": {"server_secret_file": str(server_sec), "clients_dir": str(clients)}}
    with running_daemon(tmp_path, cfg) as (proc, ready, _c):
        from sssi_capture.service.client import Client, DaemonError

        spub, _ = zmq.auth.load_certificate(str(server_sec))
        cpub, csec = zmq.auth.load_certificate(str(client_sec))
        ok = Client(ready["command"], ready["events"], timeout_s=3,
                    curve={"server_public": spub, "public": cpub, "secret": csec})
        assert ok.call("ping")["pong"]
        ok.close()
        xpub, xsec = zmq.auth.load_certificate(str(stranger_sec))
        for curve in (None, {"server_public": spub, "public": xpub, "secret": xsec}):
            bad = Client(ready["command"], ready["events"], timeout_s=1, curve=curve)
            with pytest.raises(DaemonError) as e:
                bad.call("ping")
            assert e.value.code == "timeout"
            bad.close()
        # And the events: a plain subscriber hears nothing, not even heartbeats.
        ctx = zmq.Context.instance()
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(ready["events"])
        assert not sub.poll(1500)
        sub.close()


def test_names_are_confined_and_results_not_overwritten(tmp_path):
    from sssi_capture.output import OutputError, safe_output_base

    for bad in ("../x", "/etc/passwd", "a/b", "..", ".hidden", "", "x" * 200, "na\x00me"):
        with pytest.raises(OutputError):
            safe_output_base(tmp_path, bad)
    with running_daemon(tmp_path) as (proc, ready, c):
        c.expose(n_frames=2, name="once")
        from sssi_capture.service.client import DaemonError

        with pytest.raises(DaemonError) as e:
            c.call("expose", n_frames=2, name="once")
        assert e.value.code == "bad_name" and "overwrite" in e.value.message
        assert c.expose(n_frames=2, name="once", overwrite=True)["summary"]["frames_accepted"] == 2


def test_a_failed_write_leaves_the_old_file_and_no_debris(tmp_path, monkeypatch):
    from sssi_capture import output

    p = tmp_path / "r.tiff"
    output.write_tiff(p, np.ones((4, 4), np.float32))
    old = p.read_bytes()

    def crash(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(output.os, "replace", crash)
    with pytest.raises(OSError):
        output.write_tiff(p, np.zeros((4, 4), np.float32))
    assert p.read_bytes() == old
    assert [q.name for q in tmp_path.iterdir()] == ["r.tiff"]  # the temporary file is gone too


def test_nothing_unpickles():
    hits = [str(f) for f in ROOT.rglob("*.py") if ".venv" not in f.parts
            and ("recv_py" + "obj") in f.read_text(errors="ignore")]
    assert hits == []


@pytest.mark.slow
def test_kept_raw_burst_replays_and_full_disk_is_reported(tmp_path):
    with running_daemon(tmp_path) as (proc, ready, c):
        res = c.expose(n_frames=6, name="keep", keep_raw=True, blur_fill="off")
        burst = tmp_path / "out" / "keep.burst"
        meta = json.loads((burst / "burst.json").read_text())
        assert len(meta["files"]) == 6
    # The kept burst replays through `sssi stack` to the same picture.
    from sssi_capture.cli import main as cli_main
    import tifffile

    assert cli_main(["stack", str(burst), "-o", str(tmp_path / "again.tiff"), "--no-blur"]) == 0
    a = tifffile.imread(res["paths"]["tiff"])
    b = tifffile.imread(tmp_path / "again.tiff")
    assert np.abs(a - b).max() < 1e-6

    # A full disk: the daemon says so and keeps serving.
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a small tmpfs here (not root?)")
    try:
        with running_daemon(tmp_path / "d", {"output_dir": str(mnt)}) as (proc, ready, c):
            c.wait_subscribed()
            rep, _ = c.call_raw("expose", {"n_frames": 4, "name": "big", "keep_raw": True})
            evs = collect_until(c, rep["id"])
            errs = [e["data"] for e, _ in evs if e["type"] == "error"]
            # The kept frames stop first (said, not fatal), then the result itself cannot be written.
            assert any(x["code"] == "raw_not_kept" and x["disk_full"] for x in errs) or errs[-1]["code"] == "disk_full"
            assert errs[-1]["code"] == "disk_full" and "free space" in errs[-1]["message"]
            assert c.call("ping")["pong"] and c.call("status")["state"] == "idle"
    finally:
        subprocess.run(["umount", str(mnt)])
