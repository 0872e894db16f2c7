"""The drivers' shared burst loop (DriverBase.frames) on a tiny scripted camera, and interrupt()
on the simulated camera. The hardware drivers' own parts are tested in test_aravis.py,
test_v4l2.py and test_gphoto.py (they import BurstThread from here)."""
import threading
import time

import numpy as np
import pytest

from sssi_capture.drivers.base import CameraError, Driver, DriverBase
from sssi_capture.frames import MONO8, Frame
from sssi_capture.sim.camera import SyntheticCamera


class BurstThread(threading.Thread):
    """Consumes a burst on its own thread, as the capture thread does; keeps its frames and error."""

    def __init__(self, burst):
        super().__init__(name="test-burst", daemon=True)
        self.burst, self.frames, self.error = burst, [], None
        self.start()

    def run(self):
        try:
            for fr in self.burst:
                self.frames.append(fr)
        except BaseException as e:  # noqa: BLE001 - the test looks at it
            self.error = e

    def wait_frames(self, n: int, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while len(self.frames) < n:
            assert self.is_alive(), f"the burst ended after {len(self.frames)} frames ({self.error!r})"
            assert time.monotonic() < deadline, f"only {len(self.frames)} of {n} frames came"
            time.sleep(0.01)


def interrupt_and_join(driver, th: BurstThread) -> None:
    """interrupt() from this thread ends the burst; 5 s is a hang guard, not the 0.5 s promise."""
    driver.interrupt()
    th.join(timeout=5)
    assert not th.is_alive(), "interrupt() did not end the burst"
    assert th.error is None, th.error


QUIET = None  # in a script: the camera stops delivering (and the driver waits for it)


class Scripted(DriverBase):
    """A camera that delivers a script of (camera time in s, usable) in order."""

    name = "scripted"

    def __init__(self, script, period_s: float = 0.1):
        super().__init__()
        self.script, self.period_s = script, period_s
        self.configured: dict = {}
        self.pulled = 0  # buffers taken from the camera
        self.closed = 0  # times the source was closed (a real driver gives buffers back there)
        self.open()

    def configure(self, **values):
        self.configured.update(values)

    def _begin_burst(self) -> float:
        return self.period_s

    def _raw_frames(self, burst):
        try:
            for i, item in enumerate(self.script):
                if item is QUIET:
                    while self._sleep(self.wait_slice_s):  # a driver's wait, in slices
                        pass
                    return
                self.pulled += 1
                yield i, item
        finally:
            self.closed += 1

    def _to_frame(self, raw):
        i, (t_s, usable) = raw
        if not usable:
            self.stats.drop("incomplete")
            return None
        return Frame(pixels=np.full((2, 2), i, np.uint8), seq=-1, t_start_s=t_s, exposure_s=0.01, pixel_format=MONO8)


def regular(n, t0_s=1000.0, period_s=0.1):
    return [(t0_s + k * period_s, True) for k in range(n)]


def test_n_frames_are_numbered_as_delivered_with_times_from_the_first():
    script = regular(6)
    script[2] = (script[2][0], False)  # an incomplete buffer: dropped, not numbered
    cam = Scripted(script)
    got = list(cam.frames(n_frames=4))
    assert [f.seq for f in got] == [0, 1, 2, 3]
    assert [int(f.pixels[0, 0]) for f in got] == [0, 1, 3, 4]  # which buffers they came from
    assert [f.t_start_s for f in got] == pytest.approx([0.0, 0.1, 0.3, 0.4])  # camera clock, from the first
    assert cam.stats.captured == 4 and cam.stats.dropped_reasons == {"incomplete": 1}
    assert cam.pulled == 5 and cam.closed == 1  # no buffer taken beyond the burst; the source closed


def test_total_s_gives_the_count_and_stops_before_a_frame_that_cannot_start_in_time():
    cam = Scripted(regular(10))
    assert len(list(cam.frames(total_s=0.25))) == 2  # round(0.25 / 0.1 s period)
    # A camera slower than its period: 5 frames fit in 0.5 s on paper, 4 start in time.
    cam = Scripted([(500.0 + 0.15 * k, True) for k in range(6)])
    got = list(cam.frames(total_s=0.5))
    assert [f.t_start_s for f in got] == pytest.approx([0.0, 0.15, 0.3, 0.45])
    assert cam.pulled == 4  # the fifth (at 0.6 s) was not waited for


def test_the_burst_is_configured_first_and_needs_a_length():
    cam = Scripted(regular(3))
    list(cam.frames(n_frames=1, exposure_s=0.02, interval_s=0.05))
    assert cam.configured == {"exposure_s": 0.02, "interval_s": 0.05}
    with pytest.raises(CameraError, match="give n_frames or total_s"):
        list(cam.frames())


def test_closing_the_burst_or_an_error_mid_frame_closes_the_drivers_source():
    cam = Scripted(regular(5))
    burst = cam.frames(n_frames=5)
    next(burst)
    burst.close()
    assert cam.closed == 1 and cam.pulled == 1

    def broken(raw):
        raise RuntimeError("decoder bug")

    cam = Scripted(regular(5))
    cam._to_frame = broken
    with pytest.raises(RuntimeError, match="decoder bug") as err:
        list(cam.frames(n_frames=5))
    # Closed on the error's way out, not whenever the garbage collector gets to it: the
    # traceback (alive in err) still holds the burst's frame and with it the source.
    assert cam.closed == 1, err


def test_interrupt_ends_a_waiting_burst_and_the_next_burst_starts_afresh():
    cam = Scripted(regular(2) + [QUIET])
    th = BurstThread(cam.frames(n_frames=5))
    th.wait_frames(2)
    interrupt_and_join(cam, th)
    assert len(th.frames) == 2 and cam.closed == 1
    cam.script = regular(3)
    assert len(list(cam.frames(n_frames=3))) == 3  # the interrupt was for the burst before
    cam.interrupt()  # one that comes between bursts is spent when the next starts
    assert len(list(cam.frames(n_frames=3))) == 3


def test_interrupt_ends_a_burst_whose_camera_never_waits():
    cam = Scripted(regular(10))  # frames as fast as asked for: only the base loop looks at interrupt()
    got = []
    for fr in cam.frames(n_frames=10):
        got.append(fr)
        if len(got) == 3:
            threading.Thread(target=cam.interrupt).start()
            time.sleep(0.05)
    assert len(got) == 3 and cam.pulled == 3


@pytest.mark.parametrize("where", ["stall", "realtime"])
def test_interrupt_ends_the_simulated_camera_while_it_hangs_or_exposes(where):
    small = {"width": 64, "height": 64, "shake_px": 1.0}
    if where == "stall":
        cam = SyntheticCamera(sim=small, faults={"stall_at": 2, "stall_s": 60.0})
        waits_after = 2
    else:  # a 20 s exposure, delivered at the camera's pace
        cam = SyntheticCamera(sim={**small, "exposure_s": 20.0, "interval_s": 30.0}, realtime=True)
        waits_after = 0
    with cam:
        th = BurstThread(cam.frames(n_frames=4))
        th.wait_frames(waits_after)
        interrupt_and_join(cam, th)
    assert len(th.frames) == waits_after


def test_every_driver_offers_interrupt():
    assert "interrupt" in Driver.__dict__
    assert isinstance(SyntheticCamera(), Driver) and isinstance(Scripted([]), Driver)

    class NoInterrupt:  # all of a driver but interrupt()
        name, stats, is_open = "x", None, False
        open = close = settings = configure = frames = __enter__ = __exit__ = lambda *a, **k: None

    assert not isinstance(NoInterrupt(), Driver)
