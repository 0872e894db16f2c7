"""The gphoto2 driver against libgphoto2's real PTP stack, on its virtual camera (no mock)."""
import json

import numpy as np
import pytest

from conftest import require_or_skip  # noqa: E402
from sssi_capture.install import extra_install  # noqa: E402

try:
    import gphoto2 as gp
except ImportError:
    require_or_skip(f"python-gphoto2 is not installed: {extra_install('test')}")

from sssi_capture.capture import ExposureRequest, run_exposure  # noqa: E402
from sssi_capture.sim.scene import Scene, SimConfig  # noqa: E402

import vcam  # noqa: E402
from test_drivers import BurstThread, interrupt_and_join  # noqa: E402
from dng import dng_bytes, mosaic_rggb  # noqa: E402

pytestmark = pytest.mark.gphoto


@pytest.fixture(scope="module")
def vcam_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("vcamera")
    (d / vcam.SLOT).write_bytes(b"\0" * 1024)
    vcam.enable(d)
    return d


@pytest.fixture(scope="module")
def scene():
    cfg = SimConfig(width=480, height=320, color=True, n_frames=40, shake_px=5, seed=31, photons_full=3000)
    sc = Scene(cfg)
    return sc, [sc.frame(k) for k in range(cfg.n_frames)]


def open_cam(vcam_dir, payloads, slot=None, **kw):
    from sssi_capture.drivers.gphoto import GPhotoCamera

    feeder = vcam.VirtualCamFeeder(vcam_dir, payloads, slot)  # before init: the slot size is fixed there
    cam = GPhotoCamera(before_download=feeder.before_download, **kw)
    cam.open()
    return cam, feeder


def test_finds_the_virtual_camera(vcam_dir):
    from sssi_capture.drivers.gphoto import list_cameras

    cams = list_cameras()
    assert cams and "usb:" in cams[0]["port"]


def test_jpeg_burst_is_decoded_linear_and_stacked_in_order(vcam_dir, scene, tmp_path):
    sc, frames = scene
    payloads = [vcam.jpeg_bytes(f.pixels) for f in frames[:10]]
    cam, feeder = open_cam(vcam_dir, payloads)
    try:
        out = run_exposure(cam, ExposureRequest(n_frames=10, name="dslr", blur_fill="off"), tmp_path)
    finally:
        cam.close()
    assert feeder.served == list(range(10))
    s = out.summary
    assert s["frames_accepted"] == 10 and not out.partial
    side = json.loads(open(out.paths["sidecar"]).read())
    # Each frame's estimated shift matches the simulated shake: the right file arrived for each capture.
    from sssi_capture.align import corner_rms_error

    errs = [corner_rms_error(np.array(f["matrix"]), sc.true_transform(f["seq"]), (320, 480)) for f in side["frames"]]
    assert max(errs) < 0.5, errs


def test_exif_gives_the_frame_times_and_exposure(vcam_dir, scene):
    # The camera's own clock, to the sub-second, beats the host's trigger time; seconds-only
    # EXIF (the last frame) is too coarse for a burst and falls back to the host clock.
    sc, frames = scene
    stamps = [("2026:12:12 10:00:00", "900"), ("2026:12:12 10:00:01", "150"), ("2026:12:12 10:00:01", "400"),
              ("2026:12:12 10:00:01", None)]
    payloads = [vcam.with_exif(vcam.jpeg_bytes(f.pixels), 1 / 250, w, ss) for f, (w, ss) in zip(frames, stamps)]
    cam, _ = open_cam(vcam_dir, payloads)
    try:
        got = list(cam.frames(n_frames=4))
    finally:
        cam.close()
    assert [f.metadata["time_source"] for f in got] == ["exif", "exif", "exif", "host"]
    assert got[1].t_start_s - got[0].t_start_s == pytest.approx(0.25, abs=1e-6)
    assert got[2].t_start_s - got[0].t_start_s == pytest.approx(0.5, abs=1e-6)
    assert all(f.exposure_s == pytest.approx(1 / 250) for f in got)
    assert got[0].metadata["exposure_source"] == "exif"


class _Widget:
    """An emulated gphoto2 widget, for settings the virtual camera lacks: its name, value, read-only flag."""

    NAME = ""
    READONLY = 0

    def __init__(self, value):
        self.value = value

    def get_name(self):
        return self.NAME

    def get_value(self):
        return self.value

    def get_readonly(self):
        return self.READONLY


class _BurstWidget(_Widget):
    """A ``burstnumber`` range widget, 1..max (the virtual camera has no continuous drive)."""

    NAME = "burstnumber"

    def __init__(self, hi):
        super().__init__(1.0)
        self.hi = hi

    def set_value(self, v):
        assert 1 <= v <= self.hi, v
        self.value = float(v)

    def get_range(self):
        return 1.0, float(self.hi), 1.0


class _DriveWidget(_Widget):
    NAME = "capturemode"
    READONLY = 1  # left alone by the driver and by settings_restored()


class ContinuousDrive:
    """libgphoto2's virtual camera given a continuous drive: one trigger takes ``burstnumber``
    frames, each a real PTP capture. Only the settings themselves are emulated; every capture,
    event and download goes through the real PTP stack. ``honours=False`` is a camera that
    offers burstnumber but takes one frame per trigger anyway."""

    def __init__(self, real, widget, log, drive="Burst", honours=True):
        self.real, self.widget, self.log = real, widget, log
        self.drive, self.honours = _DriveWidget(drive), honours

    def __getattr__(self, name):
        return getattr(self.real, name)

    def get_config(self):
        cfg, widgets = self.real.get_config(), {"burstnumber": self.widget, "capturemode": self.drive}

        class Cfg:
            def get_child_by_name(self, n):
                return widgets[n] if n in widgets else cfg.get_child_by_name(n)
        return Cfg()

    def set_single_config(self, name, w):
        if name == "burstnumber":
            self.log.append(("burstnumber", int(w.get_value())))
            return
        return self.real.set_single_config(name, w)

    def trigger_capture(self):
        self.log.append(("trigger", int(self.widget.value)))
        for _ in range(int(self.widget.value) if self.honours else 1):
            self.real.trigger_capture()


