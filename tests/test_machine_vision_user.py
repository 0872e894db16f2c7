"""A machine-vision lab user's session, each misbehaviour found pinned by a test: settings through a
real daemon on Aravis's in-process Fake camera (units as a lab writes them, the ROI in our names, a
request's own exposure for that exposure only, refusals that change nothing), a GigE camera
(arv-fake-gv-camera-0.8 on loopback) restarted, killed mid-exposure or held by a second daemon, a
camera faster than the stacker, client output piped into `head`, and a missing package."""
import contextlib
from pathlib import Path

import numpy as np
import pytest

from sssi_capture.cli import main as cli_main

from conftest import require_or_skip
from daemon_util import running_daemon

pytestmark = pytest.mark.aravis


def endpoints(ready):
    return ["--connect", ready["command"], "--events", ready["events"]]


@pytest.fixture(scope="module")
def aravis_daemon(tmp_path_factory):
    try:
        import sssi_capture.drivers.aravis  # noqa: F401
    except ImportError as e:
        require_or_skip(str(e))
    with running_daemon(tmp_path_factory.mktemp("mv"), camera="aravis:Fake_1") as (proc, ready, c):
        yield ready, c


def test_micro_seconds_typed_with_the_greek_mu_are_micro_seconds(aravis_daemon, capsys):
    # "μs" (U+03BC, what a Greek keyboard or many fonts' pickers give) and "µs" (U+00B5, the micro
    # sign) look the same; both are micro-seconds. The Greek one was read as seconds (a million times
    # too long), refused here only because 500 s is beyond the camera's range.
    ready, c = aravis_daemon
    ep = endpoints(ready)
    for text in ("500\u03bcs", "500\u00b5s", "500us"):
        assert cli_main(["config", "set", f"exposure_s={text}", *ep]) == 0, capsys.readouterr().err
        assert c.call("get_config")["settings"]["exposure_s"]["value"] == pytest.approx(5e-4), text
        assert cli_main(["config", "set", "exposure_s=10ms", *ep]) == 0
    # interval_s takes the same notation: 25000 μs is 40 fps, not a frame every 25000 s.
    assert cli_main(["config", "set", "interval_s=25000\u03bcs", *ep]) == 0, capsys.readouterr().err
    assert c.call("get_config")["settings"]["interval_s"]["value"] == pytest.approx(0.025, rel=1e-3)


def test_gain_in_decibels_as_written(aravis_daemon, capsys):
    ready, c = aravis_daemon
    ep = endpoints(ready)
    for text, want in (("6dB", 6.0), ("3 dB", 3.0), ("4db", 4.0), ("2", 2.0)):
        assert cli_main(["config", "set", f"gain_db={text}", *ep]) == 0, capsys.readouterr().err
        assert c.call("get_config")["settings"]["gain_db"]["value"] == pytest.approx(want), text
    assert cli_main(["config", "set", "gain=1 dB", *ep]) == 0, capsys.readouterr().err  # the everyday name too
    assert c.call("get_config")["settings"]["gain_db"]["value"] == pytest.approx(1.0)
    capsys.readouterr()
    assert cli_main(["config", "set", "gain_db=loud", *ep]) == 2
    assert "write the gain in dB as 6 or 6dB" in capsys.readouterr().err
    assert cli_main(["config", "set", "gain_db=0", *ep]) == 0


