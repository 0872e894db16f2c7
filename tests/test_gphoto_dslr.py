"""A DSLR photographer's settings on libgphoto2's virtual camera: ISO as the camera shows it, Nikon's
auto-ISO beside it. The virtual camera has no ISO widgets; they are emulated (``_Widget``), everything
else goes through its real PTP stack."""
import pytest

from test_gphoto import _Widget, vcam_dir, wrapped_cam  # noqa: F401 (vcam_dir: a fixture)

pytestmark = pytest.mark.gphoto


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


class _Iso(_Choice):
    NAME = "iso"


class _AutoIso(_Choice):
    NAME = "autoiso"
    CHOICES = ["On", "Off"]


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
