"""A DSLR photographer's settings on libgphoto2's virtual camera: ISO as the camera shows it, Nikon's
auto-ISO beside it. The virtual camera has no ISO widgets; they are emulated (``_Widget``), everything
else goes through its real PTP stack."""
import pytest

from test_gphoto import Emulated, _Choice, vcam_dir, wrapped_cam  # noqa: F401 (vcam_dir: a fixture)

pytestmark = pytest.mark.gphoto


class _Iso(_Choice):
    NAME = "iso"


class _AutoIso(_Choice):
    NAME = "autoiso"
    CHOICES = ["On", "Off"]


CAMERA_ISOS = ["Lo 1", "ISO 100", "200", "400", "800", "3200 (extended)", "Hi 1", "H-1", "Auto ISO"]


def test_iso_choices_as_the_camera_shows_them_are_listed_and_selectable(vcam_dir):
    log = []
    iso = _Iso("ISO 100", CAMERA_ISOS)
    cam = wrapped_cam(lambda real: Emulated(real, {"iso": iso}, log))
    try:
        st = cam.settings()["iso"]
        assert st.value == 100
        assert st.choices == ["Lo 1", 100, 200, 400, 800, "3200 (extended)", "Hi 1", "H-1", "Auto ISO"]
        for said, picked, back in [("Hi 1", "Hi 1", "Hi 1"), ("hi1", "Hi 1", "Hi 1"), ("lo 1", "Lo 1", "Lo 1"),
                                   ("h-1", "H-1", "H-1"), ("ISO 100", "ISO 100", 100), (100, "ISO 100", 100),
                                   ("auto", "Auto ISO", "Auto ISO"), ("Auto ISO", "Auto ISO", "Auto ISO"),
                                   (3200, "3200 (extended)", "3200 (extended)"), (800, "800", 800)]:
            cam.configure(iso=said)
            assert iso.value == picked, said
            assert cam.settings()["iso"].value == back, said
    finally:
        cam.close()


def test_an_iso_the_camera_lacks_is_refused_with_the_cameras_own_words(vcam_dir):
    from sssi_capture.drivers.base import UnsupportedSetting

    cam = wrapped_cam(lambda real: Emulated(real, {"iso": _Iso("200", CAMERA_ISOS)}, []))
    try:
        with pytest.raises(UnsupportedSetting, match=r"iso=6400.*'Hi 1'.*'Auto ISO'"):
            cam.configure(iso=6400)
        with pytest.raises(UnsupportedSetting, match="iso='Hi 2'"):
            cam.configure(iso="Hi 2")
        assert cam.settings()["iso"].value == 200  # refused: nothing changed
    finally:
        cam.close()


def test_the_users_iso_notation_reads_iso_100_as_100():
    from sssi_capture.notation import parse_ours, split_pairs

    assert parse_ours("iso", "ISO 100") == 100 and parse_ours("iso", "iso100") == 100
    assert parse_ours("iso", "Hi 1") == "Hi 1" and parse_ours("iso", "800") == 800
    assert split_pairs(["iso=ISO 800"])[0] == {"iso": 800}


def test_nikon_auto_iso_a_number_turns_it_off_and_auto_turns_it_on(vcam_dir):
    # A Nikon keeps auto-ISO in its own widget beside iso: with it on, iso=800 was written and the camera
    # chose its own ISO anyway, while `config list` said 800.
    log = []
    iso, auto = _Iso("400", ["100", "200", "400", "800", "Hi 1"]), _AutoIso("On")
    cam = wrapped_cam(lambda real: Emulated(real, {"iso": iso, "autoiso": auto}, log))
    try:
        from sssi_capture.drivers.base import UnsupportedSetting

        st = cam.settings()["iso"]
        assert st.value == "Auto"  # the camera chooses: not the 400 its iso widget holds
        with pytest.raises(UnsupportedSetting, match="iso=6400"):
            cam.configure(iso=6400)
        assert (iso.value, auto.value, log) == ("400", "On", [])  # refused: nothing changed
        assert "Auto" in st.choices and 800 in st.choices and "Hi 1" in st.choices
        cam.configure(iso=800)
        assert (iso.value, auto.value) == ("800", "Off")
        assert cam.settings()["iso"].value == 800
        cam.configure(iso="auto")
        assert auto.value == "On" and iso.value == "800"
        assert cam.settings()["iso"].value == "Auto"
    finally:
        cam.close()


