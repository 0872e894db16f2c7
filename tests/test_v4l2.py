"""The V4L2 driver against a fake device at the ioctl boundary (see fake_v4l2.py: no /dev/video here)."""
import numpy as np
import pytest

from conftest import require_or_skip  # noqa: E402
from sssi_capture.install import extra_install  # noqa: E402

try:
    import linuxpy  # noqa: F401
except ImportError:
    require_or_skip(f"linuxpy not installed: {extra_install('test')}")

from fake_v4l2 import FakeV4L2Device  # noqa: E402
from test_drivers import BurstThread, interrupt_and_join  # noqa: E402

from sssi_capture.drivers.base import CameraDisconnected, UnsupportedSetting  # noqa: E402
from sssi_capture.drivers.v4l2 import V4L2Camera  # noqa: E402


@pytest.fixture
def node(tmp_path):
    return tmp_path / "video0"


@pytest.mark.parametrize("fmt,shape,dtype", [("GREY", (48, 64), np.uint8), ("Y16", (48, 64), np.uint16),
                                             ("YUYV", (48, 64, 3), np.uint8), ("BGR3", (48, 64, 3), np.uint8),
                                             ("RGGB", (48, 64), np.uint8)])
def test_streams_each_format_with_mmap(node, fmt, shape, dtype):
    with FakeV4L2Device(node) as dev:
        cam = V4L2Camera(str(node), pixel_format=fmt, width=64, height=48, n_buffers=4)
        with cam:
            frames = list(cam.frames(n_frames=10))
        assert [f.seq for f in frames] == list(range(10))
        f = frames[3]
        assert f.pixels.shape == shape and f.pixels.dtype == dtype
        want = FakeV4L2Device._pattern(3, fmt.ljust(4), 64, 48)
        if fmt == "GREY":
            assert f.pixels.tobytes() == want  # frame 3's bytes, from buffer (3 % 4) through mmap
        if fmt == "Y16":
            assert f.pixels.tobytes() == want
        assert f.t_start_s == pytest.approx(3 / 60, abs=1e-5)
        for req in ("REQBUFS", "QUERYBUF", "QBUF", "DQBUF", "STREAMON", "STREAMOFF"):
            assert req in dev.log
        assert cam.stats.dropped == 0


def test_mjpeg_is_decoded(node):
    import cv2

    def render(k, fmt, w, h):
        ok, buf = cv2.imencode(".jpg", np.full((h, w, 3), 40 + k, np.uint8))
        return buf.tobytes()

    with FakeV4L2Device(node, render=render, formats=("MJPG",)):
        with V4L2Camera(str(node), pixel_format="MJPG", width=64, height=48) as cam:
            fr = list(cam.frames(n_frames=3))
    assert fr[2].pixels.shape == (48, 64, 3) and abs(int(fr[2].pixels.mean()) - 42) <= 1
    assert fr[2].encoding.value == "srgb"


def test_sequence_gaps_count_as_dropped(node):
    with FakeV4L2Device(node, skip_sequences={3, 4, 9}):
        with V4L2Camera(str(node), width=64, height=48) as cam:
            frames = list(cam.frames(n_frames=10))
    assert len(frames) == 10
    assert cam.stats.dropped == 3 and cam.stats.dropped_reasons == {"sequence_gap": 3}
    assert [f.metadata["sequence"] for f in frames][:4] == [0, 1, 2, 5]


def test_a_signal_during_dqbuf_is_not_a_failed_burst(node):
    # fcntl.ioctl is not retried on EINTR (unlike select): a signal arriving in the DQBUF call (a
    # SIGCHLD, the daemon's own SIGTERM handler) failed the whole burst with InterruptedError.
    import errno

    with FakeV4L2Device(node, dqbuf_errors={2: errno.EINTR, 5: errno.EINTR}) as dev:
        with V4L2Camera(str(node), width=64, height=48, n_buffers=4) as cam:
            frames = list(cam.frames(n_frames=6))
    assert [f.metadata["sequence"] for f in frames] == list(range(6))  # nothing lost: the frame waited
    assert cam.stats.dropped == 0 and dev.dequeued == 6