@pytest.mark.parametrize("interval_s", [None, 0.01])
def test_continuous_drive_takes_several_frames_per_trigger(vcam_dir, scene, tmp_path, interval_s):
    sc, frames = scene
    payloads = [vcam.jpeg_bytes(f.pixels) for f in frames[:30]]
    feeder = vcam.VirtualCamFeeder(vcam_dir, payloads)
    widget, log = _BurstWidget(9), []

    cam = wrapped_cam(lambda real: ContinuousDrive(real, widget, log), before_download=feeder.before_download)
    try:
        got = list(cam.frames(n_frames=30, interval_s=interval_s))
    finally:
        cam.close()
    assert [f.seq for f in got] == list(range(30)) and feeder.served == list(range(30))
    triggers = [c for what, c in log if what == "trigger"]
    if interval_s is None:
        # 9 + 9 + 7 fill the virtual camera's 25-object session, then a fresh session takes 5.
        assert triggers == [9, 9, 7, 5]
        assert log[-1] == ("burstnumber", 1)  # the camera's setting is put back afterwards
        assert all(b.t_start_s > a.t_start_s for a, b in zip(got, got[1:]))
    else:  # a paced burst is one trigger per frame; burstnumber is left alone
        assert triggers == [1] * 30 and not [x for x in log if x[0] == "burstnumber"]
    side_ok = [f for f in got if "corrupt" not in f.metadata]
    assert len(side_ok) == 30


@pytest.mark.parametrize("drive, honours", [("Single Shot", True), ("Burst", False)])
def test_no_continuous_drive_means_one_trigger_per_frame(vcam_dir, scene, drive, honours):
    # burstnumber alone is not a burst: in single-frame drive it is not used, and a camera that
    # takes fewer frames than asked is driven one trigger per frame from then on.
    sc, frames = scene
    feeder = vcam.VirtualCamFeeder(vcam_dir, [vcam.jpeg_bytes(f.pixels) for f in frames[:6]])
    widget, log = _BurstWidget(9), []

    cam = wrapped_cam(lambda real: ContinuousDrive(real, widget, log, drive=drive, honours=honours),
                      before_download=feeder.before_download)
    try:
        got = list(cam.frames(n_frames=6))
    finally:
        cam.close()
    assert [f.seq for f in got] == list(range(6)) and feeder.served == list(range(6))
    triggers = [c for what, c in log if what == "trigger"]
    assert triggers == ([1] * 6 if drive == "Single Shot" else [6, 1, 1, 1, 1, 1])


def test_continuous_burst_cut_by_total_s_still_takes_what_was_exposed(vcam_dir, scene):
    # total_s runs out mid-trigger (slow downloads): no new trigger, but the frames the camera
    # already took are fetched, not left on it to answer the next burst's first wait.
    import time

    sc, frames = scene
    feeder = vcam.VirtualCamFeeder(vcam_dir, [vcam.jpeg_bytes(f.pixels) for f in frames[:8]])
    widget, log = _BurstWidget(9), []

    def slow(k):
        feeder.before_download(k)
        time.sleep(0.35)

    cam = wrapped_cam(lambda real: ContinuousDrive(real, widget, log), before_download=slow)
    try:
        got = list(cam.frames(total_s=1.0))  # 1.0 s at the 0.2 s default period: one trigger of 5
        again = list(cam.frames(n_frames=2))
    finally:
        cam.close()
    assert [c for what, c in log if what == "trigger"] == [5, 2]
    assert len(got) == 5 and len(again) == 2


class EventLog:
    """libgphoto2's virtual camera, noting the triggers and the files its events report, in order.
    ``shutter=False`` is a camera whose trigger brings no picture."""

    def __init__(self, real, log, shutter=True):
        self.real, self.log, self.shutter = real, log, shutter

    def __getattr__(self, name):
        return getattr(self.real, name)

    def trigger_capture(self):
        self.log.append(("trigger", None))
        if self.shutter:
            self.real.trigger_capture()

    def wait_for_event(self, timeout_ms):
        kind, data = self.real.wait_for_event(timeout_ms)
        if kind == gp.GP_EVENT_FILE_ADDED:
            self.log.append(("file", data.name))
        return kind, data


def wrapped_cam(wrap, **kw):
    """The driver on libgphoto2's virtual camera seen through ``wrap(real_camera)`` (a class that
    emulates a setting the virtual camera lacks, or logs its events), opened."""
    from sssi_capture.drivers.gphoto import GPhotoCamera

    class Cam(GPhotoCamera):
        def _connect(self):
            return wrap(super()._connect())

    cam = Cam(**kw)
    cam.open()
    return cam


def logged_cam(log, shutter=True, **kw):
    return wrapped_cam(lambda real: EventLog(real, log, shutter), **kw)


class _Choice(_Widget):
    """A radio widget with ``CHOICES``; set_value refuses anything else, as libgphoto2 does."""

    CHOICES: list = []

    def __init__(self, value, choices=None):
        super().__init__(value)
        self.CHOICES = list(choices or self.CHOICES)

    def set_value(self, v):
        assert v in self.CHOICES, v
        self.value = v

    def count_choices(self):
        return len(self.CHOICES)

    def get_choice(self, i):
        return self.CHOICES[i]


class _FormatWidget(_Choice):
    """An ``imageformat`` radio widget (the virtual camera has none), as a Nikon offers it."""

    NAME = "imageformat"
    CHOICES = ["RAW", "RAW + JPEG Fine", "JPEG Fine"]