def test_nikon_auto_iso_turned_off_for_a_block_is_put_back(vcam_dir):
    iso, auto = _Iso("400", ["100", "200", "400", "800"]), _AutoIso("On")
    cam = wrapped_cam(lambda real: Emulated(real, {"iso": iso, "autoiso": auto}, []))
    try:
        with cam.settings_restored():
            cam.configure(iso=800)
            assert auto.value == "Off"
        assert (iso.value, auto.value) == ("400", "On")
    finally:
        cam.close()


# --------------------------------------------------------------------------- a DSLR user's burst
class _Shutter(_Choice):
    NAME = "shutterspeed"
    CHOICES = ["Bulb", '30"', '2"5', '2"', "1", "1/2", "1/100", "1/4000"]


class LongExposures(Emulated):
    """The emulated shutter speed, and its picture reported only once that exposure has run (the virtual
    camera's come at once), as a camera's does."""

    def __init__(self, real, shutter, log):
        super().__init__(real, {"shutterspeed": shutter}, log)
        self.shutter, self.due = shutter, []

    def trigger_capture(self):
        import time

        from sssi_capture.drivers.gphoto import parse_shutter

        self.log.append(("trigger", self.shutter.value))
        self.real.trigger_capture()
        self.due.append(time.monotonic() + (parse_shutter(self.shutter.value) or 0.0))

    def wait_for_event(self, timeout_ms):
        import time

        import gphoto2 as gp

        if self.due and time.monotonic() < self.due[0]:
            time.sleep(min(timeout_ms / 1000, self.due[0] - time.monotonic()))
            return gp.GP_EVENT_TIMEOUT, None
        kind, data = self.real.wait_for_event(timeout_ms)
        if kind == gp.GP_EVENT_FILE_ADDED:
            self.due.pop(0)
        return kind, data


def _burst_cam(vcam_dir, shutter, log, n=4, **kw):
    import vcam
    from sssi_capture.sim.scene import Scene, SimConfig

    sc = Scene(SimConfig(width=160, height=120, color=True, n_frames=n, shake_px=2, seed=4))
    feeder = vcam.VirtualCamFeeder(vcam_dir, [vcam.jpeg_bytes(sc.frame(k).pixels) for k in range(n)])
    return wrapped_cam(lambda real: LongExposures(real, shutter, log), before_download=feeder.before_download, **kw)


def test_an_exposure_longer_than_the_download_timeout_is_waited_for(vcam_dir):
    # A 2 s exposure, and the picture was waited for download_timeout_s (1 s here; 10 s by default, so a
    # 30" exposure) from the trigger: "no picture arrived", taken for a camera gone.
    shutter, log = _Shutter('2"'), []
    cam = _burst_cam(vcam_dir, shutter, log, download_timeout_s=1.0)
    try:
        got = list(cam.frames(n_frames=1))
    finally:
        cam.close()
    assert len(got) == 1 and got[0].exposure_s == pytest.approx(2.0)


def test_the_cameras_words_for_shutter_speeds_are_read(vcam_dir):
    from sssi_capture.notation import parse_ours

    assert parse_ours("exposure_s", '2"5') == pytest.approx(2.5) and parse_ours("exposure_s", '0"3') == 0.3
    assert parse_ours("exposure_s", '30"') == 30 and parse_ours("exposure_s", "1/4000") == 1 / 4000
    shutter = _Shutter("1/100")
    cam = _burst_cam(vcam_dir, shutter, [])
    try:
        assert cam.settings()["exposure_s"].choices == [1 / 4000, 0.01, 0.5, 1.0, 2.0, 2.5, 30.0]
        cam.configure(exposure_s=2.5)
        assert shutter.value == '2"5'
    finally:
        cam.close()


def test_bulb_is_refused_with_what_to_do(vcam_dir):
    # On Bulb the camera exposes for as long as it is told: the burst had no shutter speed, took its frames
    # as 0 s exposures, and `exposure_s=bulb` was "write seconds as 1/100".
    from sssi_capture.drivers.base import UnsupportedSetting
    from sssi_capture.notation import NotationError, parse_ours

    with pytest.raises(NotationError, match="(?i)bulb.*shutter speed"):
        parse_ours("exposure_s", "bulb")
    shutter, log = _Shutter("Bulb"), []
    cam = _burst_cam(vcam_dir, shutter, log)
    try:
        assert cam.settings()["exposure_s"].value == "bulb"
        with pytest.raises(UnsupportedSetting, match="(?i)bulb.*exposure_s"):
            list(cam.frames(n_frames=2))
        assert not [x for x in log if x[0] == "trigger"]  # no shutter fired
        got = list(cam.frames(n_frames=2, exposure_s=0.01))  # the burst's own speed: fine, Bulb put back
        assert len(got) == 2 and shutter.value == "Bulb"
    finally:
        cam.close()


