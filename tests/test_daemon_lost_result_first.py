"""A camera lost mid-burst (it stalled in a read that does not return): the exposure's result is said at
once, and the daemon then waits (up to shutdown_grace_s) for the capture to leave the driver before closing
the camera. The wait came first, on the exposure's worker, so result_ready came only after the stuck read
ended. An in-process daemon over real ZeroMQ sockets, on a driver whose frame read blocks."""
import logging
import time

import pytest

import sssi_capture.service.config as config
from test_daemon_shutdown import BlockedRead, _serve


def test_a_camera_lost_in_a_stuck_read_gives_its_result_before_the_wait_to_close_it(tmp_path, monkeypatch, caplog):
    caplog.set_level(logging.INFO)
    load = config.load_settings
    monkeypatch.setattr(config, "load_settings", lambda *a, **kw: load(*a, frame_timeout_s=1.0, **kw))
    drv = BlockedRead(block_at=3, block_s=60.0)
    said = {}

    def until(c):
        from daemon_util import collect_until

        c.wait_subscribed()
        rep, _ = c.call_raw("expose", {"n_frames": 50, "name": "lost", "blur_fill": "off"})
        assert rep["ok"], rep
        assert drv.blocked.wait(10), "the read never blocked"
        try:
            end = collect_until(c, rep["id"], timeout_s=8.0)[-1][0]  # the stall is seen after 1 s
            said["end"] = (end["type"], end["data"].get("stop_reason"))
        except TimeoutError:
            said["end"] = None
        drv.log.append(("result said",))
        said["busy"] = c.call_raw("expose", {"n_frames": 2, "name": "next", "blur_fill": "off"})[0]
        drv.release.set()  # the read returns: the capture puts the settings back, then the camera is closed
        deadline = time.monotonic() + 10
        while ("close",) not in drv.log and time.monotonic() < deadline:
            time.sleep(0.05)

    try:
        _serve(tmp_path, drv, 30.0, until)
    finally:
        drv.release.set()
    assert said["end"] == ("result_ready", "stall"), (said, drv.log)
    assert drv.log.index(("result said",)) < drv.log.index(("close",)), drv.log
    # While the stuck read goes on, the next exposure waits for the camera, saying so.
    assert not said["busy"]["ok"] and said["busy"]["error"]["code"] == "busy", said["busy"]
    assert (tmp_path / "out" / "lost.json").is_file()