def test_a_size_or_rate_the_device_lacks_is_refused_naming_what_it_gave(node):
    # V4L2 drivers pick the nearest size and rate they have: width=1000 height=700 gave 1280x720, and
    # interval_s=1/120 gave 30 fps, without a word (the burst then ran at the device's choice).
    with FakeV4L2Device(node, sizes=[(640, 480), (1280, 720)], rates=[30, 15]):
        with V4L2Camera(str(node), width=640, height=480) as cam:
            cam.configure(interval_s=1 / 30)
            with pytest.raises(UnsupportedSetting, match=r"1000x700.*gave 1280x720"):
                cam.configure(width=1000, height=700)
            st = cam.settings()
            assert (st["width"].value, st["height"].value) == (640, 480)  # nothing changed
            with pytest.raises(UnsupportedSetting, match=r"120 fps.*gave 30 fps"):
                cam.configure(interval_s=1 / 120)
            assert cam.settings()["interval_s"].value == pytest.approx(1 / 30)
            cam.configure(width=1280, height=720, interval_s=1 / 15)  # what it has is taken
            st = cam.settings()
            assert (st["width"].value, st["height"].value) == (1280, 720)
            assert st["interval_s"].value == pytest.approx(1 / 15)


def test_exposure_and_gain_through_controls(node):
    from linuxpy.video import raw

    with FakeV4L2Device(node) as dev:
        with V4L2Camera(str(node), width=64, height=48) as cam:
            st = cam.settings()
            assert st["exposure_s"].max == pytest.approx(1.0)
            cam.configure(exposure_s=0.02, gain=40, interval_s=1 / 40)  # 20 ms fits in 25: longer is refused
            assert dev.controls[raw.ControlID.EXPOSURE_ABSOLUTE][2] == 200  # 100 us units
            assert dev.controls[raw.ControlID.EXPOSURE_AUTO][2] == 1  # manual
            st = cam.settings()
            assert st["exposure_s"].value == pytest.approx(0.02) and st["gain"].value == 40
            assert st["interval_s"].value == pytest.approx(1 / 40)
            with pytest.raises(UnsupportedSetting):
                cam.configure(exposure_s=5.0)
            with pytest.raises(UnsupportedSetting, match="not offered"):
                cam.configure(pixel_format="RGB3")
            # V4L2 gain has no unit: offered as gain, and gain_db is refused naming it.
            assert "gain_db" not in st
            with pytest.raises(UnsupportedSetting, match=r"no gain_db; set gain instead .*0\.\.255"):
                cam.configure(gain_db=6.0)


def test_device_gone_mid_stream_keeps_frames_and_raises(node):
    with FakeV4L2Device(node, vanish_after=4):
        cam = V4L2Camera(str(node), width=64, height=48)
        got = []
        with cam, pytest.raises(CameraDisconnected):
            for f in cam.frames(n_frames=10):
                got.append(f)
    assert len(got) == 4


def test_burst_through_the_pipeline(node, tmp_path):
    from sssi_capture.capture import ExposureRequest, run_exposure
    from sssi_capture.sim.scene import Scene, SimConfig

    sc = Scene(SimConfig(width=160, height=120, n_frames=8, bit_depth=8, encoding="linear", seed=4))
    frames = [sc.frame(k).pixels for k in range(8)]
    with FakeV4L2Device(node, render=lambda k, f, w, h: frames[k % 8].tobytes()):
        with V4L2Camera(str(node), width=160, height=120) as cam:
            out = run_exposure(cam, ExposureRequest(n_frames=8, name="uvc", blur_fill="off"), tmp_path)
    assert out.summary["frames_accepted"] == 8
    import tifffile

    with tifffile.TiffFile(out.paths["tiff"]) as t:  # the device's own name (VIDIOC_QUERYCAP's card)
        assert t.pages[0].tags["Model"].value == "sssi fake V4L2 camera"


