"""Daemon shutdown while the exposure's capture thread outlives capture.stop()'s 2 s (a long RAW download,
a driver blocked in a read): the camera's settings are put back before the camera is closed, and SIGTERM
still ends the daemon in bounded time. An in-process daemon (its run() on this, the main, thread, so that
it takes a real SIGTERM) over real ZeroMQ sockets, on a driver whose frame read blocks."""
import logging
import os
import signal
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from sssi_capture.drivers.base import DriverBase, SettingInfo
from sssi_capture.frames import MONO8, Frame


class BlockedRead(DriverBase):
    """A camera whose read of frame ``block_at`` blocks for ``block_s`` whatever interrupt() says, as a RAW
    download in progress does; ``release`` ends it early. Its exposure is the setting a burst sets and puts
    back; ``log`` records sets and the close, in order."""

    name = "blocked"

    def __init__(self, block_at=3, block_s=4.0):
        super().__init__()
        self.exposure_s, self.block_at, self.block_s = 0.01, block_at, block_s
        self.log, self.blocked, self.release = [], threading.Event(), threading.Event()
        noise = np.random.default_rng(5).uniform(0, 255, (120, 160)).astype(np.float32)
        self.texture = cv2.GaussianBlur(noise, (0, 0), 2.0).clip(0, 255).astype(np.uint8)  # something to register

    def open(self):
        self.log.append(("open",))
        super().open()

    def close(self):
        self.log.append(("close",))
        super().close()

    def settings(self):
        return {"exposure_s": SettingInfo("exposure_s", "float", self.exposure_s, 1e-4, 10.0)}

    def configure(self, **values):
        self._require_open()
        self.check_settings(values)
        self._note_set(values)
        self.exposure_s = values.get("exposure_s", self.exposure_s)
        self.log.append(("exposure_s", self.exposure_s))

    def _begin_burst(self):
        return 0.02

    def _raw_frames(self, burst):
        t0 = time.monotonic()
        for k in range(burst.n_frames):
            if self.interrupted:
                return
            if k == self.block_at:
                self.blocked.set()
                self.release.wait(self.block_s)  # not interruptible: the read runs to its end
            else:
                self._sleep(0.02)
            px = self.texture
            yield Frame(pixels=px, seq=k, t_start_s=time.monotonic() - t0, exposure_s=self.exposure_s,
                        pixel_format=MONO8)


def _serve(tmp_path, driver, grace_s, until):
    """Run a daemon on ``driver`` on this thread; ``until(client)`` runs beside it and sends SIGTERM. The
    seconds from SIGTERM to run()'s return."""
    from sssi_capture.service.client import Client
    from sssi_capture.service.config import load_settings
    from sssi_capture.service.daemon import Daemon

    rt = Path(tempfile.mkdtemp(prefix="sssi-t-", dir="/tmp"))
    s = load_settings(None, camera="fake", bind=f"ipc://{rt}/cmd", events=f"ipc://{rt}/ev",
                      output_dir=str(tmp_path / "out"), runtime_dir=str(rt), shutdown_grace_s=grace_s,
                      heartbeat_s=0.2, preview_interval_s=0)
    d = Daemon(s, driver)
    sent, failed = {}, []

    def side():
        try:
            time.sleep(0.3)
            c = Client(s.bind, s.events, timeout_s=5)
            try:
                until(c)
            finally:
                c.close()
        except BaseException as e:  # said after run() returns
            failed.append(e)
        sent["at"] = time.monotonic()
        os.kill(os.getpid(), signal.SIGTERM)

    old = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    t = threading.Thread(target=side, daemon=True)
    t.start()
    try:
        assert d.run() == 0
    finally:
        signal.signal(signal.SIGTERM, old[0])
        signal.signal(signal.SIGINT, old[1])
    took = time.monotonic() - sent["at"]
    t.join(5)
    if failed:
        raise failed[0]
    return took


def _expose_until_blocked(driver):
    def until(c):
        c.wait_subscribed()
        rep, _ = c.call_raw("expose", {"n_frames": 200, "exposure_s": 0.002, "name": "blocked", "blur_fill": "off"})
        assert rep["ok"], rep
        assert driver.blocked.wait(10), "the read never blocked"
        return rep["id"]
    return until


