"""A put-back still pending (an earlier burst lost its camera) when a GigE camera that restarted is opened
again by the next burst (``_regain_control`` -> ``open`` -> ``_put_back_pending``): the pending values were
set under the running burst, so its frames were taken at other settings than the camera had when the burst
began. The camera is now taken back before the burst reads its own settings (its snapshot) and begins, so the
pending values are put back then, before the burst, and its frames are taken at them. On arv-fake-gv-camera-0.8
(killed and started again as a power cycle); one GVCP probe is made to go unanswered, as a lost reply is, so
that the put-back tried first as the burst begins is deferred to when the camera is taken back."""

import pytest

from test_machine_vision_user import gv_camera  # noqa: F401 (a fixture)
from test_put_back import _lost_after

pytestmark = pytest.mark.aravis


@pytest.mark.slow
def test_a_pending_put_back_is_made_as_the_restarted_camera_is_taken_back_before_the_burst(gv_camera):
    from sssi_capture.drivers.aravis import AravisCamera
    from sssi_capture.drivers.base import CameraDisconnected

    cam = AravisCamera(gv_camera.ident)
    cam.open()
    try:
        cam.configure(width=64, height=48, exposure_s=0.01, interval_s=0.04)  # the camera's own
        _lost_after(cam, 2)
        with pytest.raises(CameraDisconnected):
            list(cam.frames(n_frames=10, exposure_s=0.02))  # its 0.01 s could not be put back: pending
        del cam._raw_frames
        gv_camera.power_cycle()
        real, lost = cam._gvcp_answers, [True]

        def probe():  # one reply lost: the put-back tried as the burst begins is deferred again
            if lost:
                lost.pop()
                return False
            return real()
        cam._gvcp_answers = probe
        got = list(cam.frames(n_frames=3))  # nothing asked: the camera as it is (opened again with what was set)
        assert not lost, "the GVCP probe was not asked"
        assert len(got) == 3
        # the camera's own 0.01 s, put back as it was taken back, before the burst began: not under it
        assert [f.exposure_s for f in got] == pytest.approx([0.01] * 3, rel=1e-3), [f.exposure_s for f in got]
        assert cam.settings()["exposure_s"].value == pytest.approx(0.01, rel=1e-3)
        assert cam.not_put_back() == {}
    finally:
        cam.close()
