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
def test_kept_raw_burst_replays_to_the_same_picture(tmp_path):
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


def test_a_full_disk_stops_keeping_raw_frames_but_not_the_exposure(tmp_path, monkeypatch):
    """Every file the raw keeper tries to create in NAME.burst/ meets ENOSPC. It says so once
    (raw_not_kept, disk_full, not fatal), stacking goes on, and the result is written.

    The full disk is made where Python meets the file system (os.open, open/io.open for writing,
    os.replace/os.rename into the burst folder), so it does not matter how the keeper's write is
    imported or spelled."""
    import builtins
    import errno
    import io

    import tifffile

    from sssi_capture.capture import ExposureRequest, run_exposure
    from sssi_capture.sim.camera import SyntheticCamera

    out = tmp_path / "out"
    burst = (out / "full.burst").resolve()
    refused = []

    def in_burst(path) -> bool:
        if isinstance(path, int):  # a file descriptor
            return False
        return burst in Path(os.fsdecode(path)).resolve().parents

    def no_space(path):
        refused.append(os.path.basename(os.fsdecode(path)))
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), os.fsdecode(path))

    real_os_open, real_replace, real_rename, real_open = os.open, os.replace, os.rename, builtins.open

    def os_open(path, flags, *a, **k):
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) and in_burst(path):
            no_space(path)
        return real_os_open(path, flags, *a, **k)

    def replace(src, dst, *a, **k):
        if in_burst(dst):
            no_space(dst)
        return real_replace(src, dst, *a, **k)

    def rename(src, dst, *a, **k):
        if in_burst(dst):
            no_space(dst)
        return real_rename(src, dst, *a, **k)

    def open_(file, mode="r", *a, **k):
        if any(c in mode for c in "wax+") and in_burst(file):
            no_space(file)
        return real_open(file, mode, *a, **k)

    monkeypatch.setattr(os, "open", os_open)
    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(os, "rename", rename)
    monkeypatch.setattr(builtins, "open", open_)
    monkeypatch.setattr(io, "open", open_)  # pathlib's write_bytes and friends

    events = []
    with SyntheticCamera({"width": 320, "height": 240, "seed": 4}) as cam:
        outcome = run_exposure(cam, ExposureRequest(n_frames=6, name="full", keep_raw=True, blur_fill="off"), out,
                               emit=lambda kind, data: events.append((kind, data)))
    monkeypatch.undo()

    assert refused, "the raw keeper never tried to write into full.burst/"
    raw = [(i, d) for i, (kind, d) in enumerate(events) if kind == "error" and d.get("code") == "raw_not_kept"]
    assert len(raw) == 1, [e for e in events if e[0] == "error"]  # said once; the keeper then stops trying
    at, err = raw[0]
    assert err["disk_full"] is True and err["message"]
    # Not fatal: no other error, and frames were still aligned and stacked after it.
    assert [d for kind, d in events if kind == "error" and d.get("code") != "raw_not_kept"] == []
    assert len([d for kind, d in events[at:] if kind == "frame_aligned" and d["accepted"]]) >= 5
    assert outcome.partial is False and outcome.summary["frames_accepted"] == 6
    # The result is written (outside the burst folder) and the burst folder holds no half-written frames.
    img = tifffile.imread(outcome.paths["tiff"])
    assert img.shape[:2] == (240, 320) and np.isfinite(img).all() and img.max() > 0
    side = json.loads(Path(outcome.paths["sidecar"]).read_text())
    assert side["frames_accepted"] == 6 and side["raw_burst"] is None
    assert not burst.exists() or list(burst.iterdir()) == []


@pytest.mark.slow
def test_a_full_disk_for_the_result_is_reported_and_the_daemon_keeps_serving(tmp_path):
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
            # The result (0.9 MB of float32 TIFF alone) cannot be written to 256 kB: said, with what to do.
            assert errs and errs[-1]["code"] == "disk_full" and "free space" in errs[-1]["message"]
            assert c.call("ping")["pong"] and c.call("status")["state"] == "idle"
    finally:
        subprocess.run(["umount", str(mnt)])
