"""The simulated camera in real-time mode: rendered ahead on a worker thread, frames at the
camera's pace, a frame that can't be rendered in time dropped and counted, no thread left."""
import threading
import time

import numpy as np
import pytest

from sssi_capture.sim.camera import SyntheticCamera
from sssi_capture.sim.scene import Scene, SimConfig

from test_drivers import BurstThread, interrupt_and_join

SMALL = {"width": 160, "height": 120, "color": True, "sprite": True, "rotator": True, "exposure_s": 0.005,
         "interval_s": 0.01}
# Where a test asserts that nothing was dropped, a pace a loaded CI machine keeps with room to spare
# (the rate the camera reaches is bench_cli.py's to measure, not a test's).
GENTLE = {**SMALL, "exposure_s": 0.02, "interval_s": 0.04}


def _threads():
    return {t for t in threading.enumerate()}


def test_realtime_frames_are_the_fast_renderers_at_the_cameras_times_and_no_thread_is_left():
    cam = SyntheticCamera(sim=GENTLE, realtime=True)
    before = _threads()
    with cam:
        got = list(cam.frames(n_frames=20))
    assert _threads() == before
    assert [f.seq for f in got] == list(range(20))
    assert np.allclose([f.t_start_s for f in got], [k * 0.04 for k in range(20)])
    assert all(f.metadata["render"] == "fast" for f in got)
    assert cam.stats.dropped == 0
    # Frames differ (fresh noise, moving things), and look like the exact renderer's on average.
    assert not np.array_equal(got[0].pixels, got[1].pixels)
    exact = Scene(SimConfig(**GENTLE, n_frames=20)).frame(3).pixels.astype(np.float64)
    assert abs(got[3].pixels.mean() - exact.mean()) < 2.0
    assert np.abs(got[3].pixels.astype(np.float64) - exact).mean() < 6.0  # same pose: only noise differs


def test_a_renderer_too_slow_for_the_rate_drops_counted_frames_instead_of_slowing_down(monkeypatch, caplog):
    real = Scene.fast_frame

    def slow(self, k):
        time.sleep(0.035)  # 3.5 frame intervals
        return real(self, k)

    monkeypatch.setattr(Scene, "fast_frame", slow)
    cam = SyntheticCamera(sim=SMALL, realtime=True)
    before = _threads()
    with cam, caplog.at_level("WARNING", logger="sssi.sim"):
        got = list(cam.frames(n_frames=40))
    assert _threads() == before
    dropped = cam.stats.dropped_reasons.get("render_behind", 0)
    assert dropped > 0 and len(got) + dropped == 40  # every slot is a frame or a counted drop
    times = [f.t_start_s for f in got]
    assert times[-1] > 0.3  # the slots keep the camera's times: gaps where frames were dropped
    assert any("render_behind" in r.getMessage() for r in caplog.records)
    assert "host_behind" not in cam.stats.dropped_reasons


def test_frames_not_taken_in_time_are_dropped_and_counted_as_host_behind():
    cam = SyntheticCamera(sim=SMALL, realtime=True)
    with cam:
        got = []
        for fr in cam.frames(n_frames=40):
            got.append(fr)
            if len(got) == 5:
                time.sleep(0.15)  # the taker stalls for 15 frame intervals
    d = cam.stats.dropped_reasons
    assert d.get("host_behind", 0) >= 8 and len(got) + d["host_behind"] + d.get("render_behind", 0) == 40, d
    assert got[-1].t_start_s > 0.35  # the camera kept its time


def test_interrupt_ends_a_realtime_burst_and_its_worker_at_once():
    # 20 s exposures: without the interrupt the first frame alone would take 20 s.
    cam = SyntheticCamera(sim={**SMALL, "exposure_s": 20.0, "interval_s": 30.0}, realtime=True)
    before = _threads()
    with cam:
        th = BurstThread(cam.frames(n_frames=100))
        time.sleep(0.2)  # the worker has rendered ahead and is waiting to hand frames over
        interrupt_and_join(cam, th)
    assert _threads() - before <= {th} and not th.is_alive()
    assert th.frames == []


def test_a_render_error_reaches_the_burst_and_leaves_no_thread(monkeypatch):
    def broken(self, k):
        if k == 2:
            raise RuntimeError("renderer bug")
        return Scene.__dict__["frame"](self, k)

    monkeypatch.setattr(Scene, "fast_frame", broken)
    cam = SyntheticCamera(sim=SMALL, realtime=True)
    before = _threads()
    with cam, pytest.raises(RuntimeError, match="renderer bug"):
        list(cam.frames(n_frames=5))
    assert _threads() == before


def test_a_realtime_pool_that_falls_behind_still_fills_in_order(monkeypatch):
    real = Scene.fast_frame

    def slow(self, k):
        time.sleep(0.12)  # 3 frame intervals
        return real(self, k)

    monkeypatch.setattr(Scene, "fast_frame", slow)
    cam = SyntheticCamera(sim=GENTLE, realtime=True, prerender=8)
    with cam:
        got = list(cam.frames(n_frames=12))
        assert cam.stats.dropped_reasons.get("render_behind", 0) > 0
        assert len(cam._pool_frames) == 8 and [f.seq for f in cam._pool_frames] == list(range(8))
        monkeypatch.setattr(Scene, "fast_frame", real)
        cam.stats.dropped_reasons.clear()
        got = list(cam.frames(n_frames=30))  # warm: the pool cycles, on time
    assert len(got) == 30 and cam.stats.dropped_reasons == {}


def test_a_bursts_own_exposure_beyond_the_cameras_range_is_refused_and_changes_nothing():
    # As a real camera does (and `configure` already did): a burst at 20 s on a camera that goes
    # to 10 s was taken, 20 s a frame, and its sidecar claimed it.
    from sssi_capture.drivers.base import UnsupportedSetting
    from sssi_capture.sim.camera import SyntheticCamera

    cam = SyntheticCamera(SimConfig(width=64, height=64, n_frames=2))
    with cam:
        before = {k: v.value for k, v in cam.settings().items()}
        with pytest.raises(UnsupportedSetting, match="exposure_s"):
            next(iter(cam.frames(n_frames=2, exposure_s=20.0)))
        with pytest.raises(UnsupportedSetting, match="interval_s"):
            next(iter(cam.frames(n_frames=2, interval_s=100.0)))
        assert {k: v.value for k, v in cam.settings().items()} == before
        assert len(list(cam.frames(n_frames=2, exposure_s=0.02))) == 2