class Emulated:
    """libgphoto2's virtual camera with the widgets in ``widgets`` (by name) added; their sets logged."""

    def __init__(self, real, widgets, log):
        self.real, self.widgets, self.log = real, widgets, log

    def __getattr__(self, name):
        return getattr(self.real, name)

    def get_config(self):
        cfg, widgets = self.real.get_config(), self.widgets

        class Cfg:
            def get_child_by_name(self, n):
                return widgets[n] if n in widgets else cfg.get_child_by_name(n)
        return Cfg()

    def set_single_config(self, name, w):
        if name in self.widgets:
            self.log.append((name, w.get_value()))
            return
        return self.real.set_single_config(name, w)


class RawPlusJpeg(Emulated):
    """libgphoto2's virtual camera set to RAW + JPEG: each trigger makes two files, each a real PTP
    object with its own FILE_ADDED event, download and delete, as a DSLR's NEF and JPG twins. Only
    the image format setting is emulated."""

    def __init__(self, real, widget, log):
        super().__init__(real, {"imageformat": widget}, log)
        self.widget = widget

    def trigger_capture(self):
        self.log.append(("trigger", self.widget.value))
        self.real.trigger_capture()
        if "+" in self.widget.value:
            self.real.trigger_capture()  # the twin

    def file_delete(self, folder, name):
        self.log.append(("deleted", name))
        return self.real.file_delete(folder, name)


@pytest.mark.parametrize("n_frames", [6, 15])
def test_raw_plus_jpeg_is_one_frame_per_trigger_and_both_files_are_kept(vcam_dir, scene, tmp_path, n_frames):
    """A camera set to RAW + JPEG makes two files per shot: each was taken as a frame of its own, so
    the burst was half as many exposures, each stacked twice, and the last shots' files were left on
    the camera, neither downloaded nor kept. (15 frames: 30 files, past the virtual camera's session.)"""
    sc, frames = scene
    feeder = vcam.VirtualCamFeeder(vcam_dir, [vcam.jpeg_bytes(f.pixels) for f in frames[:n_frames]])
    widget, log = _FormatWidget("RAW + JPEG Fine"), []

    cam = wrapped_cam(lambda real: RawPlusJpeg(real, widget, log), before_download=feeder.before_download)
    try:
        assert cam.settings()["image_format"].value == "RAW + JPEG Fine"
        out = run_exposure(cam, ExposureRequest(n_frames=n_frames, name="twins", keep_raw=True, blur_fill="off"),
                           tmp_path)
    finally:
        cam.close()
    assert sum(what == "trigger" for what, _ in log) == n_frames  # a frame is a shot, not a file
    assert out.summary["frames_accepted"] == n_frames and not out.partial
    assert feeder.served == list(range(n_frames))
    # Both files of every shot are kept (the twin beside its frame) and deleted from the camera after.
    burst = tmp_path / "twins.burst"
    kept = sorted(p.name for p in burst.glob("*.JPG"))
    assert len(kept) == 2 * n_frames, kept
    assert sum(what == "deleted" for what, _ in log) == 2 * n_frames
    meta = json.loads((burst / "burst.json").read_text())
    assert len(meta["files"]) == n_frames and set(meta["files"]) < set(kept)
    side = json.loads(open(out.paths["sidecar"]).read())
    assert [f["seq"] for f in side["frames"]] == list(range(n_frames))


def test_a_stale_picture_event_does_not_answer_the_next_burst(vcam_dir, scene):
    import time

    sc, frames = scene
    feeder = vcam.VirtualCamFeeder(vcam_dir, [vcam.jpeg_bytes(f.pixels) for f in frames[:3]])
    log = []
    cam = logged_cam(log, before_download=feeder.before_download)
    try:
        cam.camera.trigger_capture()  # a picture nobody fetched (taken by hand, or left by an interrupt)
        time.sleep(0.3)  # the virtual camera reports it 100 ms later: its FILE_ADDED is waiting
        got = list(cam.frames(n_frames=2))
    finally:
        cam.close()
    files = [name for what, name in log if what == "file"]
    names = [f.metadata["file"] for f in got]
    assert [f.seq for f in got] == [0, 1]
    assert files[0] not in names  # drained before the first trigger, not taken as frame 0
    assert names == files[-2:]  # each frame is its own trigger's picture


def test_interrupt_ends_a_burst_waiting_for_the_picture(vcam_dir):
    import time

    log = []
    cam = logged_cam(log, shutter=False, download_timeout_s=60)
    try:
        th = BurstThread(cam.frames(n_frames=3))
        deadline = time.monotonic() + 20
        while not log and time.monotonic() < deadline:  # triggered: now it waits for the picture
            time.sleep(0.01)
        time.sleep(0.2)
        interrupt_and_join(cam, th)
    finally:
        cam.close()
    assert log and th.frames == []


def test_interrupt_ends_the_back_off_of_a_busy_camera(vcam_dir, scene):
    """A camera that answers every trigger with "busy" (-110) is retried with a back-off; an
    interrupt ends that back-off at once instead of after its retries (here 1000 of up to 0.5 s)."""
    import time

    cam, _ = open_cam(vcam_dir, [vcam.jpeg_bytes(scene[1][0].pixels)], busy_retries=1000)
    tries = []

    class Busy:  # the real camera, except that its trigger always says busy
        def __init__(self, real):
            self._real = real

        def __getattr__(self, name):
            return getattr(self._real, name)

        def trigger_capture(self, *a):
            tries.append(time.monotonic())
            raise gp.GPhoto2Error(-110)

    real = cam.camera
    cam.camera = Busy(real)
    try:
        th = BurstThread(cam.frames(n_frames=3))
        deadline = time.monotonic() + 20
        while len(tries) < 4 and time.monotonic() < deadline:  # backing off: 0.02, 0.04, 0.08 s ...
            time.sleep(0.01)
        assert len(tries) >= 4
        interrupt_and_join(cam, th)
    finally:
        cam.camera = real
        cam.close()
    assert th.frames == []


