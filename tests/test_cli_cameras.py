"""`sssi cameras` and `sssi config` against real camera stacks through a real daemon:
libgphoto2's virtual camera (tests/vcam.py) and Aravis's in-process Fake."""
import json

import pytest

from sssi_capture.cli import main as cli_main

from conftest import require_or_skip
from sssi_capture.install import extra_install
from daemon_util import running_daemon

pytestmark = pytest.mark.slow


def endpoints(ready):
    return ["--connect", ready["command"], "--events", ready["events"]]


@pytest.fixture
def vcam_daemon(tmp_path, monkeypatch):
    try:
        import gphoto2  # noqa: F401
    except ImportError:
        require_or_skip(f"python-gphoto2 is not installed: {extra_install('test')}")
    import numpy as np

    import vcam

    d = tmp_path / "vcamera"
    d.mkdir()
    vcam.VirtualCamFeeder(d, [vcam.jpeg_bytes(np.full((48, 64, 3), 128, np.uint8))])
    monkeypatch.setenv("VCAMERADIR", str(d))  # the daemon's libgphoto2 serves the virtual camera
    with running_daemon(tmp_path, camera="gphoto") as (proc, ready, c):
        yield ready, c


@pytest.mark.gphoto
def test_cameras_and_config_on_libgphoto2s_virtual_camera(vcam_daemon, capsys):
    ready, c = vcam_daemon
    ep = endpoints(ready)
    assert cli_main(["cameras", "--json", *ep]) == 0
    cams = json.loads(capsys.readouterr().out)["cameras"]
    g = [cam for cam in cams if cam["driver"] == "gphoto"]
    assert g and g[0]["id"].startswith("gphoto:") and g[0]["port"].startswith("usb:") and g[0]["model"]
    assert cli_main(["cameras", *ep]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split() == ["CAMERA", "MODEL", "PORT", "DRIVER"]
    assert any(ln.startswith(g[0]["id"]) and ln.rstrip().endswith("gphoto") and g[0]["port"] in ln for ln in table)

    # The camera's own widget names, passed through; values in photographers' notation.
    assert cli_main(["config", "set", "shutterspeed=1/50", "f-number=f/4", *ep]) == 0
    assert capsys.readouterr().out.splitlines() == ["shutterspeed = 0.0200s", "f-number = f/4"]
    got = c.call("get_config")
    assert got["native"]["shutterspeed"]["value"] == "0.0200s" and got["native"]["f-number"]["value"] == "f/4"
    assert got["settings"]["exposure_s"]["value"] == pytest.approx(0.02)  # ours reads the same widget
    assert got["native_kind"] == "gphoto2 widget"
    assert cli_main(["config", "set", "exposure_s=1/100", "capturetarget=memory card", *ep]) == 0
    got = c.call("get_config")
    assert got["native"]["shutterspeed"]["value"] == "0.0100s"
    assert got["native"]["capturetarget"]["value"] == "Memory card"  # a choice matched ignoring case
    capsys.readouterr()
    # Wrong values: bad usage, with the camera's choices.
    assert cli_main(["config", "set", "shutterspeed=1/3", *ep]) == 2
    err = capsys.readouterr().err
    assert "shutterspeed='1/3' is not offered" in err and "1.0000s, 0.1000s, 0.0500s" in err
    assert cli_main(["config", "set", "iso=800", *ep]) == 2  # the virtual camera has no ISO widget
    assert "does not offer 'iso'" in capsys.readouterr().err
    assert cli_main(["config", "set", "cameramodel=X", *ep]) == 2
    assert "cameramodel is read-only" in capsys.readouterr().err
    # config list: ours and every widget, with value, type and choices.
    assert cli_main(["config", "list", *ep]) == 0
    text = capsys.readouterr().out
    assert "the camera's own (gphoto2 widgets):" in text
    assert any(ln.split()[:3] == ["shutterspeed", "0.0100s", "choice"] and "1.0000s" in ln for ln in text.splitlines())
    # ours in a photographer's words: the virtual camera's 0.0012s is its 1/800
    assert any(ln.split()[:2] == ["exposure_s", "1/100"] and "1/10000, 1/800, 1/400" in ln for ln in text.splitlines())


@pytest.fixture
def aravis_daemon(tmp_path):
    try:
        import sssi_capture.drivers.aravis  # noqa: F401
    except ImportError as e:
        require_or_skip(str(e))
    with running_daemon(tmp_path, camera="aravis:Fake_1") as (proc, ready, c):
        yield ready, c


@pytest.mark.aravis
def test_cameras_and_config_on_aravis_fake(aravis_daemon, capsys):
    ready, c = aravis_daemon
    ep = endpoints(ready)
    assert cli_main(["cameras", "--json", *ep]) == 0
    cams = json.loads(capsys.readouterr().out)["cameras"]
    fake = [cam for cam in cams if cam["id"] == "aravis:Fake_1"]
    assert fake and fake[0]["driver"] == "aravis" and fake[0]["model"] == "Fake"
    # GenICam feature names as arv-tool-0.8 takes them (ExposureTime in microseconds; the Fake
    # names it ExposureTimeAbs), and ours in notation.
    assert cli_main(["config", "set", "ExposureTime=20000", "PixelFormat=Mono16", *ep]) == 0
    got = c.call("get_config")
    assert got["settings"]["exposure_s"]["value"] == pytest.approx(0.02)
    assert got["settings"]["pixel_format"]["value"] == "Mono16"
    assert got["native_kind"] == "GenICam feature" and got["native"]["Width"]["kind"] == "int"
    assert cli_main(["config", "set", "exposure_s=1/100", "Width=320", *ep]) == 0
    got = c.call("get_config")
    assert got["native"]["ExposureTimeAbs"]["value"] == pytest.approx(10000)
    assert got["settings"]["width"]["value"] == 320
    capsys.readouterr()
    assert cli_main(["config", "set", "PixelFormat=Mono7", *ep]) == 2
    assert "PixelFormat='Mono7' is not offered; choose one of: " in capsys.readouterr().err
    assert cli_main(["config", "set", "Width=99999", *ep]) == 2
    assert "Width=99999 is out of range: 1 to 2048" in capsys.readouterr().err
    assert cli_main(["config", "set", "SensorWidth=100", *ep]) == 2
    assert "SensorWidth is read-only" in capsys.readouterr().err
    assert cli_main(["config", "list", "--json", *ep]) == 0
    js = json.loads(capsys.readouterr().out)
    assert "Mono16" in js["native"]["PixelFormat"]["choices"] and js["native"]["PixelFormat"]["value"] == "Mono16"


def _aravis_native(c, *names):
    got = c.call("get_config")["native"]
    return {n: got[n]["value"] for n in names}


@pytest.mark.aravis
@pytest.mark.parametrize("refused, said", [
    ("PixelFormat=Mono7", "PixelFormat='Mono7' is not offered"),          # not in the enumeration
    ("Height=99999", "Height=99999 is out of range: 1 to 2048"),          # out of range
    ("SensorWidth=100", "SensorWidth is read-only"),                      # not writable
    ("NoSuchFeature=1", "no setting 'NoSuchFeature'"),                    # no such feature
    ("ExposureTime=80000", "lower the exposure"),                         # longer than the frame period
])
def test_a_refused_feature_sets_none_of_the_others(aravis_daemon, capsys, refused, said):
    """One refused of several GenICam features leaves every one as it was: each is checked before
    any is set, as on a DSLR."""
    ready, c = aravis_daemon
    ep = endpoints(ready)
    before = _aravis_native(c, "Width", "OffsetX", "PixelFormat", "Height", "ExposureTimeAbs")
    assert cli_main(["config", "set", "Width=320", "OffsetX=16", refused, *ep]) == 2
    assert said in capsys.readouterr().err
    assert _aravis_native(c, "Width", "OffsetX", "PixelFormat", "Height", "ExposureTimeAbs") == before


@pytest.mark.aravis
def test_an_exposure_and_the_frame_rate_that_fits_it_are_set_together(aravis_daemon, capsys):
    # 80 ms does not fit the Fake's 25 fps (40 ms), but does the 10 fps given with it.
    ready, c = aravis_daemon
    ep = endpoints(ready)
    assert cli_main(["config", "set", "ExposureTime=80000", "AcquisitionFrameRate=10", *ep]) == 0
    assert _aravis_native(c, "ExposureTimeAbs", "AcquisitionFrameRate") == {"ExposureTimeAbs": pytest.approx(80000),
                                                                     "AcquisitionFrameRate": pytest.approx(10)}


@pytest.mark.gphoto
def test_expose_at_a_shutter_speed_the_camera_lacks_is_refused_as_bad_usage(vcam_daemon, capsys, tmp_path):
    """`sssi expose --exposure-s 0.5 --keep-raw` on a camera whose speeds jump from 1/10 to 1 s: it
    ended as a failure (exit 1) "no frame was accepted", having printed the blur fill stage as run,
    listed only five speeds, and left an empty NAME.burst that made the same name refused next time."""
    ready, c = vcam_daemon
    ep = endpoints(ready)
    shutter = c.call("get_config")["native"]["shutterspeed"]["value"]
    assert cli_main(["expose", "--frames", "2", "--exposure-s", "0.5", "--name", "slow", "--keep-raw", *ep]) == 2
    cap = capsys.readouterr()
    assert "--exposure-s 0.5" in cap.err and "not near any shutter speed" in cap.err  # in the flag's words
    assert "1.0000s" in cap.err and "0.0001s" in cap.err, cap.err  # every speed it offers
    assert "no frame was accepted" not in cap.err and "blur fill" not in cap.err, cap.err
    assert not (tmp_path / "out" / "slow.burst").exists()
    # The name is free, and the camera's shutter is as it was.
    assert c.call("get_config")["native"]["shutterspeed"]["value"] == shutter
    import numpy as np

    import vcam

    slot = tmp_path / "vcamera" / vcam.SLOT  # a picture with detail (the fixture's is blank), same slot size
    yy, xx = np.mgrid[0:48, 0:64]
    pic = np.dstack([(128 + 60 * np.sin(xx / 5.0) * np.cos(yy / 7.0)).astype(np.uint8)] * 3)
    vcam.VirtualCamFeeder(slot.parent, [vcam.jpeg_bytes(pic)], slot_bytes=slot.stat().st_size)
    assert cli_main(["expose", "--frames", "2", "--exposure-s", "0.02", "--name", "slow", "--keep-raw", "-q",
                     *ep]) == 0
    assert capsys.readouterr().out.strip().endswith("slow.tiff")
    assert len(list((tmp_path / "out" / "slow.burst").glob("*.JPG"))) == 2
