"""Decoding camera files (sssi_capture/decode.py): JPEG through PyTurboJPEG or OpenCV, EXIF."""
import numpy as np
import pytest

from sssi_capture.frames import Encoding


@pytest.mark.parametrize("decoder", ["default", "opencv"])
def test_jpeg_decodes_in_rgb_order_and_grey_stays_mono(decoder, monkeypatch):
    import cv2

    from sssi_capture import decode
    from sssi_capture.decode import decode_bytes
    from sssi_capture.metadata import read_meta

    if decoder == "opencv":  # as on a machine without PyTurboJPEG
        monkeypatch.setattr(decode, "_TURBO", False)

    rgb = np.zeros((32, 48, 3), np.uint8)
    rgb[..., 0], rgb[..., 2] = 220, 20  # red, not blue
    data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    d = decode_bytes(data, "frame.jpg")
    assert d.pixel_format.layout.name == "RGB" and d.encoding == Encoding.SRGB
    assert abs(int(d.pixels[8, 8, 0]) - 220) <= 3 and abs(int(d.pixels[8, 8, 2]) - 20) <= 3
    grey = cv2.imencode(".jpg", np.full((32, 48), 90, np.uint8))[1].tobytes()
    g = decode_bytes(grey, "grey.jpg")
    assert g.pixels.ndim == 2 and g.pixel_format.layout.name == "MONO"
    assert read_meta(data).exposure_s is None and read_meta(b"garbage").time_s is None


def test_pyturbojpeg_decodes_exactly_like_opencv(monkeypatch):
    import cv2

    from sssi_capture import decode

    if decode._turbo() is None:
        from conftest import require_or_skip

        require_or_skip("PyTurboJPEG or the system's libturbojpeg is missing (apt-get install libturbojpeg0)")
    rng = np.random.default_rng(3)
    rgb = (rng.random((48, 64, 3)) * 255).astype(np.uint8)
    data = cv2.imencode(".jpg", rgb, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    ref = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)
    import turbojpeg

    calls = []
    real = turbojpeg.TurboJPEG.decode

    def spy(self, *a, **k):
        calls.append(1)
        return real(self, *a, **k)

    monkeypatch.setattr(turbojpeg.TurboJPEG, "decode", spy)
    got = decode.decode_bytes(data, "f.jpg").pixels
    assert calls, "decode_bytes did not go through PyTurboJPEG although it is available"
    assert got.shape == ref.shape and np.array_equal(got, ref)
    with pytest.raises(decode.DecodeError):
        decode.decode_bytes(data[:300], "cut.jpg")


@pytest.mark.parametrize("kw", [{"byteorder": ">"}, {"bigtiff": True}, {"bigtiff": True, "byteorder": ">"}])
def test_a_portrait_tiff_of_any_byte_order_or_bigtiff_reads_as_stored(tmp_path, kw):
    """Orientation 5-8 TIFFs OpenCV cannot read are read from a copy tagged 1: big-endian ones too,
    and BigTIFF (a result past 4 GB, a scanner's file), whose directory entries are laid out otherwise."""
    import tifffile

    from sssi_capture.decode import read_image

    a = (np.random.default_rng(1).random((24, 32, 3)) * 65535).astype(np.uint16)
    tifffile.imwrite(tmp_path / "p.tiff", a, photometric="rgb", extratags=[(274, "H", 1, 8, True)], **kw)
    d = read_image(tmp_path / "p.tiff")
    assert d.pixels.shape == a.shape and (d.pixels == a).all()


@pytest.mark.parametrize("head", [
    b"II+\x00\x08\x00\x00\x00" + (16).to_bytes(8, "little") + (2**63).to_bytes(8, "little"),  # entry count
    b"II+\x00\x08\x00\x00\x00" + (2**63 + 5).to_bytes(8, "little") + bytes(16),                # IFD offset
    b"MM\x00+\x00\x08\x00\x00" + (16).to_bytes(8, "big") + (2**64 - 1).to_bytes(8, "big"),
])
def test_a_damaged_bigtiff_is_said_to_be_unreadable_naming_it(tmp_path, head):
    """A BigTIFF whose directory offset or entry count is garbage (past any file): the portrait-TIFF check
    read that many bytes and raised OverflowError / ValueError from deep in the reader, where every other
    damaged file is a DecodeError naming it (which `sssi stack` says, and a folder's check names)."""
    from sssi_capture.decode import DecodeError, decode_bytes, read_image

    p = tmp_path / "damaged.tif"
    p.write_bytes(head)
    with pytest.raises(DecodeError, match="damaged.tif"):
        read_image(p)
    with pytest.raises(DecodeError, match="damaged.tif"):
        decode_bytes(head, str(p))