def test_a_trigger_interrupted_while_it_runs_still_counts_as_a_capture(vcam_dir, scene):
    """interrupt() arriving while the trigger call itself is under way (a slow USB round trip): the
    shutter fired, so the capture counts against the session's limit; only a back-off ended by the
    interrupt triggers nothing."""
    cam, _ = open_cam(vcam_dir, [vcam.jpeg_bytes(scene[1][0].pixels)])

    class Slow:  # the real camera, except that an interrupt comes in during its trigger
        def __init__(self, real):
            self._real = real

        def __getattr__(self, name):
            return getattr(self._real, name)

        def trigger_capture(self, *a):
            out = self._real.trigger_capture(*a)
            cam.interrupt()
            return out

    real = cam.camera
    cam.camera = Slow(real)
    try:
        before = cam._captures_since_init
        cam._trigger(0)
        assert cam.interrupted and cam._captures_since_init == before + 1
    finally:
        cam.camera = real
        cam.close()


def test_an_interrupt_before_the_first_frame_fires_no_shutter(vcam_dir, scene):
    """interrupt() between frames() and the first frame (an abort that came first): the burst ends
    without setting anything or triggering the camera."""
    cam, _ = open_cam(vcam_dir, [vcam.jpeg_bytes(scene[1][0].pixels)])
    calls = []

    class Spy:
        def __init__(self, real):
            self._real = real

        def __getattr__(self, name):
            attr = getattr(self._real, name)
            if name in ("trigger_capture", "set_single_config", "set_config", "capture"):
                def spied(*a):
                    calls.append(name)
                    return attr(*a)
                return spied
            return attr

    real = cam.camera
    cam.camera = Spy(real)
    try:
        it = cam.frames(n_frames=3, exposure_s=1 / 100)
        cam.interrupt()
        assert list(it) == []
    finally:
        cam.camera = real
        cam.close()
    assert calls == []


def test_config_get_set_and_restore(vcam_dir, scene):
    from sssi_capture.drivers.base import UnsupportedSetting

    sc, frames = scene
    cam, _ = open_cam(vcam_dir, [vcam.jpeg_bytes(frames[0].pixels)])
    try:
        st = cam.settings()
        assert {"exposure_s", "aperture", "capture_target"} <= set(st)
        assert 0.01 in st["exposure_s"].choices
        cam.configure(exposure_s=0.02, aperture=4.0)
        st = cam.settings()
        assert st["exposure_s"].value == pytest.approx(0.02) and st["aperture"].value == 4.0
        with cam.settings_restored():
            cam.configure(exposure_s=0.1)
            assert cam.settings()["exposure_s"].value == pytest.approx(0.1)
        assert cam.settings()["exposure_s"].value == pytest.approx(0.02)
        cam.configure(capture_target="ram")
        assert cam.settings()["capture_target"].value == "ram"
        with pytest.raises(UnsupportedSetting, match="does not offer 'iso'"):
            cam.configure(iso=800)  # the virtual Nikon has no ISO widget: said, not ignored
        with pytest.raises(UnsupportedSetting, match="not near any shutter speed"):
            cam.configure(exposure_s=7.3)
    finally:
        cam.close()


def test_burst_longer_than_the_virtual_store_reinitialises(vcam_dir, scene, tmp_path):
    sc, frames = scene
    payloads = [vcam.jpeg_bytes(f.pixels) for f in frames[:30]]
    cam, feeder = open_cam(vcam_dir, payloads)
    try:
        got = list(cam.frames(n_frames=30))
    finally:
        cam.close()
    assert [f.seq for f in got] == list(range(30))
    assert feeder.served == list(range(30))
    # The content is right after the re-init too: frame 29 is frame 29.
    assert abs(float(got[29].pixels.mean()) - float(frames[29].pixels.mean())) < 2.0


def test_dng_burst_through_the_virtual_camera(vcam_dir, scene, tmp_path):
    from sssi_capture.color import frame_to_linear

    sc, frames = scene
    lin = [frame_to_linear(f) for f in frames[:6]]
    payloads = [dng_bytes(mosaic_rggb(x)) for x in lin]
    cam, _ = open_cam(vcam_dir, payloads)
    try:
        got = list(cam.frames(n_frames=6))
        out = run_exposure(cam, ExposureRequest(n_frames=6, name="raw", blur_fill="off"), tmp_path)
    finally:
        cam.close()
    f0 = got[0]
    assert f0.pixels.dtype == np.uint16 and str(f0.pixel_format) == "rgb16" and f0.encoding.value == "linear"
    assert f0.pixels.shape == (160, 240, 3)  # half-size: one RGB pixel per Bayer quad
    # Linear: black and white levels applied, values match the scene's light.
    want = lin[0][::2, ::2].mean()
    assert abs(f0.pixels.mean() / 65535 - want) < 0.02
    assert out.summary["frames_accepted"] == 6


def test_corrupt_download_is_rejected_and_burst_goes_on(vcam_dir, scene, tmp_path):
    sc, frames = scene
    payloads = [vcam.jpeg_bytes(f.pixels) for f in frames[:6]]
    payloads[3] = b"\xff\xd8 truncated garbage" + b"\x00" * 50
    cam, _ = open_cam(vcam_dir, payloads)
    try:
        out = run_exposure(cam, ExposureRequest(n_frames=6, name="bad", blur_fill="off"), tmp_path)
    finally:
        cam.close()
    assert out.summary["frames_accepted"] == 5
    assert out.summary["rejected_by_reason"] == {"corrupt": 1}


