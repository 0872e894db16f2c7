"""The daemon stopping while `save` writes: its reply still goes out, and a save still running past the
grace is called a save, not an exposure."""
from __future__ import annotations

import logging
import threading
from types import SimpleNamespace

import pytest
import zmq

from test_unsaved import _daemon, _daemon_holding_an_unsaved_result, _save_in_background


def test_shutdown_during_a_save_still_delivers_the_saves_reply(small_disk, tmp_path, monkeypatch):
    """`shutdown` while the save's write hangs (injected, released by the stop): the daemon waits for the
    write and replies to the save, but closed its command socket with linger 0 right after queueing the
    reply, so `sssi save` could get no answer for a result that was written."""
    from daemon_util import wait_for_log

    cm, proc, ready, c = _daemon_holding_an_unsaved_result(small_disk, tmp_path, monkeypatch)
    try:
        saver, got = _save_in_background(ready)
        wait_for_log(proc, "sssi-fault: hanging at output_write")
        assert c.call("shutdown")["stopping"] is True
        assert proc.wait(timeout=60) == 0
        saver.join(timeout=60)
    finally:
        cm.__exit__(None, None, None)
    assert (small_disk / "night.json").exists()
    assert len(got) == 1 and isinstance(got[0], dict), got
    assert got[0]["ok"] and got[0]["result"]["paths"]["tiff"] == str(small_disk / "night.tiff"), got


@pytest.mark.parametrize("kind", ["save", "exposure"])
def test_a_worker_still_running_at_shutdown_is_named_for_what_it_is(tmp_path, caplog, kind):
    """Past shutdown_grace_s with `save` still writing, the log said "exposure still running at shutdown"."""
    d = _daemon(tmp_path)
    hold = threading.Event()
    d.worker = threading.Thread(target=hold.wait, name=f"sssi-{kind}", daemon=True)
    d.worker.start()
    ctx = zmq.Context()
    vars(d).update(ctx=ctx, cmd=ctx.socket(zmq.ROUTER), pub=ctx.socket(zmq.PUB), pull=ctx.socket(zmq.PULL),
                   web=None, capture=None, current_name="n", state="saving" if kind == "save" else "exposing",
                   saving={"name": "n", "as_name": None} if kind == "save" else None)
    d.s = SimpleNamespace(output_dir=tmp_path, shutdown_grace_s=30.0, runtime_dir=tmp_path / "rt", pid_file=None)
    if kind == "exposure":
        d.unsaved = {}
    logger = logging.getLogger("sssi.daemon")
    logger.addHandler(caplog.handler)
    try:
        d._close()
    finally:
        logger.removeHandler(caplog.handler)
        hold.set()
    said = [r.getMessage() for r in caplog.records if "still running at shutdown" in r.getMessage()]
    assert said, caplog.text
    if kind == "save":
        assert said[0].startswith("the save of 'n' still running at shutdown") and "exposure" not in said[0], said
    else:
        assert said[0].startswith("exposure still running at shutdown"), said


def test_a_reply_queued_just_before_the_daemon_closes_its_sockets_still_goes_out(tmp_path):
    """The same at the socket: a reply sent on the command socket, then ``_close`` at once (as the loop does
    when the save's word and the stop come together). With linger 0 the queued reply was thrown away."""
    import tempfile

    from sssi_capture.service.protocol import reply_ok

    rt = tempfile.mkdtemp(prefix="sssi-t-", dir="/tmp")
    d = _daemon(tmp_path)
    ctx = zmq.Context()
    d.ctx, d.web, d.capture, d.worker, d.driver, d.saving, d.current_name = ctx, None, None, None, None, None, None
    d.s = SimpleNamespace(output_dir=tmp_path, shutdown_grace_s=30.0, runtime_dir=tmp_path / "rt", pid_file=None,
                          bind=f"ipc://{rt}/cmd", events=f"ipc://{rt}/ev", curve=None)
    d.unsaved = {}
    d._bind()
    cctx = zmq.Context()
    client = cctx.socket(zmq.DEALER)
    client.setsockopt(zmq.LINGER, 0)
    client.connect(d.s.bind)
    try:
        client.send_multipart([b"", b"hello"])
        assert d.cmd.poll(5000)
        ident = d.cmd.recv_multipart()[0]
        big = b"x" * (4 << 20)  # a reply the transport cannot take in one go: still queued at close
        d.cmd.send_multipart([ident, b"", reply_ok("m1", {"saved": True}), big])
        d._close()
        assert client.poll(5000), "the reply queued before the close was dropped"
        got = client.recv_multipart()
        assert got[-1] == big
    finally:
        client.close()
        cctx.term()
        # A close that failed halfway must not leave the daemon's context to the garbage collector: its
        # term() would wait forever for the queued reply (it hung a whole test run once).
        if not ctx.closed:
            ctx.destroy(linger=0)
