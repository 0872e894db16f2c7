"""A camera's settings put back after an exposure that set its own: through a real daemon stopped by
SIGTERM mid-exposure, on a GigE camera (arv-fake-gv-camera-0.8 on loopback keeps its registers across
daemon processes, as a real camera does), read back over a fresh Aravis connection."""
import json
import signal
import time

import pytest

from conftest import require_or_skip
from daemon_util import running_daemon, start_exposure
from test_machine_vision_user import endpoints, gv_camera  # noqa: F401 (a fixture: the GigE camera for one test)

pytestmark = pytest.mark.aravis


def _read_camera(ident: str) -> dict[str, float]:
    """Exposure (s), gain (dB) and frame interval (s) as the camera holds them, over a new connection (a
    monitor's while a daemon controls the camera: reading needs no control)."""
    from gi.repository import Aravis

    cam = Aravis.Camera.new(ident)
    try:
        return {"exposure_s": cam.get_exposure_time() / 1e6, "gain_db": cam.get_gain(),
                "interval_s": 1.0 / cam.get_frame_rate()}
    finally:
        if cam.get_device().is_controller():  # with no daemon holding it, this connection took control:
            cam.get_device().leave_control()  # let go, or a camera started next on this address is held
        del cam


@pytest.mark.slow
def test_sigterm_mid_exposure_puts_the_cameras_own_settings_back(tmp_path, capsys, gv_camera):
    from sssi_capture.cli import main as cli_main

    own = {"exposure_s": 0.002, "gain_db": 1.0, "interval_s": 0.04}  # none of them the fake camera's defaults
    assert _read_camera(gv_camera.ident) != pytest.approx(own)
    with running_daemon(tmp_path, camera=f"aravis:{gv_camera.ident}") as (proc, ready, c):
        assert cli_main(["config", "set", "width=320", "height=240", *(f"{k}={v}" for k, v in own.items()),
                         *endpoints(ready)]) == 0, capsys.readouterr().err
        mid = start_exposure(c, n_frames=2000, exposure_s=0.004, interval_s=0.03, name="term", blur_fill="off")
        seen, deadline = 0, time.monotonic() + 20
        while seen < 5 and time.monotonic() < deadline:
            seen += sum(ev["type"] == "frame_captured" for ev, _ in c.events(timeout_s=0.3) if ev.get("id") == mid)
        assert seen >= 5, "no frames flowed"
        during = _read_camera(gv_camera.ident)  # the exposure's own, while it runs
        assert (during["exposure_s"], during["interval_s"]) == pytest.approx((0.004, 0.03), rel=1e-3)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=40) == 0, "".join(proc.log)[-3000:]
    log = "".join(proc.log)
    assert (tmp_path / "out" / "term.json").is_file(), log[-3000:]
    side = json.loads((tmp_path / "out" / "term.json").read_text())  # the partial result was written
    assert side["partial"] and side["frames"][0]["exposure_s"] == pytest.approx(0.004)
    assert _read_camera(gv_camera.ident) == pytest.approx(own, rel=1e-3), log[-3000:]
    assert "could not put" not in log, log[-3000:]


# --------------------------------------------------------------------------- on Aravis's in-process Fake camera
@pytest.fixture
def fake_cam():
    try:
        from sssi_capture.drivers.aravis import AravisCamera
    except ImportError as e:
        require_or_skip(str(e))
    cam = AravisCamera("Fake_1")
    with cam:
        cam.configure(exposure_s=0.01, interval_s=0.04)  # the camera's own
        yield cam


class _Camera:
    """The driver's Aravis.Camera, some of its calls made to fail as a camera's can."""

    def __init__(self, real, **calls):
        self.real, self.calls = real, calls

    def __getattr__(self, name):
        return self.calls[name] if name in self.calls else getattr(self.real, name)


def _own(cam) -> tuple[float, float]:
    st = cam.settings()
    return st["exposure_s"].value, st["interval_s"].value


def test_a_bursts_settings_the_camera_refuses_halfway_are_put_back_too(fake_cam):
    # The camera took the burst's exposure, then refused its frame rate (the GenICam node's own refusal,
    # past our range check): the burst failed, and the camera was left at the burst's exposure, which
    # every later exposure then took for the camera's own and put back after itself.
    from gi.repository import GLib

    from sssi_capture.drivers.base import UnsupportedSetting

    def refuse(_fps):
        raise GLib.Error("AcquisitionFrameRate is not writable now")

    real = fake_cam.cam
    fake_cam.cam = _Camera(real, set_frame_rate=refuse)
    with pytest.raises(UnsupportedSetting, match="camera refused"):
        list(fake_cam.frames(n_frames=2, exposure_s=0.02, interval_s=0.03))
    fake_cam.cam = real
    assert _own(fake_cam) == pytest.approx((0.01, 0.04), rel=1e-3)
    assert len(list(fake_cam.frames(n_frames=2, exposure_s=0.005))) == 2
    assert _own(fake_cam) == pytest.approx((0.01, 0.04), rel=1e-3)