def test_camera_gone_mid_burst_gives_partial_result(vcam_dir, scene, tmp_path):
    """The virtual camera's file vanishing makes libgphoto2 fail the download with an I/O
    error, as a pulled cable does; the frames before it are kept and marked partial."""
    sc, frames = scene
    payloads = [vcam.jpeg_bytes(f.pixels) for f in frames[:8]]
    cam, feeder = open_cam(vcam_dir, payloads, download_timeout_s=1.0)

    def pull_the_cable(k):
        if k == 5:
            (vcam_dir / vcam.SLOT).unlink()
        else:
            feeder.before_download(k)

    cam.before_download = pull_the_cable
    try:
        out = run_exposure(cam, ExposureRequest(n_frames=8, name="unplugged", blur_fill="off"), tmp_path)
    finally:
        cam.close()
        feeder.write(payloads[0])
    assert out.partial and out.stop_reason in ("disconnected", "camera_error")
    assert out.summary["frames_accepted"] == 5
    side = json.loads(open(out.paths["sidecar"]).read())
    assert side["partial"] is True and side["errors"][0]["message"]
    assert "cable" in side["errors"][0]["message"], side["errors"][0]["message"]  # names what to check


class Unplugged:
    """libgphoto2's virtual camera with its cable pulled once ``state["pulled"]`` is set: every
    call fails with GP_ERROR_IO, as libgphoto2's do on a camera that went away (putting the settings
    back too). A new session after the cable is back works again."""

    def __init__(self, real, state):
        self.real, self.state = real, state

    def __getattr__(self, name):
        attr = getattr(self.real, name)
        if callable(attr) and self.state["pulled"] and name not in ("exit",):
            def fail(*a, **k):
                raise gp.GPhoto2Error(gp.GP_ERROR_IO)
            return fail
        return attr


def test_settings_a_burst_could_not_put_back_are_put_back_when_the_camera_returns(vcam_dir, scene, tmp_path):
    """The cable pulled mid-burst: the burst's shutter speed could not be put back, and the camera,
    opened again, was left at it (a real camera keeps its settings; this virtual one forgets them
    with the session, and is set here to a speed other than its own)."""
    sc, frames = scene
    feeder = vcam.VirtualCamFeeder(vcam_dir, [vcam.jpeg_bytes(f.pixels) for f in frames[:8]])
    state = {"pulled": False}

    def pull_the_cable(k):
        feeder.before_download(k)
        if k == 3:
            state["pulled"] = True

    cam = wrapped_cam(lambda real: Unplugged(real, state), before_download=pull_the_cable, download_timeout_s=1.0)
    try:
        cam.configure(exposure_s=0.0012)  # the photographer's setting
        out = run_exposure(cam, ExposureRequest(n_frames=8, exposure_s=0.02, name="pulled", blur_fill="off"),
                           tmp_path)
        assert out.partial and out.stop_reason in ("disconnected", "camera_error")
        cam.close()
        state["pulled"] = False  # plugged back in
        cam.open()
        assert cam.settings()["exposure_s"].value == pytest.approx(0.0012)
    finally:
        cam.close()


class UnpluggedAndChanged(Unplugged):
    """Unplugged, and plugged back in as a camera without the widgets in ``state["hidden"]`` (another
    camera on the port; a mode dial on full auto takes some away)."""

    def get_config(self):
        cfg, hidden = self.__getattr__("get_config")(), self.state["hidden"]

        class Cfg:
            def get_child_by_name(self, n):
                if n in hidden:
                    raise gp.GPhoto2Error(gp.GP_ERROR_BAD_PARAMETERS)
                return cfg.get_child_by_name(n)

            def __getattr__(self, name):
                return getattr(cfg, name)
        return Cfg()


def test_a_setting_the_returned_camera_lacks_is_not_said_to_be_put_back(vcam_dir, scene, tmp_path, caplog):
    # The cable pulled mid-burst, and the camera back without a shutter speed setting: the put-back made at
    # open skipped it and logged "put back the settings a burst could not restore ...: exposure_s".
    sc, frames = scene
    feeder = vcam.VirtualCamFeeder(vcam_dir, [vcam.jpeg_bytes(f.pixels) for f in frames[:8]])
    state = {"pulled": False, "hidden": set()}

    def pull_the_cable(k):
        feeder.before_download(k)
        if k == 3:
            state["pulled"] = True

    cam = wrapped_cam(lambda real: UnpluggedAndChanged(real, state), before_download=pull_the_cable,
                      download_timeout_s=1.0)
    try:
        cam.configure(exposure_s=0.0012)
        out = run_exposure(cam, ExposureRequest(n_frames=8, exposure_s=0.02, name="pulled", blur_fill="off"),
                           tmp_path)
        assert out.partial
        cam.close()
        state["pulled"], state["hidden"] = False, {"shutterspeed"}
        caplog.clear()
        caplog.set_level("INFO")
        cam.open()
        assert "exposure_s" not in cam.settings()
    finally:
        cam.close()
    said = [r.getMessage() for r in caplog.records if "exposure_s" in r.getMessage()]
    assert said and all("could not put" in m for m in said), said


@pytest.mark.slow
def test_daemon_on_the_virtual_camera(tmp_path, scene, monkeypatch):
    """`sssi serve --camera gphoto` with VCAMERADIR set: the daemon process drives libgphoto2's
    virtual camera (settings in our words, an exposure end to end)."""
    from daemon_util import running_daemon

    sc, frames = scene
    d = tmp_path / "vcam"
    vcam.VirtualCamFeeder(d, [vcam.jpeg_bytes(frames[0].pixels)])
    monkeypatch.setenv("VCAMERADIR", str(d))  # the daemon process inherits it; its driver switches to vusb
    with running_daemon(tmp_path, camera="gphoto") as (proc, ready, c):
        got = c.call("get_config")["settings"]
        assert "exposure_s" in got and "iso" not in got
        c.call("set_config", values={"exposure_s": 0.02})
        assert c.call("get_config")["settings"]["exposure_s"]["value"] == pytest.approx(0.02)
        res = c.expose(n_frames=3, name="dslr", blur_fill="off")
        assert res["summary"]["frames_accepted"] == 3 and res["summary"]["camera"] == "gphoto"
        with pytest.raises(Exception):
            c.call("set_config", values={"iso": 800})


