"""The daemon's ``save`` (service/unsaved.py) on a name that is taken or not allowed: refused with a
fix that `sssi save` has, the result still kept; nothing written outside the output folder."""
from __future__ import annotations

import json
import re
from types import SimpleNamespace

import numpy as np
import pytest

from sssi_capture.service.protocol import ProtocolError, SaveArgs
from sssi_capture.service.unsaved import save_unwritten
from sssi_capture.unwritten import UnwrittenResult


def _daemon(out_dir, name="n"):
    """A daemon holding one kept result (its sidecar as an exposure's summary has it), with only what
    ``save`` and ``result`` read."""
    from sssi_capture.service.daemon import Daemon

    img = np.full((12, 16), 0.25, np.float32)
    kept = UnwrittenResult(name, img, {"frames_accepted": 3, "partial": False, "stop_reason": "complete"},
                           {"bits": 32, "fmt": "tiff"})
    d = Daemon.__new__(Daemon)
    vars(d).update(unsaved={name: kept}, s=SimpleNamespace(output_dir=out_dir), results={}, last_result=None)
    return d


def test_save_over_a_result_of_its_name_made_since_is_refused_with_a_fix_save_has_and_overwrite_does_it(tmp_path):
    """A result of the same name written since the failure (a `sssi stack -o`): kept, and the
    refusal's fix was "--overwrite, or overwrite=true", which `save` did not take."""
    (tmp_path / "n.tiff").write_bytes(b"earlier")
    (tmp_path / "n.json").write_text("{}")
    d = _daemon(tmp_path)
    with pytest.raises(ProtocolError) as e:
        save_unwritten(d, "m1", SaveArgs(name="n"))
    assert e.value.code == "bad_name" and "sssi save n --overwrite" in e.value.message, e.value.message
    assert (tmp_path / "n.tiff").read_bytes() == b"earlier" and list(d.unsaved) == ["n"]
    res = save_unwritten(d, "m2", SaveArgs(name="n", overwrite=True))
    assert res["paths"]["tiff"] == str(tmp_path / "n.tiff") and d.unsaved == {}
    assert json.loads((tmp_path / "n.json").read_text())["frames_accepted"] == 3


@pytest.mark.parametrize("other", ["../n", "sub/n", "/tmp/n"])
def test_save_as_a_path_is_refused_and_keeps_the_result(tmp_path, other):
    out = tmp_path / "out"
    out.mkdir()
    d = _daemon(out)
    with pytest.raises(ProtocolError) as e:
        save_unwritten(d, "m1", SaveArgs(name="n", as_name=other))
    assert e.value.code == "bad_name" and "still kept" in e.value.message
    assert list(d.unsaved) == ["n"] and sorted(p.name for p in tmp_path.rglob("*")) == ["out"]


def test_result_of_a_name_held_unsaved_says_so_and_how_to_save_it(tmp_path):
    """`sssi result NAME` of the result the daemon holds unsaved answered "no result named NAME in
    OUT", as if there were none, while `status` listed it."""
    from sssi_capture.service.daemon import Daemon
    from sssi_capture.service.protocol import ResultArgs

    d = Daemon.__new__(Daemon)  # only what ``_result`` reads
    vars(d).update(vars(_daemon(tmp_path)), current_name=None, state="idle")
    with pytest.raises(ProtocolError) as e:
        d._result("m1", ResultArgs(name="n"))
    assert e.value.code == "no_result" and "sssi save n" in e.value.message, e.value.message


# --------------------------------------------------------------------------- save on a worker (real daemon)
def _daemon_holding_an_unsaved_result(small_disk, tmp_path, monkeypatch, fault="hang"):
    """A real daemon whose result ``night`` the full disk refused, the disk then grown, and the
    save's write made to hang (``output_write`` is passed once by the exposure's own write, @0, then
    by the save's, @1) until the daemon begins to stop, as a slow card's write ends in its own time
    (``fault="raise"``: the save's write raises instead)."""
    import subprocess

    from daemon_util import collect_until, running_daemon, start_exposure

    monkeypatch.setenv("SSSI_INJECT_FAULT", f"output_write:{fault}@1")
    cm = running_daemon(tmp_path / "d", {"output_dir": str(small_disk), "shutdown_grace_s": 30.0})
    proc, ready, c = cm.__enter__()
    try:
        mid = start_exposure(c, n_frames=3, name="night", blur_fill="off")
        assert collect_until(c, mid)[-1][0]["data"]["code"] == "disk_full"
        subprocess.run(["mount", "-o", "remount,size=8m", str(small_disk)], check=True)
    except BaseException:
        cm.__exit__(None, None, None)
        raise
    return cm, proc, ready, c