def test_missing_node_names_the_fix(tmp_path):
    from sssi_capture.drivers.base import CameraError

    with pytest.raises(CameraError, match="plugged in"):
        V4L2Camera(str(tmp_path / "video9")).open()


def test_interrupt_ends_a_burst_waiting_for_a_frame(node):
    with FakeV4L2Device(node, stall_after=3):
        with V4L2Camera(str(node), width=64, height=48, timeout_s=60) as cam:
            th = BurstThread(cam.frames(n_frames=10))
            th.wait_frames(3)  # then the camera delivers no more, and the driver waits in select
            interrupt_and_join(cam, th)
    assert len(th.frames) == 3


def test_a_buffer_goes_back_when_the_burst_is_closed_early(node):
    with FakeV4L2Device(node) as dev:
        with V4L2Camera(str(node), width=64, height=48, n_buffers=4) as cam:
            burst = cam.frames(n_frames=10)
            next(burst), next(burst)
            burst.close()  # as the capture thread does on abort
    assert dev.dequeued == 2 and dev.requeued == 2


def test_a_buffer_goes_back_when_decoding_fails_mid_frame(node, monkeypatch):
    with FakeV4L2Device(node) as dev:
        with V4L2Camera(str(node), width=64, height=48, n_buffers=4) as cam:
            real, calls = cam._decode, []

            def decode(data, nbytes):
                calls.append(nbytes)
                if len(calls) == 3:
                    raise RuntimeError("decoder bug")
                return real(data, nbytes)

            monkeypatch.setattr(cam, "_decode", decode)
            with pytest.raises(RuntimeError, match="decoder bug") as err:
                list(cam.frames(n_frames=10))
            assert dev.dequeued == 3 and dev.requeued == 3, err  # before STREAMOFF, while err holds the burst


def test_a_slow_frame_rate_is_not_a_vanished_device(node):
    # A frame a second with timeout_s = 0.5 (as 0.5 fps, or a 3 s exposure, with the default 2 s):
    # "no frame from ... for 0.5 s".
    with FakeV4L2Device(node, period_s=1.0, paced=True):
        with V4L2Camera(str(node), width=64, height=48, timeout_s=0.5) as cam:
            frames = list(cam.frames(n_frames=2))
    assert [f.seq for f in frames] == [0, 1]


def test_a_device_another_program_streams_from_names_that(node):
    # Another program (a video call, OBS) streaming from the device: open() raised the bare
    # OSError "[Errno 16] streaming" from VIDIOC_S_FMT.
    from sssi_capture.drivers.base import CameraError

    with FakeV4L2Device(node) as dev:
        dev.streaming = True  # someone else's stream
        with pytest.raises(CameraError, match=r"busy: another program .*fuser"):
            V4L2Camera(str(node)).open()


def test_a_control_the_driver_refuses_is_an_unsupported_setting(node):
    # The driver refusing a control (EACCES: inactive while in an auto mode; ERANGE: off its step)
    # came out as a bare PermissionError, which the daemon answered as an internal error.
    import errno
    import os

    class Refusing(FakeV4L2Device):
        def _do_S_CTRL(self, c):
            raise OSError(errno.EACCES, os.strerror(errno.EACCES))

    with Refusing(node):
        with V4L2Camera(str(node), width=64, height=48) as cam:
            with pytest.raises(UnsupportedSetting, match=r"refused gain=10: Permission denied"):
                cam.configure(gain=10)
            with pytest.raises(UnsupportedSetting, match=r"refused exposure_s=0.015"):
                cam.configure(exposure_s=0.015)  # within the 60 fps frame period