def _exif_payloads(frames, n):
    import datetime

    import camera_files as cf

    t0 = datetime.datetime(2026, 12, 12, 10, 0, 0, 100000)
    return [cf.exif_jpeg(frames[k].pixels, cf.camera_fields(t0 + datetime.timedelta(seconds=0.2 * k)))
            for k in range(n)]


def _spy_keep_and_delete(monkeypatch, cam, log, full_from=None):
    """Log every synced write of a kept file and every deletion from the camera, in order;
    from frame ``full_from`` on, the disk is full."""
    import errno

    from sssi_capture.drivers import gphoto

    real_write, real_retry = gphoto._write_synced, cam._retry

    def write(path, data):
        if full_from is not None and int(path.name[:5]) >= full_from:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real_write(path, data)
        log.append(("synced", path.name.split("_", 1)[1], len(data)))

    def retry(fn, action, *args, **kw):
        if action.startswith("delete"):
            log.append(("deleted", args[1], f"{args[0]}/{args[1]}"))
        return real_retry(fn, action, *args, **kw)

    monkeypatch.setattr(gphoto, "_write_synced", write)
    monkeypatch.setattr(cam, "_retry", retry)


def _on_camera(cam, folder_name):
    folder, name = folder_name.rsplit("/", 1)
    try:
        cam.camera.file_get_info(folder, name)
        return True
    except gp.GPhoto2Error:
        return False


def test_keep_raw_keeps_the_camera_bytes_deletes_after_fsync_and_replays_exactly(vcam_dir, scene, tmp_path,
                                                                                   monkeypatch):
    sc, frames = scene
    payloads = _exif_payloads(frames, 6)
    cam, feeder = open_cam(vcam_dir, payloads)
    log = []
    _spy_keep_and_delete(monkeypatch, cam, log)
    try:
        out = run_exposure(cam, ExposureRequest(n_frames=6, name="keep", keep_raw=True, blur_fill="off"), tmp_path)
    finally:
        cam.close()
    burst = tmp_path / "keep.burst"
    meta = json.loads((burst / "burst.json").read_text())
    assert len(meta["files"]) == 6 and meta["camera"] == "gphoto" and "exposure_s" in meta["camera_settings"]
    for k, name in enumerate(meta["files"]):
        kept = (burst / name).read_bytes()  # the camera's own JPEG, byte for byte (the slot pads with zeros)
        assert kept[:len(payloads[k])] == payloads[k] and not kept[len(payloads[k]):].strip(b"\0")
    # Each file was deleted from the camera only after its bytes were synced to disk.
    for i, entry in enumerate(log):
        if entry[0] == "deleted":
            assert ("synced", entry[1]) in [(e[0], e[1]) for e in log[:i]], log
    assert sum(e[0] == "deleted" for e in log) == 6
    # The result says which camera made it: the first frame's EXIF, read through exiv2 on download.
    from sssi_capture.metadata import read_meta

    made = read_meta(out.paths["tiff"])
    assert (made.make, made.model, made.iso, made.datetime_original) == ("NIKON CORPORATION", "D750", 400,
                                                                          "2026:12:12 10:00:00")
    # `sssi stack NAME.burst` replays it to the same picture, with the same timing.
    from sssi_capture.cli import main as cli_main
    import tifffile

    assert cli_main(["stack", str(burst), "-o", str(tmp_path / "again.tiff"), "--no-blur"]) == 0
    assert np.abs(tifffile.imread(out.paths["tiff"]) - tifffile.imread(tmp_path / "again.tiff")).max() < 1e-6
    again = json.loads((tmp_path / "again.json").read_text())
    assert again["input"]["timing"]["times"] == "burst.json"
    first = json.loads(open(out.paths["sidecar"]).read())["frames"]
    assert [f["t_start_s"] for f in again["frames"]] == pytest.approx([f["t_start_s"] - first[0]["t_start_s"]
                                                                       for f in first], abs=1e-6)
    assert [f["exposure_s"] for f in again["frames"]] == pytest.approx([f["exposure_s"] for f in first])


def test_the_kept_bursts_record_has_the_settings_it_was_shot_at(vcam_dir, scene, tmp_path):
    """burst.json's camera_settings were read before the burst set its exposure: a burst shot at
    1/50 was recorded as shot at the camera's earlier 1/100 (and the settings restored after it
    say 1/100 again)."""
    sc, frames = scene
    cam, feeder = open_cam(vcam_dir, [vcam.jpeg_bytes(f.pixels) for f in frames[:3]])
    try:
        cam.configure(exposure_s=0.01, aperture=8.0)
        run_exposure(cam, ExposureRequest(n_frames=3, exposure_s=0.02, name="rec", keep_raw=True, blur_fill="off"),
                     tmp_path)
        after = cam.settings()["exposure_s"].value
    finally:
        cam.close()
    meta = json.loads((tmp_path / "rec.burst" / "burst.json").read_text())
    assert meta["camera_settings"]["exposure_s"] == pytest.approx(0.02) and meta["camera_settings"]["aperture"] == 8.0
    assert after == pytest.approx(0.01)  # put back afterwards


