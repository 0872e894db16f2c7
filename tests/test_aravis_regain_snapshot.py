"""A GigE camera that restarted (power cycle) while idle, then a burst at its own exposure: the burst's
snapshot of the camera's own settings (what is put back after it) was read before the driver took the camera
back and set again what the user had set (``_regain_control``), so it read the restarted camera's defaults
and put those back after the burst, over the user's settings. On arv-fake-gv-camera-0.8, killed and started
again."""

import pytest

from test_machine_vision_user import gv_camera  # noqa: F401 (a fixture)

pytestmark = pytest.mark.aravis


@pytest.mark.slow
def test_a_burst_after_a_restart_puts_back_the_users_settings_not_the_cameras_defaults(gv_camera):
    from sssi_capture.drivers.aravis import AravisCamera

    cam = AravisCamera(gv_camera.ident)
    cam.open()
    try:
        default_exposure_s = cam.settings()["exposure_s"].value
        cam.configure(width=64, height=48, exposure_s=0.004, interval_s=0.05)  # the user's
        assert default_exposure_s != pytest.approx(0.004)
        gv_camera.power_cycle()
        got = list(cam.frames(n_frames=3, exposure_s=0.02))  # the burst's own exposure
        assert len(got) == 3 and got[0].pixels.shape == (48, 64)  # taken back with the user's settings
        assert [f.exposure_s for f in got] == pytest.approx([0.02] * 3, rel=1e-3)
        st = cam.settings()
        assert st["exposure_s"].value == pytest.approx(0.004, rel=1e-3)  # the user's, put back
        assert st["interval_s"].value == pytest.approx(0.05, rel=1e-3)
        assert cam.not_put_back() == {}
    finally:
        cam.close()
