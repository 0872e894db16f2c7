"""The Aravis driver on Aravis's own fakes: the in-process Fake interface, and a GigE Vision
fake camera process over loopback (arv-fake-gv-camera-0.8). Real GenICam stacks, no mocks."""
import shutil
import subprocess
import time

import numpy as np
import pytest

from conftest import require_or_skip
from test_drivers import BurstThread, interrupt_and_join

pytestmark = pytest.mark.aravis


@pytest.fixture(scope="module")
def aravis():
    try:
        from sssi_capture.drivers import aravis as mod
    except ImportError as e:
        require_or_skip(str(e))
    return mod


def test_missing_dependency_message_names_the_install(monkeypatch):
    import builtins
    import importlib
    import sys

    real_import = builtins.__import__

    def fake_import(name, *a, **k):
        if name == "gi" or name.startswith("gi."):
            raise ImportError("No module named 'gi'")
        return real_import(name, *a, **k)

    monkeypatch.delitem(sys.modules, "sssi_capture.drivers.aravis", raising=False)
    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(ImportError, match=r"pygobject<3.51"):
        importlib.import_module("sssi_capture.drivers.aravis")
    monkeypatch.undo()
    sys.modules.pop("sssi_capture.drivers.aravis", None)


def test_fake_settings_round_trip(aravis):
    cam = aravis.AravisCamera("Fake_1")
    with cam:
        st = cam.settings()
        assert {"exposure_s", "gain_db", "pixel_format", "width", "height", "interval_s"} <= set(st)
        assert st["exposure_s"].min > 0 and "Mono16" in st["pixel_format"].choices
        cam.configure(exposure_s=0.0025, gain_db=3.0, pixel_format="Mono16", width=320, height=240, interval_s=0.01)
        st = cam.settings()
        assert st["exposure_s"].value == pytest.approx(0.0025)  # 2500 us on the wire
        assert st["gain_db"].value == pytest.approx(3.0)
        assert st["pixel_format"].value == "Mono16" and (st["width"].value, st["height"].value) == (320, 240)
        assert st["interval_s"].value == pytest.approx(0.01, rel=1e-3)
        fr = next(iter(cam.frames(n_frames=1)))
        assert fr.pixels.shape == (240, 320) and fr.pixels.dtype == np.uint16
        from sssi_capture.drivers.base import UnsupportedSetting

        with pytest.raises(UnsupportedSetting):
            cam.configure(exposure_s=1e4)  # beyond the camera's range: refused before it reaches the camera


def test_fake_burst_stacked_end_to_end(aravis, tmp_path):
    from sssi_capture.capture import ExposureRequest, run_exposure

    cam = aravis.AravisCamera("Fake_1")
    with cam:
        # 50 fps: this checks the path end to end; how fast it can go is bench/bench_aravis.py's job
        # (at 200 fps a busy CI machine may drop a frame, correctly counted, but then the ramp
        # check below is off by one).
        cam.configure(width=640, height=480, pixel_format="Mono8", interval_s=1 / 50)
        out = run_exposure(cam, ExposureRequest(n_frames=24, name="mv", blur_fill="off"), tmp_path)
    s = out.summary
    assert s["frames_accepted"] == 24 and s["dropped"]["camera"] == 0
    import json

    side = json.loads(open(out.paths["sidecar"]).read())
    # The fake's diagonal ramp (value = x + y + frame) moves one grey level per frame. Along the
    # ramp only tx + ty is observable (the aperture problem), and registration gets it exactly.
    for f in side["frames"]:
        m = np.array(f["matrix"])
        assert m[0, 2] + m[1, 2] == pytest.approx(-f["seq"], abs=0.1), f
    assert side["frames"][5]["t_start_s"] == pytest.approx(5 / 50, rel=0.05)
    # The frames carry no make or model: the result takes the camera's own (GenICam DeviceVendorName,
    # DeviceModelName), as other tools read them.
    import tifffile

    with tifffile.TiffFile(out.paths["tiff"]) as t:
        tags = t.pages[0].tags
        assert tags["Make"].value == "Aravis" and tags["Model"].value == "Fake"