def test_capturing_to_the_card_without_keep_raw_leaves_the_originals_on_the_card(vcam_dir, scene, tmp_path,
                                                                                  monkeypatch):
    """capture_target=card and no --keep-raw: each original was deleted from the card after it was
    downloaded and kept nowhere, so the photographer's files were lost (only the stack was left).
    Now they stay on the card; capturing to RAM they are deleted as before (a RAM file is gone at the
    session's end anyway, and those left fill it)."""
    sc, frames = scene
    payloads = _exif_payloads(frames, 4)
    cam, feeder = open_cam(vcam_dir, payloads)
    log = []
    _spy_keep_and_delete(monkeypatch, cam, log)
    try:
        cam.configure(capture_target="card")
        card = list(cam.frames(n_frames=4))
        on_card = [f.metadata.get("on_camera") for f in card]
        still = [p for p in on_card if p and _on_camera(cam, p)]
        cam.configure(capture_target="ram")
        list(cam.frames(n_frames=2))
    finally:
        cam.close()
    assert all(on_card) and len(still) == 4, on_card  # on the card, and said so
    assert [e[0] for e in log] == ["deleted"] * 2  # only the RAM's


def test_keep_raw_on_a_full_disk_stops_deleting_so_nothing_is_lost(vcam_dir, scene, tmp_path, monkeypatch):
    sc, frames = scene
    payloads = _exif_payloads(frames, 6)
    cam, feeder = open_cam(vcam_dir, payloads)
    cam.configure(capture_target="card")  # the camera's card keeps what is not deleted
    log, left = [], []
    _spy_keep_and_delete(monkeypatch, cam, log, full_from=3)
    try:
        got = []
        cam.keep_originals(tmp_path)
        for f in cam.frames(n_frames=6):
            got.append(f)
            if "on_camera" in f.metadata:
                left.append(f.metadata["on_camera"])
        still = [p for p in left if _on_camera(cam, p)]
        gone = [e[2] for e in log if e[0] == "deleted"]
        gone_still_there = [p for p in gone if _on_camera(cam, p)]
        cam.keep_originals(None)
    finally:
        cam.close()
    assert len([e for e in log if e[0] == "synced"]) == 3
    assert len(gone) == 3 and gone_still_there == []  # frames 0-2: kept, then deleted
    assert "disk is full" in got[3].metadata["kept_error"] and "not deleted from the camera" in got[3].metadata["kept_error"]
    assert len(left) == 3 and still == left  # frames 3-5 are still on the camera
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"0000{k}_{got[k].metadata['file']}" for k in range(3)]


def test_keep_raw_on_a_full_disk_capturing_to_ram_says_the_originals_are_not_kept(vcam_dir, scene, tmp_path,
                                                                                  monkeypatch):
    """Capturing to the camera's RAM (as the README advises), the disk filled: the driver stopped
    deleting and said the files stay on the camera, "nothing is lost", but a file in the camera's RAM
    is gone when the session ends, and those left there fill it. Now it says the originals from there
    on are not kept (they are stacked) and how to keep them, and empties the RAM as before."""
    sc, frames = scene
    payloads = _exif_payloads(frames, 6)
    cam, feeder = open_cam(vcam_dir, payloads)
    log = []
    _spy_keep_and_delete(monkeypatch, cam, log, full_from=3)
    try:
        cam.configure(capture_target="ram")
        events = []
        out = run_exposure(cam, ExposureRequest(n_frames=6, name="ram", keep_raw=True, blur_fill="off"), tmp_path,
                           emit=lambda kind, data: events.append((kind, data)))
    finally:
        cam.close()
    assert out.summary["frames_accepted"] == 6
    errs = [d for kind, d in events if kind == "error" and d.get("code") == "raw_not_kept"]
    assert len(errs) == 1 and errs[0]["disk_full"] is True
    err = errs[0]["message"]
    assert "nothing is lost" not in err and "RAM" in err and "capture_target=card" in err and "free" in err, err
    assert sum(e[0] == "deleted" for e in log) == 6  # the RAM is emptied as before
    meta = json.loads((tmp_path / "ram.burst" / "burst.json").read_text())
    assert len(meta["files"]) == 3 and "left_on_camera" not in meta


@pytest.mark.parametrize("end", ["stop", "abort", "abort_in_budget"])
def test_frames_downloaded_when_the_burst_ends_are_listed_with_their_kept_files(vcam_dir, scene, tmp_path, end):
    """`sssi stop` (a live session's end) or `abort` mid-burst: frames already downloaded (their
    originals kept and deleted from the camera) but still being decoded were dropped by the driver:
    their files were in NAME.burst/ but not in burst.json (so `sssi stack NAME.burst` left them out),
    and the result counted them neither as seen nor as not stacked. After an abort with time in its
    drain budget, those the driver handed over as it stopped are stacked too, like the ring's."""
    import threading

    from sssi_capture.capture import PipelineConfig

    sc, frames = scene
    payloads = _exif_payloads(frames, 20)
    cam, feeder = open_cam(vcam_dir, payloads)
    ev = threading.Event()

    def emit(kind, data):
        if kind == "frame_captured" and data["seq"] == 4:
            ev.set()

    req = ExposureRequest(n_frames=20, name=end, keep_raw=True, blur_fill="off")
    try:
        if end == "stop":
            out = run_exposure(cam, req, tmp_path, emit=emit, stop=ev)
        else:
            cfg = PipelineConfig(drain_budget_s=30.0) if end == "abort_in_budget" else None
            out = run_exposure(cam, req, tmp_path, cfg, emit=emit, abort=ev)
    finally:
        cam.close()
    burst = tmp_path / f"{end}.burst"
    kept = sorted(p.name for p in burst.glob("*.JPG"))
    meta = json.loads((burst / "burst.json").read_text())
    assert 5 <= len(kept) < 20
    assert sorted(meta["files"]) == kept  # every kept original is in the burst's record
    s = out.summary
    assert s["frames_seen"] == len(kept)
    assert s["frames_accepted"] + s["dropped"]["not_stacked"] == len(kept)
    if end != "abort":  # what was captured when the capture ended is the result: all of it stacked
        assert s["frames_accepted"] == len(kept) and s["dropped"]["not_stacked"] == 0