def _lost_after(cam, n: int):
    """The burst's camera stops answering after ``n`` frames, as the driver's stall watchdog ends it,
    and answers again afterwards (never closed: a library user's driver, not the daemon's)."""
    from sssi_capture.drivers.base import CameraDisconnected

    real = type(cam)._raw_frames

    def raw_frames(burst):
        gen = real(cam, burst)
        try:
            for k, buf in enumerate(gen):
                if k == n:
                    raise CameraDisconnected("no frame for 5.0 s; cable or network down?")
                yield buf
        finally:
            gen.close()
    cam._raw_frames = raw_frames


def test_a_put_back_the_camera_missed_is_made_before_the_next_burst_reads_the_cameras_own(fake_cam):
    # A burst at its own exposure lost its camera, so the camera's own could not be put back (deferred to
    # the next open); the camera answered again without being re-opened, and the next burst, at its own
    # exposure too, took the first burst's 20 ms for the camera's own and put that back: 20 ms for good.
    from sssi_capture.drivers.base import CameraDisconnected

    _lost_after(fake_cam, 2)
    with pytest.raises(CameraDisconnected):
        list(fake_cam.frames(n_frames=10, exposure_s=0.02))
    del fake_cam._raw_frames  # it answers again
    assert len(list(fake_cam.frames(n_frames=2, exposure_s=0.005))) == 2
    assert _own(fake_cam) == pytest.approx((0.01, 0.04), rel=1e-3)


def test_a_setting_set_after_a_missed_put_back_is_not_overwritten_by_it(fake_cam):
    # The user sets the exposure after a put-back was missed: theirs is the camera's own from then on,
    # at the next burst and at the next open.
    from sssi_capture.drivers.base import CameraDisconnected

    _lost_after(fake_cam, 2)
    with pytest.raises(CameraDisconnected):
        list(fake_cam.frames(n_frames=10, exposure_s=0.02))
    del fake_cam._raw_frames
    fake_cam.configure(exposure_s=0.003)
    assert len(list(fake_cam.frames(n_frames=2))) == 2
    assert _own(fake_cam) == pytest.approx((0.003, 0.04), rel=1e-3)
    fake_cam.close()
    fake_cam.open()
    assert _own(fake_cam) == pytest.approx((0.003, 0.04), rel=1e-3)


def test_a_genicam_feature_set_after_a_missed_put_back_is_not_overwritten_by_it(fake_cam):
    # As the test above, the exposure set by its GenICam name (`sssi config set ExposureTime=3000`): the
    # pending put-back of exposure_s was kept, and the next burst set the camera back to 10 ms over it.
    from sssi_capture.drivers.base import CameraDisconnected

    _lost_after(fake_cam, 2)
    with pytest.raises(CameraDisconnected):
        list(fake_cam.frames(n_frames=10, exposure_s=0.02))
    del fake_cam._raw_frames
    assert fake_cam.not_put_back() == {"exposure_s": pytest.approx(0.01)}
    fake_cam.configure_native({"ExposureTime": "3000", "AcquisitionFrameRate": "20"})
    assert fake_cam.not_put_back() == {}  # the user's own now: nothing left to say
    assert len(list(fake_cam.frames(n_frames=2))) == 2
    assert _own(fake_cam) == pytest.approx((0.003, 0.05), rel=1e-3)
    fake_cam.close()
    fake_cam.open()
    assert _own(fake_cam) == pytest.approx((0.003, 0.05), rel=1e-3)


def test_a_put_back_that_fails_does_not_hide_the_bursts_own_error(fake_cam, caplog):
    # The burst failed (no stream), and the camera stopped answering reads: the put-back's read raised
    # GLib.Error out of the burst's cleanup, in place of the burst's own "could not create a stream",
    # and nothing said that the camera's exposure was left at the burst's.
    from gi.repository import GLib

    from sssi_capture.drivers.base import CameraError

    failing = {"now": False}

    def no_stream(*_a):
        failing["now"] = True
        return None

    def region():
        if failing["now"]:
            raise GLib.Error("[ArvGevDevice] read_memory timeout")
        return real.get_region()

    real = fake_cam.cam
    fake_cam.cam = _Camera(real, create_stream=no_stream, get_region=region)
    with pytest.raises(CameraError, match="could not create a stream"):
        list(fake_cam.frames(n_frames=2, exposure_s=0.02))
    assert "could not put the aravis camera's exposure_s=0.01 back" in caplog.text, caplog.text
