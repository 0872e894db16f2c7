"""The sensor's temperature, where a GenICam camera has it (SFNC DeviceTemperature, or SensorTemperature),
goes with each frame into the result's FITS CCD-TEMP (what Siril and a dark library match darks by); a camera
without it gives no CCD-TEMP (never made up). On Aravis's in-process Fake, its GenICam XML given the feature
(a register of the fake's memory the test sets, as the sensor's reading)."""
import pytest

from fake_genicam import fake_xml, with_feature  # noqa: F401 (a fixture)

pytestmark = pytest.mark.aravis

_TEMPERATURE = ('<FloatReg Name="{name}" NameSpace="Standard"><Address>0x1f8</Address><Length>4</Length>'
                '<AccessMode>RW</AccessMode><pPort>Device</pPort><Endianess>BigEndian</Endianess>'
                '<Unit>C</Unit></FloatReg>')


def _expose_fits(cam, tmp_path, name):
    from astropy.io import fits

    from sssi_capture.capture import ExposureRequest, PipelineConfig, run_exposure

    cam.configure(width=320, height=240, pixel_format="Mono8", interval_s=1 / 50)
    out = run_exposure(cam, ExposureRequest(n_frames=6, name=name, blur_fill="off"), tmp_path,
                       PipelineConfig(output_format="fits"))
    assert out.summary["frames_accepted"] == 6
    return fits.getheader(out.paths["fits"])


@pytest.mark.parametrize("feature", ["DeviceTemperature", "SensorTemperature"])
def test_a_genicam_cameras_temperature_is_the_results_ccd_temp(fake_xml, tmp_path, feature):
    from sssi_capture.drivers.aravis import AravisCamera

    fake_xml(lambda x: with_feature(x, _TEMPERATURE.format(name=feature)))
    with AravisCamera("Fake_1") as cam:
        cam.cam.get_device().set_float_feature_value(feature, -5.25)  # the sensor, cooled
        frames = list(cam.frames(n_frames=2))
        assert [f.metadata["camera_meta"]["ccd_temp_c"] for f in frames] == [-5.25, -5.25]
        hd = _expose_fits(cam, tmp_path, "cooled")
    assert hd["CCD-TEMP"] == pytest.approx(-5.25)


def test_a_camera_without_a_temperature_gives_no_ccd_temp(tmp_path):
    try:
        from sssi_capture.drivers.aravis import AravisCamera
    except ImportError as e:
        from conftest import require_or_skip

        require_or_skip(str(e))
    with AravisCamera("Fake_1") as cam:
        assert "ccd_temp_c" not in next(iter(cam.frames(n_frames=1))).metadata.get("camera_meta", {})
        assert "CCD-TEMP" not in _expose_fits(cam, tmp_path, "plain")


@pytest.mark.slow
def test_a_gige_cameras_temperature_over_the_network(tmp_path):
    # The same over GigE Vision: arv-fake-gv-camera-0.8 given the edited XML (-g), read over GVCP.
    import shutil
    import subprocess
    import time

    from conftest import require_or_skip

    try:
        from sssi_capture.drivers import aravis
    except ImportError as e:
        require_or_skip(str(e))
    from gi.repository import Aravis

    exe = shutil.which("arv-fake-gv-camera-0.8")
    if exe is None:
        require_or_skip("arv-fake-gv-camera-0.8 not found (apt-get install aravis-tools)")
    Aravis.enable_interface("Fake")
    xml = with_feature(Aravis.Camera.new("Fake_1").get_device().get_genicam_xml()[0],
                       _TEMPERATURE.format(name="DeviceTemperature"))
    (tmp_path / "gv.xml").write_text(xml)
    proc = subprocess.Popen([exe, "-i", "127.0.0.1", "-g", str(tmp_path / "gv.xml")], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 10
        while not (ids := [c["id"] for c in aravis.list_cameras() if c["protocol"] == "GigEVision"]):
            assert time.monotonic() < deadline, "the GigE fake camera did not show up on loopback"
            time.sleep(0.2)
        with aravis.AravisCamera(ids[0]) as cam:
            cam.configure(width=64, height=48)
            cam.cam.get_device().set_float_feature_value("DeviceTemperature", 41.5)  # a warm uncooled sensor
            frames = list(cam.frames(n_frames=2))
        assert [f.metadata["camera_meta"]["ccd_temp_c"] for f in frames] == [41.5, 41.5]
    finally:
        proc.kill()
        proc.wait(timeout=10)