def test_keep_raw_interrupted_mid_burst_loses_no_frame(vcam_dir, scene, tmp_path, monkeypatch):
    """Stopped mid-burst (as a killed daemon is): every frame the camera took is either synced in
    NAME.burst/ or still on the camera."""
    import threading

    sc, frames = scene
    payloads = _exif_payloads(frames, 10)
    cam, feeder = open_cam(vcam_dir, payloads)
    log = []
    _spy_keep_and_delete(monkeypatch, cam, log)
    abort = threading.Event()
    seen = []

    def emit(kind, data):
        if kind == "frame_captured":
            seen.append(data["seq"])
            if data["seq"] == 3:
                abort.set()

    try:
        out = run_exposure(cam, ExposureRequest(n_frames=10, name="cut", keep_raw=True, blur_fill="off"), tmp_path,
                           emit=emit, abort=abort)
        synced = {e[1] for e in log if e[0] == "synced"}
        deleted = {e[1] for e in log if e[0] == "deleted"}
        assert deleted <= synced  # nothing left the camera without being on disk first
        files = sorted((tmp_path / "cut.burst").glob("0*_*"))
        assert len(files) == len(synced) >= 4 and out.partial
        assert not list((tmp_path / "cut.burst").glob(".*.part"))  # no half-written original
    finally:
        cam.close()


@pytest.mark.slow
def test_daemon_killed_mid_burst_with_keep_raw_keeps_every_captured_frame(tmp_path, scene, monkeypatch):
    """SIGKILL while the daemon drives the virtual camera with keep_raw: every frame it reported
    captured is on disk, whole (fsynced before it was deleted from the camera). The rest were never
    deleted from the camera (the virtual camera's store dies with the process, so that part is
    checked in-process: test_keep_raw_interrupted_mid_burst_loses_no_frame)."""
    import time

    from daemon_util import running_daemon

    sc, frames = scene
    payload = _exif_payloads(frames, 1)[0]
    d = tmp_path / "vcam"
    feeder = vcam.VirtualCamFeeder(d, [payload])
    served = (d / vcam.SLOT).read_bytes()  # what every capture downloads: the payload, padded
    monkeypatch.setenv("VCAMERADIR", str(d))
    with running_daemon(tmp_path, camera="gphoto") as (proc, ready, c):
        c.wait_subscribed()
        rep, _ = c.call_raw("expose", {"n_frames": 20, "name": "cut", "keep_raw": True, "blur_fill": "off"})
        assert rep["ok"], rep
        captured = []
        deadline = time.monotonic() + 30
        while len(captured) < 4 and time.monotonic() < deadline:
            captured += [ev["data"]["seq"] for ev, _ in c.events(timeout_s=0.2) if ev["type"] == "frame_captured"]
        proc.kill()
        proc.wait(timeout=10)
    assert len(captured) >= 4
    burst = tmp_path / "out" / "cut.burst"
    kept = sorted(p for p in burst.iterdir() if not p.name.startswith("."))
    assert len(kept) >= len(captured)
    for p in kept:
        assert p.read_bytes() == served, p.name  # whole, as downloaded
    del feeder


def test_stack_raw_full_decodes_the_cameras_raw_files_at_full_size(vcam_dir, scene, tmp_path):
    """[stack] raw = "full": LibRaw's full demosaic for the camera's RAW files; the sidecar says so."""
    from sssi_capture.capture import PipelineConfig
    from sssi_capture.color import frame_to_linear
    from sssi_capture.stacker import StackConfig

    sc, frames = scene
    payloads = [dng_bytes(mosaic_rggb(frame_to_linear(f))) for f in frames[:3]]
    cam, _ = open_cam(vcam_dir, payloads)
    try:
        out = run_exposure(cam, ExposureRequest(n_frames=3, name="full", blur_fill="off"), tmp_path,
                           PipelineConfig(stack=StackConfig(raw="full")))
    finally:
        cam.close()
    side = json.loads(open(out.paths["sidecar"]).read())
    assert side["output"]["shape"] == [320, 480, 3] and side["stack_config"]["raw"] == "full"
    assert cam.raw_half_size is False


@pytest.mark.parametrize("how", ["open to all", "another user's"])
def test_a_camera_lock_folder_that_is_not_ours_alone_is_refused_naming_it(vcam_dir, scene, tmp_path, monkeypatch, how):
    # The cameras' lock folder has a name anyone can guess (/tmp/sssi-capture-UID-cameras without
    # XDG_RUNTIME_DIR): one made first by another user, or open to all, was used as it was found, so that
    # user could take a camera's lock (every daemon refused it, naming a pid of theirs) or swap the files.
    import os

    from sssi_capture.drivers.base import CameraError
    from sssi_capture.drivers.gphoto import GPhotoCamera

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    d = tmp_path / f"sssi-capture-{os.getuid()}-cameras"
    d.mkdir()
    if how == "open to all":
        d.chmod(0o777)
    elif os.getuid() == 0:
        os.chown(d, 65534, 65534)
    else:
        pytest.skip("needs root to give the folder to another user")
    vcam.VirtualCamFeeder(vcam_dir, [vcam.jpeg_bytes(scene[1][0].pixels)])
    cam = GPhotoCamera()
    with pytest.raises(CameraError) as e:
        cam.open()
    assert str(d) in str(e.value) and "remove it" in str(e.value), str(e.value)
    assert not list(d.iterdir()) and cam.camera is None  # no lock made there, the camera let go
    d.chmod(0o700)
    os.chown(d, os.getuid(), os.getgid())
    cam.open()  # ours alone again: opened
    cam.close()