def _save_in_background(ready, name="night"):
    """``save`` from its own client (a socket per thread), as `sssi save` sends it; its reply lands in the list."""
    import threading

    from sssi_capture.service.client import Client

    got: list = []

    def run():
        with Client(ready["command"], ready["events"], timeout_s=60) as s:
            try:
                got.append(s.call_raw("save", {"name": name}, timeout_s=60)[0])
            except Exception as e:  # the daemon went away before answering
                got.append(e)

    t = threading.Thread(target=run, name="test-save", daemon=True)
    t.start()
    return t, got


def _heartbeat_states(c, want, timeout_s=10.0):
    import time

    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        for ev, _ in c.events(timeout_s=0.3):
            if ev["type"] == "heartbeat":
                seen.append(ev["data"]["state"])
                if ev["data"]["state"] == want:
                    return seen
    raise AssertionError(f"no heartbeat said {want!r} (heartbeats said {seen})")


def test_save_writes_on_a_worker_and_the_daemon_answers_meanwhile(small_disk, tmp_path, monkeypatch):
    """`save` wrote on the daemon's command thread: heartbeats, `status` and `ping` stopped for the
    whole write (seconds for a 24 MP float32 TIFF, longer on an SD card). Now it writes on a worker;
    `status` says `saving` and which result, `expose` and a second `save` are `busy` naming it, and
    `shutdown` waits for the write, whose reply the client gets, and the result is on disk."""
    from daemon_util import wait_for_log

    cm, proc, ready, c = _daemon_holding_an_unsaved_result(small_disk, tmp_path, monkeypatch)
    try:
        saver, got = _save_in_background(ready)
        wait_for_log(proc, "sssi-fault: hanging at output_write")
        assert c.call("ping", timeout_s=5)["pong"] is True
        st = c.call("status", timeout_s=5)
        assert st["state"] == "saving" and st["saving"]["name"] == "night", st
        assert st["unsaved"] == ["night"] and st["exposure"] is None, st  # kept until it is written
        _heartbeat_states(c, "saving")
        rep, _ = c.call_raw("expose", {"n_frames": 2, "name": "next"})
        assert not rep["ok"] and rep["error"]["code"] == "busy" and "'night' is being saved" in \
            rep["error"]["message"], rep
        rep, _ = c.call_raw("save", {"name": "night"})
        assert not rep["ok"] and rep["error"]["code"] == "busy" and "'night' is being saved" in \
            rep["error"]["message"], rep
        assert c.call("abort")["aborting"] is False  # a save is not aborted: it would leave the result half-written
        assert got == [] and saver.is_alive()
        assert c.call("shutdown")["stopping"] is True  # releases the hang: the write goes on, and is waited for
        assert proc.wait(timeout=60) == 0
        saver.join(timeout=60)
    finally:
        cm.__exit__(None, None, None)
    log = "".join(proc.log)
    assert (small_disk / "night.tiff").exists() and (small_disk / "night.json").exists(), log
    side = json.loads((small_disk / "night.json").read_text())
    assert side["paths"]["tiff"] == str(small_disk / "night.tiff")
    assert "saved the result of 'night'" in log, log  # by the save itself, not again on the way out
    assert "written at shutdown" not in log and "lost with the daemon" not in log, log


def test_sigterm_during_a_save_waits_for_it_and_keeps_the_result(small_disk, tmp_path, monkeypatch):
    """SIGTERM (systemctl stop) while `save` writes: the daemon waits for the write (bounded by
    shutdown_grace_s) and the result is on disk, written once."""
    from daemon_util import wait_for_log

    cm, proc, ready, c = _daemon_holding_an_unsaved_result(small_disk, tmp_path, monkeypatch)
    try:
        saver, got = _save_in_background(ready)
        wait_for_log(proc, "sssi-fault: hanging at output_write")
        assert c.call("status", timeout_s=5)["state"] == "saving"
        proc.terminate()
        assert proc.wait(timeout=60) == 0
        saver.join(timeout=60)
    finally:
        cm.__exit__(None, None, None)
    log = "".join(proc.log)
    assert sorted(p.name for p in small_disk.iterdir()) == ["night.jpg", "night.json", "night.tiff"], log
    assert "saved the result of 'night'" in log, log
    assert "written at shutdown" not in log and "lost with the daemon" not in log, log


def test_a_save_still_writing_at_exit_is_left_to_it_and_said(tmp_path, caplog):
    """The daemon stops past shutdown_grace_s while `save` still writes: writing the result a second
    time beside it (save_at_exit) would race it for the same files; it is left to the save, and the
    log says it may be lost and how to tell."""
    import logging
    import threading

    from sssi_capture.service.unsaved import save_at_exit

    d = _daemon(tmp_path)
    hold = threading.Event()
    d.worker = threading.Thread(target=hold.wait, name="sssi-save", daemon=True)  # the save, still writing
    d.worker.start()
    d.saving, d.s.shutdown_grace_s = {"name": "n", "as_name": None}, 30.0
    logger = logging.getLogger("sssi.daemon")
    logger.addHandler(caplog.handler)
    try:
        save_at_exit(d)
    finally:
        logger.removeHandler(caplog.handler)
        hold.set()
    assert list(tmp_path.iterdir()) == []
    assert "'n' may be lost" in caplog.text and "n.json" in caplog.text, caplog.text