def test_an_interval_shorter_than_the_camera_keeps_up_with_is_said(vcam_dir, tmp_path):
    # Asked one frame per 10 ms, the virtual camera took one per ~100 ms: the burst spanned ten times the
    # time asked (the synthetic shutter with it), and nothing said so.
    from sssi_capture.capture import ExposureRequest, run_exposure

    cam = _burst_cam(vcam_dir, _Shutter("1/100"), [], n=5)
    try:
        out = run_exposure(cam, ExposureRequest(n_frames=5, interval_s=0.01, name="fast", blur_fill="off"), tmp_path)
        kept = out.summary["interval_not_kept"]
        assert kept["asked_s"] == 0.01 and kept["median_s"] > 0.03, kept
        out = run_exposure(cam, ExposureRequest(n_frames=4, interval_s=0.4, name="slow", blur_fill="off"), tmp_path)
        assert "interval_not_kept" not in out.summary, out.summary.get("interval_not_kept")
    finally:
        cam.close()


class _Format(_Choice):
    NAME = "imageformat"
    CHOICES = ["RAW", "RAW + JPEG Fine", "JPEG Fine", "JPEG Normal"]


def test_image_format_is_picked_in_the_users_words(vcam_dir):
    # image_format took only the camera's exact text: "raw+jpeg fine" and "jpeg fine" were refused.
    from sssi_capture.drivers.base import UnsupportedSetting

    fmt = _Format("JPEG Fine")
    cam = wrapped_cam(lambda real: Emulated(real, {"imageformat": fmt}, []))
    try:
        for said, picked in [("raw+jpeg fine", "RAW + JPEG Fine"), ("raw", "RAW"), ("Jpeg  normal", "JPEG Normal")]:
            cam.configure(image_format=said)
            assert fmt.value == picked
        with pytest.raises(UnsupportedSetting, match="RAW \\+ JPEG Fine"):
            cam.configure(image_format="raw+jpeg")  # not one of them: refused, naming them
        assert fmt.value == "JPEG Normal"
    finally:
        cam.close()


def test_capture_target_in_the_users_words(vcam_dir):
    # The virtual camera's own capturetarget widget ("Internal RAM", "Memory card"): "RAM" and "Card" were
    # refused, only the lower-case "ram" and "card" that `config list` shows were taken.
    cam = wrapped_cam(lambda real: real)
    try:
        for said, back in [("RAM", "ram"), ("Card", "card"), ("internal ram", "ram"), ("Memory Card", "card")]:
            cam.configure(capture_target=said)
            assert cam.settings()["capture_target"].value == back, said
    finally:
        cam.close()


def test_a_put_back_missed_by_a_pulled_cable_is_in_the_summary_until_the_camera_returns(vcam_dir, tmp_path):
    import vcam
    from sssi_capture.capture import ExposureRequest, run_exposure
    from sssi_capture.notation import parse_ours
    from sssi_capture.sim.scene import Scene, SimConfig
    from test_gphoto import Unplugged

    sc = Scene(SimConfig(width=160, height=120, color=True, n_frames=8, shake_px=2, seed=4))
    feeder = vcam.VirtualCamFeeder(vcam_dir, [vcam.jpeg_bytes(sc.frame(k).pixels) for k in range(8)])
    state = {"pulled": False}

    def pull_the_cable(k):
        feeder.before_download(k)
        state["pulled"] = state["pulled"] or k == 3

    cam = wrapped_cam(lambda real: Unplugged(real, state), before_download=pull_the_cable, download_timeout_s=1.0)
    try:
        cam.configure(exposure_s=0.0012)
        out = run_exposure(cam, ExposureRequest(n_frames=8, exposure_s=0.02, name="pulled", blur_fill="off"), tmp_path)
        left = out.summary["settings_not_put_back"]
        assert list(left) == ["exposure_s"] and parse_ours("exposure_s", left["exposure_s"]) == pytest.approx(0.0012)
        cam.close()
        state["pulled"] = False
        cam.open()  # put back now
        assert cam.not_put_back() == {}
    finally:
        cam.close()