def test_roi_offsets_by_our_names(aravis_daemon, capsys):
    # `config list` offers offset_x and offset_y; setting them said "no setting 'offset_x' ... ours
    # are ..., offset_x, ...".
    ready, c = aravis_daemon
    ep = endpoints(ready)
    offered = c.call("get_config")["settings"]
    assert {"offset_x", "offset_y"} <= set(offered)
    assert cli_main(["config", "set", "width=320", "height=240", "offset_x=64", "offset_y=32", *ep]) == 0, \
        capsys.readouterr().err
    got = c.call("get_config")
    assert (got["settings"]["offset_x"]["value"], got["settings"]["offset_y"]["value"]) == (64, 32)
    assert (got["native"]["OffsetX"]["value"], got["native"]["OffsetY"]["value"]) == (64, 32)
    capsys.readouterr()
    assert cli_main(["config", "set", "offset_x=-3", *ep]) == 2
    assert "offset_x" in capsys.readouterr().err
    assert c.call("get_config")["settings"]["offset_x"]["value"] == 64  # nothing changed
    assert cli_main(["config", "set", "offset_x=0", "offset_y=0", "width=512", "height=512", *ep]) == 0


def test_genicam_features_outside_the_category_tree_are_offered_and_set(aravis_daemon, capsys):
    # `arv-tool-0.8 control GainRaw=5` and `AcquisitionFrameRate=40` work on the Fake, and Aravis itself
    # sets gain_db and interval_s through them, but `sssi config set GainRaw=5` said "camera Fake_1 has
    # no GenICam feature 'GainRaw'", and `config list` did not show them: the Fake's XML leaves its
    # AnalogControl category (GainRaw, GainAuto) and AcquisitionFrameRate out of the Root category.
    ready, c = aravis_daemon
    ep = endpoints(ready)
    native = c.call("get_config")["native"]
    assert {"GainRaw", "GainAuto", "AcquisitionFrameRate"} <= set(native), sorted(native)
    assert "AcquisitionFramePeriod" not in native  # the Custom nodes behind them stay out of the list
    assert cli_main(["config", "set", "GainRaw=5", "AcquisitionFrameRate=40", *ep]) == 0, capsys.readouterr().err
    got = c.call("get_config")
    assert got["settings"]["gain_db"]["value"] == pytest.approx(5.0)
    assert got["settings"]["interval_s"]["value"] == pytest.approx(0.025, rel=1e-3)
    assert got["native"]["GainRaw"]["value"] == 5
    capsys.readouterr()
    assert cli_main(["config", "set", "GainRaw=50", *ep]) == 2  # its range, as for any feature
    assert "GainRaw=50 is out of range: 0 to 10" in capsys.readouterr().err
    assert cli_main(["config", "set", "gain_db=0", "interval_s=0.04", *ep]) == 0


