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