def test_sigterm_with_a_read_blocked_past_the_capture_grace_puts_the_settings_back_before_closing(tmp_path, caplog):
    # The read blocks 4 s, past capture.stop()'s 2 s: the exposure ended, its worker with it, and the daemon
    # closed the camera under the still running capture, whose put-back then found the camera closed
    # ("put back when it is opened again": never, the daemon was gone). The camera was left at 2 ms.
    caplog.set_level(logging.INFO)
    drv = BlockedRead(block_s=4.0)
    took = _serve(tmp_path, drv, 120.0, _expose_until_blocked(drv))
    assert drv.log[-2:] == [("exposure_s", 0.01), ("close",)], drv.log
    assert ("exposure_s", 0.002) in drv.log
    # Which of two events ended the wait, the read (4 s) or the grace (120 s): told apart with a margin of
    # 15 times the read, not a speed figure.
    assert took < 60, took
    assert "could not put" not in caplog.text, caplog.text
    assert (tmp_path / "out" / "blocked.json").is_file()  # the partial result was written


def test_sigterm_with_a_read_blocked_past_the_shutdown_grace_ends_in_bounded_time_and_says_so(tmp_path, caplog):
    # A read that never ends: the daemon still stops after shutdown_grace_s, leaves the camera open under it
    # (closing it there could crash the process in libgphoto2), and says the settings were not put back.
    caplog.set_level(logging.INFO)
    drv = BlockedRead(block_s=60.0)
    try:
        took = _serve(tmp_path, drv, 3.0, _expose_until_blocked(drv))
        assert took < 30, took  # ended by the grace (3 s), not by the read (60 s): a bound, not a speed figure
        assert ("close",) not in drv.log, drv.log
        said = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
        assert any("still" in m and "not put back" in m and "sssi config set" in m for m in said), said
    finally:
        drv.release.set()


def test_no_exposure_or_setting_starts_while_the_last_capture_still_reads(tmp_path):
    # Aborted while its read blocks: the exposure ended after capture.stop()'s 2 s and the daemon went idle,
    # with the capture still inside the driver's burst. The next expose started a second burst on the same
    # camera (which cleared the first one's interrupt and what it had set), and set_config wrote to it.
    from sssi_capture.service.client import DaemonError

    drv = BlockedRead(block_s=30.0)
    said = {}

    def until(c):
        from daemon_util import collect_until

        mid = _expose_until_blocked(drv)(c)
        c.call("abort")
        said["end"] = [ev["type"] for ev, _ in collect_until(c, mid)][-1]
        for cmd, args in (("expose", {"n_frames": 2, "name": "next", "blur_fill": "off"}),
                          ("set_config", {"values": {"exposure_s": 0.005}})):
            try:
                c.call(cmd, **args)
            except DaemonError as e:
                said[cmd] = (e.code, e.message)
        drv.release.set()
        deadline = time.monotonic() + 10
        while (drv.log[-1] != ("exposure_s", 0.01) or c.call("status")["state"] != "idle") \
                and time.monotonic() < deadline:  # the burst put it back
            time.sleep(0.05)
        said["after"] = c.call("set_config", values={"exposure_s": 0.005})

    try:
        _serve(tmp_path, drv, 10.0, until)
    finally:
        drv.release.set()
    assert said["end"] in ("result_ready", "error"), said
    for cmd in ("expose", "set_config"):
        assert said.get(cmd, ("",))[0] == "busy" and "still" in said[cmd][1], said
    assert drv.log.count(("exposure_s", 0.002)) == 1, drv.log  # one burst
    assert said["after"]["settings"]["exposure_s"]["value"] == 0.005


@pytest.mark.parametrize("block_at,stacked", [(0, False), (3, True)])
def test_the_stopping_word_says_whether_anything_stacked_is_written(tmp_path, block_at, stacked):
    # SIGTERM mid-exposure: the daemon told the exposure's client "what it stacked is written, partial" even
    # when no frame had been stacked yet (the read of the first frame still blocked), and then no result came.
    from daemon_util import collect_until

    drv = BlockedRead(block_at=block_at, block_s=3.0)
    said = {}

    def until(c):
        mid = _expose_until_blocked(drv)(c)
        if stacked:  # the frames before the blocked read are in the stack (their progress reached the daemon)
            deadline = time.monotonic() + 10
            while (c.call("status").get("exposure") or {}).get("accepted", 0) < 1 and time.monotonic() < deadline:
                time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)
        events = collect_until(c, mid, timeout_s=30)
        said["stopping"] = [ev["data"]["message"] for ev, _ in events
                            if ev["type"] == "error" and ev["data"].get("code") == "daemon_stopping"]
        said["end"] = events[-1][0]["type"]
        drv.release.set()

    try:
        _serve(tmp_path, drv, 10.0, until)
    finally:
        drv.release.set()
    assert len(said["stopping"]) == 1, said
    if stacked:
        assert "what it stacked is written, partial" in said["stopping"][0] and said["end"] == "result_ready", said
    else:
        assert "no frame was stacked yet, so nothing is written" in said["stopping"][0], said
        assert "is written, partial" not in said["stopping"][0] and said["end"] == "error", said