def test_a_bursts_own_exposure_leaves_the_cameras_auto_exposure_as_it_was(node):
    # A webcam in auto exposure (aperture priority), a burst asked at 15 ms: the camera was left in
    # manual exposure at 15 ms for good (its auto mode off for every other program too).
    from linuxpy.video import raw

    with FakeV4L2Device(node) as dev:
        auto, absolute = raw.ControlID.EXPOSURE_AUTO, raw.ControlID.EXPOSURE_ABSOLUTE
        assert dev.controls[auto][2] == 3 and dev.controls[absolute][2] == 100  # aperture priority, 10 ms
        with V4L2Camera(str(node), width=64, height=48) as cam:
            frames = list(cam.frames(n_frames=3, exposure_s=0.015))  # within the 60 fps frame period
            assert frames[0].exposure_s == pytest.approx(0.015)
            assert dev.controls[auto][2] == 3 and dev.controls[absolute][2] == 100


def test_a_device_gone_mid_burst_gets_its_auto_exposure_back_when_opened_again(node):
    # Unplugged mid-burst at the burst's own 15 ms (within the fake's 60 fps): its auto exposure was never put back, there or at
    # the next open (only the GenICam driver kept a missed put-back for the camera's return).
    from linuxpy.video import raw

    with FakeV4L2Device(node, vanish_after=3) as dev:
        auto, absolute = raw.ControlID.EXPOSURE_AUTO, raw.ControlID.EXPOSURE_ABSOLUTE
        cam = V4L2Camera(str(node), width=64, height=48)
        with cam, pytest.raises(CameraDisconnected):
            list(cam.frames(n_frames=10, exposure_s=0.015))
        assert dev.controls[auto][2] == 1 and dev.controls[absolute][2] == 150  # gone: nothing could be set
        dev.vanish_after = None  # plugged back in
        with cam:
            assert dev.controls[auto][2] == 3 and dev.controls[absolute][2] == 100


def test_a_device_another_program_starts_streaming_from_after_open_names_that(node):
    # Two daemons on one /dev/videoN: the second opens it while the first is idle, and its burst met
    # VIDIOC_REQBUFS: EBUSY as a bare OSError ("driver_frames failed: OSError ...").
    from sssi_capture.drivers.base import CameraError

    with FakeV4L2Device(node) as dev:
        with V4L2Camera(str(node), width=64, height=48) as cam:
            dev.streaming = True  # the other program's stream, started since
            with pytest.raises(CameraError, match=r"busy: another program .*fuser"):
                list(cam.frames(n_frames=2))


def test_an_exposure_the_driver_refuses_leaves_auto_exposure_as_it_was(node):
    # An exposure within the control's range but off its step (the driver's ERANGE): the request was
    # refused, but the camera had already been switched from auto to manual exposure and stayed so,
    # for `config set` and for a burst's own exposure alike (refused before the burst's put-back).
    import errno

    from linuxpy.video import raw

    auto = raw.ControlID.EXPOSURE_AUTO

    class OffStep(FakeV4L2Device):
        def _do_S_CTRL(self, c):
            if c.id == raw.ControlID.EXPOSURE_ABSOLUTE and c.value % 50:
                raise OSError(errno.ERANGE, "off the control's step")
            super()._do_S_CTRL(c)

    with OffStep(node) as dev:
        assert dev.controls[auto][2] == 3  # aperture priority
        with V4L2Camera(str(node), width=64, height=48) as cam:
            with pytest.raises(UnsupportedSetting, match=r"refused exposure_s=0.0123"):
                cam.configure(exposure_s=0.0123)
            assert dev.controls[auto][2] == 3
            with pytest.raises(UnsupportedSetting, match=r"refused exposure_s=0.0123"):
                list(cam.frames(n_frames=2, exposure_s=0.0123))
            assert dev.controls[auto][2] == 3
            cam.configure(exposure_s=0.015)  # on the step (and within the 60 fps frame period): taken, in manual
            assert dev.controls[auto][2] == 1 and dev.controls[raw.ControlID.EXPOSURE_ABSOLUTE][2] == 150