@pytest.fixture(scope="module")
def gv_camera(aravis):
    exe = shutil.which("arv-fake-gv-camera-0.8")
    if exe is None:
        require_or_skip("arv-fake-gv-camera-0.8 not found (apt-get install aravis-tools)")
    proc = subprocess.Popen([exe, "-i", "127.0.0.1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            ids = [c["id"] for c in aravis.list_cameras() if c["protocol"] == "GigEVision"]
            if ids:
                break
            time.sleep(0.2)
        else:
            pytest.fail("the GigE fake camera did not show up on loopback")
        yield ids[0]
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.slow
def test_gige_fake_over_loopback_settings_and_burst(aravis, gv_camera, tmp_path):
    from sssi_capture.capture import ExposureRequest, run_exposure

    cam = aravis.AravisCamera(gv_camera)
    with cam:
        assert cam.cam.gv_get_packet_size() == 1400  # loopback: no jumbo frames
        cam.configure(width=640, height=480, pixel_format="Mono8", interval_s=1 / 60, exposure_s=0.004)
        assert cam.settings()["exposure_s"].value == pytest.approx(0.004)
        out = run_exposure(cam, ExposureRequest(n_frames=20, name="gige", blur_fill="off"), tmp_path)
    assert out.summary["frames_accepted"] == 20


@pytest.mark.slow
def test_gige_dropped_frames_are_counted_exactly(aravis, gv_camera):
    """Two buffers and a slow consumer: the camera keeps sending, frames are lost, and every
    lost frame is counted (frame-id gaps), none passed on."""
    cam = aravis.AravisCamera(gv_camera, n_buffers=2)
    with cam:
        cam.configure(width=1280, height=720, pixel_format="Mono8", interval_s=1 / 30)
        ids = []
        for fr in cam.frames(n_frames=12):
            ids.append(fr.metadata["frame_id"])
            time.sleep(0.1)
    assert [f for f in ids] == sorted(ids)
    missing = (ids[-1] - ids[0] + 1) - len(ids)
    assert missing > 0
    assert cam.stats.dropped == missing
    assert cam.stats.captured == 12


def fake_at(aravis, interval_s, **kw):
    cam = aravis.AravisCamera("Fake_1", **kw)
    cam.open()
    cam.configure(width=64, height=48, pixel_format="Mono8", interval_s=interval_s)
    return cam


def test_interrupt_ends_a_burst_waiting_for_a_frame(aravis):
    # No buffer in the pool: the fake's frames have nowhere to land, so the driver waits for a
    # buffer that never comes, as for a camera gone quiet. (A slow frame rate would make it wait
    # too, but the fake's stream thread sleeps whole frame times and releasing the stream
    # waits for it to wake, so the test would be as slow as the wait.)
    cam = fake_at(aravis, 0.02, n_buffers=0, stall_limit_s=60)
    try:
        th = BurstThread(cam.frames(n_frames=3))
        time.sleep(0.3)  # into the wait (an earlier interrupt would end the burst too)
        interrupt_and_join(cam, th)
    finally:
        cam.close()
    assert th.frames == []


@pytest.mark.parametrize("ending", ["closed early", "error mid-frame"])
def test_buffers_go_back_to_the_stream_however_the_burst_ends(aravis, monkeypatch, ending):
    cam = fake_at(aravis, 1.0, n_buffers=4)  # one frame at once, the next a second later
    streams = []
    make = cam._create_stream
    monkeypatch.setattr(cam, "_create_stream", lambda: streams.append(make()) or streams[-1])
    try:
        if ending == "closed early":
            burst = cam.frames(n_frames=3)
            next(burst)  # the consumer has the frame; its buffer is still out
            burst.close()
        else:
            def broken(buf):
                raise RuntimeError("decoder bug")

            monkeypatch.setattr(cam, "_to_frame", broken)
            with pytest.raises(RuntimeError, match="decoder bug"):
                list(cam.frames(n_frames=3))
        n_input, n_output = streams[0].get_n_buffers()
    finally:
        cam.close()
    assert (n_input, n_output) == (4, 0)  # the one frame came and its buffer was pushed back


def test_frame_id_gap_wraps_like_gige_block_ids(aravis):
    g = aravis.frame_id_gap
    assert g(10, 11) == 0 and g(10, 14) == 3
    assert g(0xFFFF, 1) == 0  # 65535 -> 1: block id 0 is never used
    assert g(0xFFFE, 2) == 2


def test_a_slow_frame_rate_is_not_a_lost_camera(aravis):
    # A frame every second with stall_limit_s = 0.5 (as a frame every 6 s with the default 5 s: long
    # exposures under a microscope): "no frame from Fake_1 for 0.5 s; cable or network down?".
    cam = fake_at(aravis, 1.0, stall_limit_s=0.5)
    try:
        frames = list(cam.frames(n_frames=2))
    finally:
        cam.close()
    assert [f.seq for f in frames] == [0, 1]
    assert frames[1].t_start_s == pytest.approx(1.0, abs=0.1)


def test_an_exposure_longer_than_the_frame_period_is_refused_with_the_numbers(aravis):
    # The Fake took ExposureTime = 0.1 s at 50 fps and read both back as set, yet its frames still came
    # every 0.02 s (their timestamps): no camera exposes 0.1 s in a 0.02 s frame. The sidecar then
    # counted 0.1 s per frame (a synthetic shutter five times too long) and the blur fill was told of no
    # gaps. Refused now, naming both ways out, and nothing is changed.
    from sssi_capture.drivers.base import UnsupportedSetting

    cam = fake_at(aravis, 0.02)
    try:
        cam.configure(exposure_s=0.01)
        with pytest.raises(UnsupportedSetting, match=r"lower the exposure to ≤ 0\.02 s or the frame rate to ≤ 10 fps"):
            cam.configure(exposure_s=0.1)
        st = cam.settings()
        assert st["exposure_s"].value == pytest.approx(0.01) and st["interval_s"].value == pytest.approx(0.02)
        with pytest.raises(UnsupportedSetting, match=r"frame rate to ≤ 20 fps"):
            cam.configure(interval_s=0.01, exposure_s=0.05)  # both at once: judged together
        cam.configure(exposure_s=0.1, interval_s=0.1)  # both at once, fitting: fine
        cam.configure(interval_s=0.02, exposure_s=0.02)
        # Set by the camera's own names (as arv-tool-0.8 control does): refused too, and nothing changed.
        with pytest.raises(UnsupportedSetting, match=r"lower the exposure to ≤ 0\.02 s or the frame rate to ≤ 10 fps"):
            cam.configure_native({"ExposureTime": "100000"})
        with pytest.raises(UnsupportedSetting, match=r"lower the exposure to ≤ 0\.01 s or the frame rate to ≤ 50 fps"):
            cam.configure_native({"AcquisitionFrameRate": "100"})
        st = cam.settings()
        assert st["exposure_s"].value == pytest.approx(0.02) and st["interval_s"].value == pytest.approx(0.02)
        # ... and a camera set so behind our back (another program) is refused at the burst's start.
        cam.cam.set_exposure_time(100000)
        with pytest.raises(UnsupportedSetting, match=r"lower the exposure to ≤ 0\.02 s or the frame rate to ≤ 10 fps"):
            list(cam.frames(n_frames=2))
        # A burst's own exposure too (expose --exposure-s): refused, and the camera's own left alone.
        cam.configure_native({"ExposureTime": "10000"})
        with pytest.raises(UnsupportedSetting, match=r"≤ 0\.02 s"):
            list(cam.frames(n_frames=2, exposure_s=0.05))
        assert cam.settings()["exposure_s"].value == pytest.approx(0.01)
    finally:
        cam.close()


def test_a_dead_gige_camera_is_found_out_by_one_short_probe(aravis):
    # A GigE camera that stopped answering cost 2.5 s of Aravis's GVCP retries (5 × 500 ms, fixed
    # in libaravis 0.8) per register read, and settings() read four before failing: `sssi expose` took
    # 17 s to say "Device 'Aravis-Fake-GV01' not found". One probe of our own now answers first.
    # (No time is asserted: the probe's budget is, and what the message names.)
    assert aravis.AravisCamera.probe_tries * aravis.AravisCamera.probe_timeout_s <= 1.0
    assert aravis.AravisCamera.probe_tries >= 2  # one lost datagram is not a dead camera
    from sssi_capture.drivers.base import CameraError

    cam = aravis.AravisCamera("127.0.0.9")  # an address nothing answers on
    with pytest.raises(CameraError) as e:
        cam.open()
    msg = str(e.value)
    assert "127.0.0.9 does not answer" in msg and "power" in msg and "UDP port 3956" in msg, msg
    assert not cam.is_open



def test_an_roi_past_the_sensors_edge_is_refused_with_the_numbers(aravis):
    # offset_x=100 with width=2048 on the Fake's 2048-px sensor was taken (OffsetX 100, Width 2048: a
    # region ending at 2148), and frames came at that size as if the sensor were wider; a real camera
    # refuses it (OffsetX ≤ SensorWidth - Width). Refused now before anything is set, with both ways out.
    from sssi_capture.drivers.base import UnsupportedSetting

    cam = fake_at(aravis, 0.02)
    try:
        cam.configure(width=2048, offset_x=0, height=64, offset_y=0)
        with pytest.raises(UnsupportedSetting, match=r"lower offset_x to ≤ 0 or width to ≤ 1948"):
            cam.configure(offset_x=100)
        with pytest.raises(UnsupportedSetting, match=r"lower offset_y to ≤ 1048 or height to ≤ 48"):
            cam.configure(height=1000, offset_y=2000)
        assert tuple(cam.cam.get_region()) == (0, 0, 2048, 64)  # nothing changed
        cam.configure(width=1000, offset_x=1048)  # up to the edge: fine
        assert tuple(cam.cam.get_region()) == (1048, 0, 1000, 64)
        # Binned 2x2, the sensor is 1024 binned pixels wide.
        cam.configure(width=512, offset_x=0)
        cam.configure_native({"BinningHorizontal": "2"})
        with pytest.raises(UnsupportedSetting, match=r"1024 px wide"):
            cam.configure(offset_x=600)
    finally:
        cam.close()