def test_status_in_words_says_what_is_being_saved_and_what_is_kept():
    from sssi_capture.service.client import _status_text

    st = {"state": "saving", "camera": "fake", "camera_open": True, "uptime_s": 3, "pid": 1, "exposure": None,
          "saving": {"name": "night", "as_name": "night2", "elapsed_s": 2.5}, "unsaved": ["night"]}
    text = _status_text(st)
    assert "saving the result of night as night2: 2.5 s so far" in text, text
    assert "unsaved (its write failed; `sssi save NAME` writes it): night" in text, text


def test_a_saved_result_is_kept_as_an_exposure_s_is_at_most_100_and_as_its_sidecar_reads_back(tmp_path):
    """`save` kept its result with its own copy of the daemon's bookkeeping, without the 100-result
    cap (a live session saving result after result grew the daemon's memory without bound); and
    built its outcome as the read back from disk does, twice over. One place does each now."""
    from sssi_capture.capture import ExposureOutcome
    from sssi_capture.frames import StopReason
    from sssi_capture.service.protocol import ResultArgs

    d = _daemon(tmp_path)
    vars(d).update(current_name=None, state="idle")
    for i in range(100):
        d.results[f"old{i}"] = ExposureOutcome(f"old{i}", {}, False, StopReason.COMPLETE)
    res = save_unwritten(d, "m1", SaveArgs(name="n"))
    assert len(d.results) == 100 and "old0" not in d.results and d.last_result == "n"
    assert list(d.results)[-1] == "n" and res["paths"] == d.results["n"].paths
    saved = d.results.pop("n")  # as a restarted daemon finds it: from its sidecar
    again = d._result_on_disk("n", "m2")
    assert (again.paths, again.partial, again.stop_reason, again.summary) == \
        (saved.paths, saved.partial, saved.stop_reason, saved.summary)
    assert d._result("m3", ResultArgs(name="n"))[0]["summary"]["frames_accepted"] == 3


def test_a_save_whose_write_crashes_says_so_keeps_the_result_and_the_daemon_serves_on(small_disk, tmp_path,
                                                                                       monkeypatch):
    """A bug in the save's write (here an injected raise) on the worker: the reply says so and that
    the result is still kept, the daemon is idle again and answers, and the next save writes it."""
    cm, proc, ready, c = _daemon_holding_an_unsaved_result(small_disk, tmp_path, monkeypatch, fault="raise")
    try:
        rep, _ = c.call_raw("save", {"name": "night"}, timeout_s=30)
        assert not rep["ok"] and rep["error"]["code"] == "internal", rep
        assert "InjectedFault" in rep["error"]["message"] and "still kept" in rep["error"]["message"], rep
        st = c.call("status")
        assert st["state"] == "idle" and st["saving"] is None and st["unsaved"] == ["night"], st
        res = c.call("save", timeout_s=30, name="night")
        assert res["paths"]["tiff"] == str(small_disk / "night.tiff") and c.call("status")["unsaved"] == []
    finally:
        cm.__exit__(None, None, None)


def test_sssi_save_whose_reply_is_late_says_the_daemon_is_still_writing(capsys):
    """`sssi save` waits for the reply, sent once the result is written; past its wait it said "no
    reply ...; is `sssi serve` running?" while the daemon was writing (a slow card): now it says that
    the write goes on and how to learn when it is done."""
    from sssi_capture.service import client as cl

    class Slow:
        def call(self, cmd, timeout_s=None, **args):
            if cmd == "save":
                raise cl.DaemonTimeout("timeout", f"no reply to 'save' within {timeout_s} s; is `sssi serve` running?")
            return {"state": "saving", "saving": {"name": "night", "as_name": None, "elapsed_s": 61.2}}

    a = SimpleNamespace(timeout_s=5.0, name="night", as_name=None, discard=False, overwrite=False)
    with pytest.raises(cl.DaemonTimeout) as e:
        cl._save(Slow(), a)
    assert "still writing the result of night (61 s so far)" in e.value.message, e.value.message
    # It names commands that exist: there is no `sssi result` (the wire's `result` has no CLI verb);
    # `sssi status` says idle and names the last result once it is written.
    assert "`sssi status`" in e.value.message and "is `sssi serve` running" not in e.value.message
    from sssi_capture.cli import build_parser
    verbs = set(build_parser()._subparsers._group_actions[0].choices)
    named = set(re.findall(r"`sssi ([a-z]+)", e.value.message))
    assert named and named <= verbs, (named - verbs, e.value.message)
