"""`sssi config set` of several GenICam features on Aravis's in-process Fake, through a real daemon:
one refused leaves every one as it was (each is checked before any is set), as on a DSLR."""
import pytest

from sssi_capture.cli import main as cli_main

from conftest import require_or_skip
from daemon_util import running_daemon

pytestmark = [pytest.mark.slow, pytest.mark.aravis]


@pytest.fixture
def fake(tmp_path):
    try:
        import sssi_capture.drivers.aravis  # noqa: F401
    except ImportError as e:
        require_or_skip(str(e))
    with running_daemon(tmp_path, camera="aravis:Fake_1") as (proc, ready, c):
        yield ["--connect", ready["command"], "--events", ready["events"]], c


def _native(c, *names):
    got = c.call("get_config")["native"]
    return {n: got[n]["value"] for n in names}


@pytest.mark.parametrize("refused, said", [
    ("PixelFormat=Mono7", "PixelFormat='Mono7' is not offered"),          # not in the enumeration
    ("Height=99999", "Height=99999 is out of range: 1 to 2048"),          # out of range
    ("SensorWidth=100", "SensorWidth is read-only"),                      # not writable
    ("NoSuchFeature=1", "no setting 'NoSuchFeature'"),                    # no such feature
    ("ExposureTime=80000", "lower the exposure"),                         # longer than the frame period
])
def test_a_refused_feature_sets_none_of_the_others(fake, capsys, refused, said):
    ep, c = fake
    before = _native(c, "Width", "OffsetX", "PixelFormat", "Height", "ExposureTimeAbs")
    assert cli_main(["config", "set", "Width=320", "OffsetX=16", refused, *ep]) == 2
    assert said in capsys.readouterr().err
    assert _native(c, "Width", "OffsetX", "PixelFormat", "Height", "ExposureTimeAbs") == before


def test_an_exposure_and_the_frame_rate_that_fits_it_are_set_together(fake, capsys):
    # 80 ms does not fit the Fake's 25 fps (40 ms), but does the 10 fps given with it.
    ep, c = fake
    assert cli_main(["config", "set", "ExposureTime=80000", "AcquisitionFrameRate=10", *ep]) == 0
    assert _native(c, "ExposureTimeAbs", "AcquisitionFrameRate") == {"ExposureTimeAbs": pytest.approx(80000),
                                                                     "AcquisitionFrameRate": pytest.approx(10)}