def test_an_exposure_longer_than_the_frame_period_is_refused_with_the_numbers(node):
    # exposure_s=0.05 at 60 fps was taken, the frames still came 1/60 s apart and each said 0.05 s: the
    # sidecar counted 3x the light each frame could have had, and the blur fill was told of no gaps.
    with FakeV4L2Device(node):
        with V4L2Camera(str(node), width=64, height=48) as cam:
            cam.configure(interval_s=1 / 50, exposure_s=0.01)
            with pytest.raises(UnsupportedSetting, match=r"lower the exposure to ≤ 0\.02 s or the frame rate to ≤ 20 fps"):
                cam.configure(exposure_s=0.05)
            st = cam.settings()
            assert st["exposure_s"].value == pytest.approx(0.01) and st["interval_s"].value == pytest.approx(0.02)
            with pytest.raises(UnsupportedSetting, match=r"≤ 0\.02 s"):
                list(cam.frames(n_frames=2, exposure_s=0.05))  # a burst's own: refused, nothing changed
            assert cam.settings()["exposure_s"].value == pytest.approx(0.01)
            cam.configure(exposure_s=0.05, interval_s=0.1)  # both at once, fitting
            assert len(list(cam.frames(n_frames=2))) == 2


def test_a_put_back_the_device_refuses_in_part_puts_the_others_back_and_names_the_one_it_did_not(node):
    # The device stopped taking exposures mid-burst (a mode the UVC driver locks it in): putting the
    # camera's own back was all or nothing, so its frame rate and auto exposure stayed the burst's too,
    # and nothing said which settings were left (gphoto and Aravis name them: not_put_back).
    import errno

    from linuxpy.video import raw

    auto, absolute = raw.ControlID.EXPOSURE_AUTO, raw.ControlID.EXPOSURE_ABSOLUTE

    class LocksExposure(FakeV4L2Device):
        def _do_STREAMON(self, _):
            super()._do_STREAMON(_)
            self.locked = True

        def _do_S_CTRL(self, c):
            if c.id == absolute and getattr(self, "locked", False):
                raise OSError(errno.EACCES, "Permission denied")
            super()._do_S_CTRL(c)

    with LocksExposure(node) as dev:
        with V4L2Camera(str(node), width=64, height=48) as cam:
            assert len(list(cam.frames(n_frames=3, exposure_s=0.015, interval_s=1 / 30))) == 3
            assert dev.period_s == pytest.approx(1 / 60)  # its own rate, put back
            assert dev.controls[auto][2] == 3  # its own auto exposure (aperture priority), put back
            assert dev.controls[absolute][2] == 150  # the one it would not take
            assert cam.not_put_back() == {"exposure_s": pytest.approx(0.01)}


def test_a_device_whose_every_frame_is_unusable_ends_the_burst_saying_why(node):
    # Every MJPG frame undecodable (a webcam's broken encoder, a format it does not really send): each was
    # counted as dropped, and the burst went on forever (any buffer counted as a frame for the no-frame
    # limit), saying nothing.
    from sssi_capture.drivers.base import CameraError

    with FakeV4L2Device(node, formats=("MJPG",), render=lambda k, fmt, w, h: b"\xff\xd8 not a JPEG"):
        cam = V4L2Camera(str(node), pixel_format="MJPG", width=64, height=48, timeout_s=1.0)
        with cam:
            th = BurstThread(cam.frames(n_frames=2))
            th.join(timeout=30)  # a hang guard
            if th.is_alive():
                interrupt_and_join(cam, th)
                pytest.fail("the burst went on without a usable frame, and said nothing")
            assert cam.stats.dropped_reasons.get("undecodable", 0) > 0
    assert isinstance(th.error, CameraError) and not isinstance(th.error, CameraDisconnected), th.error
    msg = str(th.error)
    assert "undecodable" in msg and "MJPG" in msg and "pixel_format" in msg, msg
