"""Put-backs on libgphoto2's virtual camera that only partly succeed, and a widget set by its gphoto2 name:
only what was not put back is said and recorded, under the camera's own widget name. The ISO widgets are
emulated (``_Widget``); the shutter speed is the virtual camera's own, through its real PTP stack."""
import logging

import pytest

from test_gphoto import vcam_dir, wrapped_cam  # noqa: F401 (vcam_dir: a fixture)
from test_gphoto import Emulated
from test_gphoto_dslr import _AutoIso, _Iso

pytestmark = pytest.mark.gphoto


class _IsoAuto(_AutoIso):
    NAME = "isoauto"  # a camera whose auto-ISO widget is not named as the driver's table names it first


def test_a_put_back_a_missing_widget_stops_says_only_what_was_not_put_back(vcam_dir, caplog):
    # The mode dial turned mid-block takes the iso widget away: exposure_s and auto-ISO were put back, and
    # still logged as "could not put back" and recorded in settings_not_put_back with iso.
    iso, auto = _Iso("400", ["100", "200", "400", "800"]), _AutoIso("On")
    widgets = {"iso": iso, "autoiso": auto}
    cam = wrapped_cam(lambda real: Emulated(real, widgets, []))
    try:
        own_s = cam.settings()["exposure_s"].value
        other_s = next(s for s in cam.settings()["exposure_s"].choices if abs(s - own_s) > 1e-9)
        caplog.set_level(logging.INFO)
        with cam.settings_restored():
            cam.configure(iso=800, exposure_s=other_s)
            assert auto.value == "Off"
            del widgets["iso"]
        assert auto.value == "On"  # put back
        assert cam.settings()["exposure_s"].value == pytest.approx(own_s)  # put back
        assert cam.not_put_back() == {"iso": "400"}
    finally:
        cam.close()
    missed = [r.getMessage() for r in caplog.records if "could not put" in r.getMessage()]
    assert missed and all("iso=400" in m and "exposure_s" not in m and "auto_iso" not in m for m in missed), missed


def test_a_widget_set_by_its_gphoto2_name_clears_its_missed_put_back_named_as_the_camera_names_it(vcam_dir):
    iso, auto = _Iso("400", ["100", "200", "400", "800"]), _IsoAuto("On")
    widgets = {"iso": iso, "isoauto": auto}

    class Refuses(Emulated):
        """Emulated, its widgets in the tree too (``gphoto2 --list-config``: configure_native walks it), and
        the auto-ISO widget refusing to be set while ``refuse``."""

        refuse = False

        def get_config(self):
            import gphoto2 as gp

            cfg, by_name, real = super().get_config(), self.widgets, self.real.get_config()
            for w in by_name.values():
                w.get_type = lambda: gp.GP_WIDGET_RADIO

            class Tree:
                def get_child_by_name(self, n):
                    return cfg.get_child_by_name(n)

                def count_children(self):
                    return real.count_children() + len(by_name)

                def get_child(self, i):
                    n = real.count_children()
                    return real.get_child(i) if i < n else list(by_name.values())[i - n]
            return Tree()

        def set_single_config(self, name, w):
            if self.refuse and name == "isoauto":
                import gphoto2 as gp

                raise gp.GPhoto2Error(gp.GP_ERROR_NOT_SUPPORTED)
            return super().set_single_config(name, w)

    emu = {}

    def wrap(real):
        emu["cam"] = Refuses(real, widgets, [])
        return emu["cam"]

    import sssi_capture.drivers.gphoto as g
    table = dict(g.WIDGETS)
    g.WIDGETS["auto_iso"] = ("autoiso", "isoauto")  # the table knows both; this camera has the second
    try:
        cam = wrapped_cam(wrap)
        try:
            with cam.settings_restored():
                cam.configure(iso=800)
                assert auto.value == "Off"
                emu["cam"].refuse = True
            emu["cam"].refuse = False
            assert cam.not_put_back() == {"isoauto": "On"}  # the camera's widget name, not the table's 'autoiso'
            cam.configure_native({"isoauto": "On"})  # `sssi config set isoauto=On`: set again, by the user
            assert cam.not_put_back() == {}
        finally:
            cam.close()
    finally:
        g.WIDGETS.clear()
        g.WIDGETS.update(table)