# --------------------------------------------------------------------------- a GigE camera restarted
def _start_gv_camera():
    """arv-fake-gv-camera-0.8 on loopback, once Aravis sees it: (process, device id)."""
    import shutil
    import subprocess
    import time

    from sssi_capture.drivers import aravis

    exe = shutil.which("arv-fake-gv-camera-0.8")
    if exe is None:
        require_or_skip("arv-fake-gv-camera-0.8 not found (apt-get install aravis-tools)")
    proc = subprocess.Popen([exe, "-i", "127.0.0.1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        ids = [c["id"] for c in aravis.list_cameras() if c["protocol"] == "GigEVision"]
        if ids:
            return proc, ids[0]
        time.sleep(0.2)
    proc.kill()
    pytest.fail("the GigE fake camera did not show up on loopback")


class _GvCamera:
    """arv-fake-gv-camera-0.8 for one test, its device id in ``ident``: ``kill()`` and ``start()``
    it again as a power cycle does; killed when the test ends (the ``gv_camera`` fixture)."""

    def __init__(self):
        self.proc, self.ident = _start_gv_camera()

    def kill(self):
        self.proc.kill()
        self.proc.wait(timeout=10)

    def start(self):
        self.proc, _ = _start_gv_camera()

    def power_cycle(self):
        """Killed and started again, and Aravis's heartbeat (1 s) of a driver that held it has found that
        control is lost."""
        import time

        self.kill()
        self.start()
        time.sleep(2.5)


@pytest.fixture
def gv_camera():
    try:
        import sssi_capture.drivers.aravis  # noqa: F401
    except ImportError as e:
        require_or_skip(str(e))
    cam = _GvCamera()
    try:
        yield cam
    finally:
        cam.kill()


@pytest.mark.slow
def test_a_gige_camera_restarted_while_idle_is_taken_back_with_its_settings(tmp_path, capsys, gv_camera):
    # The camera's process killed and started again (a power cycle) while the daemon is idle: the
    # next exposure failed with "Controller privilege required for streaming control" (the new
    # camera does not know us), and the one after it was taken at the camera's defaults (512x512),
    # not at the 320x240 the user had set, without a word.
    import json

    with running_daemon(tmp_path, camera=f"aravis:{gv_camera.ident}") as (proc, ready, c):
        ep = endpoints(ready)
        assert cli_main(["config", "set", "width=320", "height=240", "fps=50", *ep]) == 0
        gv_camera.power_cycle()
        capsys.readouterr()
        assert cli_main(["expose", "--frames", "8", "--name", "after_restart", "--blur-fill", "off", "-q",
                         *ep]) == 0, capsys.readouterr().err
        side = json.loads((tmp_path / "out" / "after_restart.json").read_text())
        assert side["frames_accepted"] == 8 and not side["partial"]
        got = c.call("get_config")["settings"]
        assert (got["width"]["value"], got["height"]["value"]) == (320, 240)
        assert got["interval_s"]["value"] == pytest.approx(0.02, rel=1e-3)
        import tifffile

        assert tifffile.imread(tmp_path / "out" / "after_restart.tiff").shape[:2] == (240, 320)


@pytest.mark.slow
def test_a_second_daemon_on_a_gige_camera_another_controls_names_the_holder(tmp_path, capsys, gv_camera):
    # Two daemons (their own sockets) on one GigE camera: the second could not take control, went on
    # anyway, and said "opening the camera failed: ... [ArvGevSCPSPacketSize] ... write_register
    # timeout"; its `config set` got no reply within the client's 5 s ("is `sssi serve` running?").
    ident = gv_camera.ident
    with running_daemon(tmp_path / "a", camera=f"aravis:{ident}") as (_pa, ready_a, a):
        assert a.call("status")["camera_open"]
        with running_daemon(tmp_path / "b", camera=f"aravis:{ident}") as (_pb, ready_b, b):
            st = b.call("status")
            assert not st["camera_open"] and st["last_error"]["code"] == "camera_unavailable"
            assert "another program controls" in st["last_error"]["message"], st["last_error"]
            capsys.readouterr()
            assert cli_main(["config", "set", "width=320", *endpoints(ready_b)]) == 1
            err = capsys.readouterr().err
            assert "another program controls" in err and "no reply" not in err, err
        # the first daemon still has it and takes an exposure
        assert cli_main(["expose", "--frames", "4", "--name", "first", "--blur-fill", "off", "-q",
                         *endpoints(ready_a)]) == 0, capsys.readouterr().err


@pytest.mark.slow
def test_a_gige_camera_gone_while_idle_is_said_at_its_address(tmp_path, capsys, gv_camera):
    # arv-fake-gv-camera-0.8 killed while the daemon is idle: `sssi expose` took 17 s (Aravis's 2.5 s of
    # GVCP retries per register read, four reads) to say "cannot open Aravis camera Aravis-Fake-GV01:
    # Device 'Aravis-Fake-GV01' not found; cameras seen: none", naming neither the address nor what to
    # check. The driver's own probe (≤ 1 s: test_aravis.py) says it now, and letting go of the camera
    # (5 s more of Aravis's retries) no longer holds up the exposure's end.
    with running_daemon(tmp_path, camera=f"aravis:{gv_camera.ident}") as (proc, ready, c):
        ep = endpoints(ready)
        from sssi_capture.drivers.aravis import gvcp_answers

        assert gvcp_answers("127.0.0.1", 0.3, 3)  # the probe reads a register of a live camera another controls
        gv_camera.kill()
        capsys.readouterr()
        assert cli_main(["expose", "--frames", "3", "--name", "gone", "--blur-fill", "off", "-q", *ep]) == 1
        err = capsys.readouterr().err
        assert f"{gv_camera.ident} at 127.0.0.1 does not answer" in err and "UDP port 3956" in err, err
        assert cli_main(["config", "list", *ep]) == 1  # opened again: not found, and what to check
        err = capsys.readouterr().err
        assert gv_camera.ident in err and "powered" in err and "UDP port 3956" in err, err


# --------------------------------------------------------------------------- a camera faster than the stacker
@pytest.mark.slow
def test_expose_says_frames_were_dropped_by_the_ring_not_that_fewer_came(tmp_path, capsys):
    # ring_policy drop_oldest and a camera faster than the stacker: `sssi expose` ended with
    # "134 of 134 frames stacked (partial: fewer frames came than were asked for)", when all 300 came
    # and 166 were dropped because the stacker fell behind.
    import json

    cfg = {"fake": {"sim": {"width": 1280, "height": 960, "sprite": True, "exposure_s": 0.01, "interval_s": 0.02},
                    "realtime": False, "prerender": 8},
           "ring_capacity": 2, "ring_policy": "drop_oldest", "preview_interval_s": 0}
    with running_daemon(tmp_path, cfg) as (proc, ready, c):
        capsys.readouterr()
        rc = cli_main(["expose", "--frames", "120", "--name", "flood", "--blur-fill", "off", "-q", *endpoints(ready)])
        err = capsys.readouterr().err
    side = json.loads((tmp_path / "out" / "flood.json").read_text())
    ring = side["dropped"]["ring"]
    assert ring > 0, "the camera outran the stacker, so frames must have been dropped"
    assert rc == 0 and side["partial"]
    last = err.strip().splitlines()[-1]
    assert "fewer frames came" not in last, last
    assert (f"{side['frames_accepted']} of 120 frames stacked" in last
            and f"{ring} dropped: the stacker fell behind" in last), last


@pytest.mark.slow
def test_a_gige_camera_killed_mid_exposure_ends_it_as_disconnected_and_comes_back(tmp_path, capsys, gv_camera):
    # arv-fake-gv-camera-0.8 killed mid-burst: what was stacked is written, marked partial, and the
    # exposure ends as the camera lost (the driver says so after stall_limit_s = 5 s). It ended as
    # "stall" at the daemon's frame_timeout_s (10 s) instead: the driver, having found the camera gone,
    # still sent it AcquisitionStop (2.9 s of GVCP retries) before the ring was closed.
    import json
    import time

    with running_daemon(tmp_path, camera=f"aravis:{gv_camera.ident}") as (proc, ready, c):
        ep = endpoints(ready)
        assert cli_main(["config", "set", "width=320", "height=240", "fps=30", *ep]) == 0
        from daemon_util import collect_until, start_exposure

        mid = start_exposure(c, n_frames=600, name="killed", blur_fill="off")
        seen = 0
        deadline = time.monotonic() + 20
        while seen < 10 and time.monotonic() < deadline:
            seen += sum(ev["type"] == "frame_captured" for ev, _ in c.events(timeout_s=0.3) if ev.get("id") == mid)
        gv_camera.kill()
        collect_until(c, mid, timeout_s=30)
        side = json.loads((tmp_path / "out" / "killed.json").read_text())
        assert side["partial"] and side["frames_accepted"] >= 10
        assert side["stop_reason"] == "disconnected", (side["stop_reason"], side["errors"])
        gv_camera.start()
        capsys.readouterr()
        assert cli_main(["expose", "--frames", "5", "--name", "back", "--blur-fill", "off", "-q", *ep]) == 0, \
            capsys.readouterr().err
        import tifffile

        assert tifffile.imread(tmp_path / "out" / "back.tiff").shape[:2] == (240, 320)  # settings set again


def test_genicam_exposure_time_with_a_unit_names_its_unit_and_ours(aravis_daemon, capsys):
    # `ExposureTime=10ms` said "ExposureTime takes a number from 10 to 1e+07, got '10ms'": not that the
    # number is in microseconds (SFNC), nor that exposure_s takes 10ms as written.
    ready, c = aravis_daemon
    ep = endpoints(ready)
    before = c.call("get_config")["settings"]["exposure_s"]["value"]
    capsys.readouterr()
    assert cli_main(["config", "set", "ExposureTime=10ms", *ep]) == 2
    err = capsys.readouterr().err
    assert "microseconds" in err and "exposure_s=10ms" in err, err
    assert c.call("get_config")["settings"]["exposure_s"]["value"] == before  # nothing changed


# --------------------------------------------------------------------------- a missing package
_SHIM = '''
import os, sys
_blocked = set(os.environ.get("SSSI_TEST_HIDE", "").split(","))
class _Hide:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in _blocked:
            raise ImportError(f"No module named {name!r}")
sys.meta_path.insert(0, _Hide())
'''


def _serve_hiding(tmp_path, hide: str, camera: str = "fake"):
    """`sssi serve` with the packages in ``hide`` made unimportable (a sitecustomize on PYTHONPATH)."""
    import os
    import subprocess
    import sys
    import tempfile

    from daemon_util import write_toml

    shim = tmp_path / "shim"
    shim.mkdir(exist_ok=True)
    (shim / "sitecustomize.py").write_text(_SHIM)
    rt = tempfile.mkdtemp(prefix="sssi-t-", dir="/tmp")
    conf = tmp_path / "sssi.toml"
    write_toml(conf, {"output_dir": str(tmp_path / "out"), "runtime_dir": rt})
    env = {**os.environ, "SSSI_TEST_HIDE": hide,
           "PYTHONPATH": os.pathsep.join([str(shim), *filter(None, [os.environ.get("PYTHONPATH")])])}
    return subprocess.Popen([sys.executable, "-m", "sssi_capture.cli", "serve", "--config", str(conf), "--camera", camera],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def test_without_exiv2_the_daemon_does_not_start_and_names_the_install(tmp_path):
    # python-exiv2 hidden: the daemon started, took every exposure and then failed to write each
    # result ("writing the result failed: ImportError: No module named 'exiv2'"): the frames were lost.
    proc = _serve_hiding(tmp_path, "exiv2")
    try:
        first = proc.stdout.readline()  # the ready line, or nothing once it exits
        if '"ready"' in first:
            proc.terminate()
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert '"ready"' not in first, "the daemon started without exiv2"
    assert proc.returncode == 2 and "pip install exiv2" in err, err


def _camera_at_its_own(ep, capsys) -> None:
    """The camera's own settings, which an exposure's own exposure and interval must leave alone."""
    assert cli_main(["config", "set", "exposure_s=10ms", "interval_s=0.04", *ep]) == 0
    capsys.readouterr()


def _camera_still_at_its_own(c) -> None:
    got = c.call("get_config")["settings"]
    assert got["exposure_s"]["value"] == pytest.approx(0.01) and got["interval_s"]["value"] == pytest.approx(0.04)


def test_an_expose_request_the_camera_refuses_changes_none_of_its_settings(aravis_daemon, capsys):
    # --exposure-s 0.02 --interval-s 12 (beyond the Fake's 10 s): the exposure was refused for its
    # interval, but the camera's exposure had already been set to 0.02 s.
    ready, c = aravis_daemon
    ep = endpoints(ready)
    _camera_at_its_own(ep, capsys)
    assert cli_main(["expose", "--frames", "3", "--exposure-s", "0.02", "--interval-s", "12", "--name", "refused",
                     "-q", *ep]) != 0
    assert "--interval-s 12.0 out of range" in capsys.readouterr().err
    _camera_still_at_its_own(c)


def test_an_exposures_own_exposure_and_interval_are_for_it_only(aravis_daemon, capsys):
    # `sssi expose --exposure-s 0.02 --interval-s 0.03` left the camera at 20 ms and 33 fps for every
    # exposure after it (and for `config list`), finished or aborted; the simulated camera keeps them
    # to the burst, as asked.
    import time

    from daemon_util import collect_until, start_exposure

    ready, c = aravis_daemon
    ep = endpoints(ready)
    _camera_at_its_own(ep, capsys)
    assert cli_main(["expose", "--frames", "3", "--exposure-s", "0.02", "--interval-s", "0.03", "--name", "own",
                     "--blur-fill", "off", "-q", *ep]) == 0, capsys.readouterr().err
    _camera_still_at_its_own(c)
    import json

    side = json.loads((Path(ready["output_dir"]) / "own.json").read_text())
    assert side["frames"][0]["exposure_s"] == pytest.approx(0.02)  # the burst itself ran at what it asked
    # aborted mid-burst: the same
    mid = start_exposure(c, n_frames=500, exposure_s=0.02, interval_s=0.03, name="own_aborted", blur_fill="off")
    time.sleep(0.5)
    c.call("abort")
    collect_until(c, mid, timeout_s=30)
    _camera_still_at_its_own(c)


def test_an_expose_request_the_camera_refuses_is_bad_usage_said_plainly(aravis_daemon, capsys):
    # `sssi expose --exposure-s 20` (the Fake goes to 10 s) exited 1 with "no frame was accepted, so
    # there is nothing to write: exposure_s=20.0 out of range [1e-05, 10.0] (stage_failed)", after a
    # "blur fill" stage line for a fill that never ran; a value the camera does not offer is bad usage (2).
    ready, c = aravis_daemon
    capsys.readouterr()
    rc = cli_main(["expose", "--frames", "3", "--exposure-s", "20", "--name", "too_long", *endpoints(ready)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "--exposure-s 20.0 out of range [1e-05, 10.0]" in err and "no frame was accepted" not in err, err
    assert "blur fill" not in err, err
    assert not (Path(ready["output_dir"]) / "too_long.json").exists()


def test_output_piped_into_a_reader_that_stops_early_is_no_traceback(aravis_daemon):
    # `sssi config list | head -1`, `sssi status | head -1`: a BrokenPipeError traceback.
    import subprocess
    import sys

    ready, _c = aravis_daemon
    for cmd in (["config", "list"], ["status"], ["cameras"]):
        proc = subprocess.Popen([sys.executable, "-m", "sssi_capture.cli", *cmd, *endpoints(ready)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        proc.stdout.close()  # the reader is gone before the first line: every write gets EPIPE
        err = proc.stderr.read()
        proc.wait(timeout=30)
        proc.stderr.close()
        assert "Traceback" not in err and "BrokenPipeError" not in err, (cmd, err)
        assert proc.returncode == 141, (cmd, proc.returncode, err)  # as a tool killed by SIGPIPE


# --------------------------------------------------------------------------- a small ROI over GigE
@pytest.mark.slow
def test_a_small_roi_over_gige_loses_no_frames(gv_camera):
    # A 64x48 ROI (3 packets a frame) from arv-fake-gv-camera-0.8 at 50 fps: most frames came as
    # "missing-packets" (1 to 8 of 18 whole; then "no frame for 5 s; cable or network down?"). The
    # stream's socket buffer was sized to one payload (Aravis's AUTO: 3 KB), and the kernel charges each
    # datagram far more than its bytes, so the second frame's packets found the buffer full.
    from sssi_capture.drivers.aravis import AravisCamera

    cam = AravisCamera(gv_camera.ident)
    with cam:
        cam.configure(width=64, height=48, pixel_format="Mono8", interval_s=0.02)
        frames = list(cam.frames(n_frames=20))
        reasons = dict(cam.stats.dropped_reasons)
    assert len(frames) == 20 and reasons == {}, reasons
    assert frames[0].pixels.shape == (48, 64)


# --------------------------------------------------------------------------- a software-triggered burst
@pytest.mark.slow
@contextlib.contextmanager
def _triggered_gige(gv_camera, source, interval_s):
    """The fake GigE camera opened at 64x48 Mono8, its frame start triggered by ``source`` (Software, Line0)."""
    from sssi_capture.drivers.aravis import AravisCamera

    cam = AravisCamera(gv_camera.ident, stall_limit_s=1.5)
    with cam:
        cam.configure(width=64, height=48, pixel_format="Mono8", interval_s=interval_s)
        cam.configure_native({"TriggerSelector": "FrameStart", "TriggerMode": "On", "TriggerSource": source})
        yield cam


def test_a_software_triggered_gige_camera_is_triggered_once_a_frame(gv_camera):
    # TriggerMode=On, TriggerSource=Software: arv-fake-gv-camera-0.8 sends a frame only when told
    # (TriggerSoftware), as a real camera does, and a burst waited for frames that never came until the
    # stall limit said the camera was lost. The driver now triggers each frame, one frame period apart.
    with _triggered_gige(gv_camera, "Software", interval_s=0.1) as cam:
        frames = list(cam.frames(n_frames=9))
        assert cam.stats.dropped == 0
        assert cam.cam.get_device().get_string_feature_value("TriggerMode") == "On"  # the user's setting kept
    assert [f.seq for f in frames] == list(range(9))
    # Triggered at the frame period (0.1 s), not as fast as they come (the fake's 40 ms tick); it answers
    # a trigger at its next tick, so single gaps vary by a tick (the first was 14 ms once in CI, the first
    # trigger's frame late by one) and only their mean is the period.
    gaps = np.diff([f.t_start_s for f in frames])
    assert gaps.mean() == pytest.approx(0.1, abs=0.02), gaps
    assert all(f.metadata["trigger"] == "software" for f in frames)


@pytest.mark.slow
def test_a_camera_waiting_for_a_hardware_trigger_says_so_not_that_the_cable_is_down(gv_camera):
    # TriggerMode=On, TriggerSource=Line0 and nothing on the line: the burst ended "no frame from
    # Aravis-Fake-GV01 for 1.5 s; cable or network down?" as a lost camera, when it was waiting for its
    # trigger as told.
    from sssi_capture.drivers.base import CameraDisconnected, CameraError

    with _triggered_gige(gv_camera, "Line0", interval_s=0.05) as cam:
        with pytest.raises(CameraError) as e:
            list(cam.frames(n_frames=3))
    assert not isinstance(e.value, CameraDisconnected)  # the camera is there: not lost, not to be re-opened
    msg = str(e.value)
    assert "waits for a trigger on Line0" in msg and "TriggerMode=Off" in msg and "cable" not in msg, msg


@pytest.mark.slow
def test_a_software_triggered_gige_camera_killed_mid_burst_is_a_lost_camera(gv_camera):
    # The camera gone mid-burst: the next TriggerSoftware went unanswered (2.5 s of Aravis retries) and the
    # burst ended as "camera Aravis-Fake-GV01 refused TriggerSoftware ...; set TriggerMode=Off", a camera
    # error telling the user to change a setting, instead of a lost camera (which the daemon re-opens).
    from sssi_capture.drivers.base import CameraDisconnected

    with _triggered_gige(gv_camera, "Software", interval_s=0.05) as cam:
        got = []
        with pytest.raises(CameraDisconnected) as e:
            for fr in cam.frames(n_frames=200):
                got.append(fr)
                if len(got) == 3:
                    gv_camera.kill()
    assert len(got) >= 3
    assert f"{gv_camera.ident} at 127.0.0.1 does not answer" in str(e.value), e.value
