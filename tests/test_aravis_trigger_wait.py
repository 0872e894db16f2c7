"""A GenICam camera triggered by a line (TriggerMode=On, TriggerSource=Line0) waits for its trigger as long as
the user says (``trigger_wait_s``; 0: without limit), and ``sssi status`` says that it waits for one. It was
waited for only as long as the 5 s no-frame limit (and the exposure's 10 s stall limit), so a trigger that
came after 6 s found a "lost camera". On arv-fake-gv-camera-0.8 over loopback: it has no line, so the line's
pulse is played by its software trigger (TriggerSource switched to Software, then TriggerSoftware, on the
driver's own connection: one controller), which the burst, waiting on Line0, does not send itself."""
import time

import pytest

from sssi_capture.cli import main as cli_main

from daemon_util import collect_until, running_daemon, start_exposure
from test_drivers import BurstThread
from test_machine_vision_user import _triggered_gige, endpoints, gv_camera  # noqa: F401 (a fixture)

pytestmark = pytest.mark.aravis


def _fire_line(cam) -> None:
    cam.cam.get_device().set_string_feature_value("TriggerSource", "Software")
    cam.cam.software_trigger()


@pytest.mark.slow
def test_a_line_trigger_that_comes_after_the_no_frame_limit_is_waited_for_when_told(gv_camera):
    with _triggered_gige(gv_camera, "Line0", interval_s=0.05) as cam:  # its no-frame limit: 1.5 s
        cam.configure(trigger_wait_s=0)
        assert cam.settings()["trigger_wait_s"].value == 0
        th = BurstThread(cam.frames(n_frames=1))
        time.sleep(4.0)  # past twice the no-frame limit
        assert th.is_alive(), th.error
        w = cam.waiting_for()
        assert w["trigger_source"] == "Line0" and w["limit_s"] is None and w["waited_s"] >= 3, w
        _fire_line(cam)
        th.join(timeout=20)  # a hang guard
        assert not th.is_alive() and th.error is None and len(th.frames) == 1, th.error
        assert cam.waiting_for() is None


@pytest.mark.slow
def test_a_camera_gone_while_it_waits_without_limit_is_a_lost_camera(gv_camera):
    from sssi_capture.drivers.base import CameraDisconnected

    with _triggered_gige(gv_camera, "Line0", interval_s=0.05) as cam:
        cam.configure(trigger_wait_s=0)
        th = BurstThread(cam.frames(n_frames=1))
        time.sleep(0.5)
        gv_camera.kill()
        th.join(timeout=30)  # a hang guard
        assert not th.is_alive()
    assert isinstance(th.error, CameraDisconnected), th.error
    assert "does not answer" in str(th.error), th.error


@pytest.mark.slow
def test_a_line_trigger_wait_that_runs_out_names_its_setting(gv_camera):
    from sssi_capture.drivers.base import CameraDisconnected, CameraError

    with _triggered_gige(gv_camera, "Line0", interval_s=0.05) as cam:
        cam.configure(trigger_wait_s=2.5)
        with pytest.raises(CameraError) as e:
            list(cam.frames(n_frames=1))
    assert not isinstance(e.value, CameraDisconnected)
    assert "waits for a trigger on Line0" in str(e.value) and "trigger_wait_s=2.5" in str(e.value), e.value


@pytest.mark.slow
def test_status_says_an_exposure_waits_for_its_trigger_past_the_stall_limit(tmp_path, capsys, gv_camera):
    with running_daemon(tmp_path, camera=f"aravis:{gv_camera.ident}", config={"frame_timeout_s": 2.0}) as (p, ready, c):
        ep = endpoints(ready)
        assert cli_main(["config", "set", "width=64", "height=48", "TriggerSelector=FrameStart", "TriggerMode=On",
                         "TriggerSource=Line0", "trigger_wait_s=0", *ep]) == 0
        mid = start_exposure(c, n_frames=2, name="triggered", blur_fill="off")
        time.sleep(7.0)  # past the driver's 5 s no-frame limit and the exposure's 2 s stall limit
        capsys.readouterr()
        assert cli_main(["status", *ep]) == 0
        out = capsys.readouterr().out
        assert out.startswith("exposing") and "waits for a trigger on Line0 (TriggerMode=On)" in out, out
        assert "without limit (trigger_wait_s=0): " in out and " s so far" in out, out
        assert cli_main(["abort", *ep]) == 0
        final = collect_until(c, mid, timeout_s=30)[-1][0]  # aborted before any frame: nothing to write
        assert final["type"] == "error" and final["data"]["code"] == "no_frames", final


@pytest.mark.slow
def test_expose_says_the_camera_waits_for_its_trigger(tmp_path, capsys, gv_camera):
    # `sssi expose` on a line-triggered camera said nothing while it waited (minutes, for a lab's trigger): the
    # user could not tell a wait from a hang. It says, once, that the camera waits for a trigger on Line0.
    import threading

    with running_daemon(tmp_path, camera=f"aravis:{gv_camera.ident}") as (p, ready, c):
        ep = endpoints(ready)
        assert cli_main(["config", "set", "width=64", "height=48", "TriggerSelector=FrameStart", "TriggerMode=On",
                         "TriggerSource=Line0", "trigger_wait_s=0", *ep]) == 0
        capsys.readouterr()
        rc = []
        th = threading.Thread(target=lambda: rc.append(cli_main(["expose", "--frames", "2", "--name", "waits",
                                                                "--blur-fill", "off", *ep])), daemon=True)
        th.start()
        err, deadline = "", time.monotonic() + 30  # a hang guard
        while "waits for a trigger" not in err and time.monotonic() < deadline and th.is_alive():
            time.sleep(0.2)
            err += capsys.readouterr().err
        assert "the camera waits for a trigger on Line0 (TriggerMode=On), without limit (trigger_wait_s=0)" in err, err
        assert cli_main(["abort", *ep]) == 0
        th.join(timeout=30)
        assert not th.is_alive() and rc == [1]
