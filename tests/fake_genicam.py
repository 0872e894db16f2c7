"""Aravis's in-process Fake camera given a GenICam XML of a test's: its own, edited (pixel formats it does not
offer, features it lacks). ``fake_xml(edit)``: the Fake_1 opened after it has ``edit(its own XML)``."""
import pytest

from conftest import require_or_skip


@pytest.fixture
def fake_xml(tmp_path):
    """Aravis's in-process Fake given a GenICam XML of the test's (its own, edited), put back after."""
    try:
        from sssi_capture.drivers import aravis  # noqa: F401
    except ImportError as e:
        require_or_skip(str(e))
    from gi.repository import Aravis

    Aravis.enable_interface("Fake")
    own = Aravis.Camera.new("Fake_1").get_device().get_genicam_xml()[0]
    (tmp_path / "own.xml").write_text(own)

    def use(edit) -> None:
        (tmp_path / "edited.xml").write_text(edit(own))
        Aravis.set_fake_camera_genicam_filename(str(tmp_path / "edited.xml"))
    yield use
    Aravis.set_fake_camera_genicam_filename(str(tmp_path / "own.xml"))


def with_pixel_formats(xml: str, formats: dict[str, int]) -> str:
    entries = "".join(f'<EnumEntry Name="{n}" NameSpace="Standard"><Value>{v}</Value></EnumEntry>'
                      for n, v in formats.items())
    return xml.replace("<pValue>PixelFormatRegister</pValue>", entries + "<pValue>PixelFormatRegister</pValue>", 1)


def with_feature(xml: str, node: str) -> str:
    """``xml`` with one more feature node (``<Float Name=...>``), offered under the Root category as a camera's are."""
    name = node.split('Name="', 1)[1].split('"', 1)[0]
    xml = xml.replace("<pFeature>", f"<pFeature>{name}</pFeature><pFeature>", 1)  # the Root category's first list
    return xml.replace("</RegisterDescription>", node + "</RegisterDescription>", 1)
