"""Packed GenICam pixel formats, unpacked: hand-built bytes laid out as PFNC (the ``p`` formats, LSB first)
and GigE Vision (the ``Packed`` formats) say, known pixel values in, the same values out; and through the
Aravis driver, a camera that offers them (Aravis's Fake with them added to its GenICam XML)."""
import numpy as np
import pytest

from fake_genicam import fake_xml, with_pixel_formats  # noqa: F401 (a fixture)


def _lsb_stream(pixels, bits) -> bytes:
    """PFNC's p layout written out bit by bit: pixel k's bit j is bit k*bits+j of the little-endian stream."""
    acc = sum(int(p) << (k * bits) for k, p in enumerate(pixels))
    return acc.to_bytes(-(-len(pixels) * bits // 8), "little")


def test_mono12p_and_mono12packed_by_their_byte_diagrams():
    from sssi_capture.drivers.pfnc import unpack

    # Mono12p: p0[7:0] | p0[11:8] + p1[3:0]<<4 | p1[11:4]
    assert unpack(bytes([0xBC, 0x3A, 0x12]), "Mono12p", 2).tolist() == [0xABC, 0x123]
    # Mono12Packed (GigE Vision): p0[11:4] | p0[3:0] + p1[3:0]<<4 | p1[11:4]
    assert unpack(bytes([0xAB, 0x3C, 0x12]), "Mono12Packed", 2).tolist() == [0xABC, 0x123]
    # Mono10Packed: p0[9:2] | p0[1:0] + p1[1:0]<<4 | p1[9:2]
    assert unpack(bytes([0xFF, 0x13, 0x00]), "Mono10Packed", 2).tolist() == [0x3FF, 0x001]
    # Mono10p: four pixels in five bytes, LSB first
    assert unpack(bytes([0xFF, 0x03, 0x00, 0x00, 0x00]), "Mono10p", 4).tolist() == [0x3FF, 0, 0, 0]
    assert unpack(bytes([0x00, 0x00, 0x00, 0xC0, 0xFF]), "Mono10p", 4).tolist() == [0, 0, 0, 0x3FF]


@pytest.mark.parametrize("name,bits", [("Mono10p", 10), ("Mono12p", 12), ("BayerRG12p", 12), ("BayerGB10p", 10)])
@pytest.mark.parametrize("n", [1, 2, 3, 5, 6 * 7])  # a partial last group too
def test_lsb_first_formats_round_trip_every_value(name, bits, n):
    from sssi_capture.drivers.pfnc import packed_size, unpack

    rng = np.random.default_rng(n)
    px = rng.integers(0, 1 << bits, n)
    px[0], px[-1] = (1 << bits) - 1, 1 if n > 1 else px[-1]
    data = _lsb_stream(px, bits)
    assert packed_size(name, n) == len(data)
    assert unpack(data, name, n).tolist() == px.tolist()


@pytest.mark.parametrize("name,bits", [("Mono12Packed", 12), ("Mono10Packed", 10), ("BayerBG12Packed", 12)])
@pytest.mark.parametrize("odd", [False, True])  # an odd count: the last pair is one pixel, in two bytes
def test_gige_packed_formats_round_trip_every_value(name, bits, odd):
    from sssi_capture.drivers.pfnc import packed_size, unpack

    px = np.arange(1 << bits, dtype=np.int64)[::-1][:(1 << bits) - odd]
    lo_mask, shift = (1 << (bits - 8)) - 1, bits - 8
    data = bytearray()
    for p0, p1 in zip(px[0::2], px[1::2]):
        data += bytes([p0 >> shift, (p0 & lo_mask) | (p1 & lo_mask) << 4, p1 >> shift])
    if odd:
        data += bytes([px[-1] >> shift, px[-1] & lo_mask])
    assert packed_size(name, px.size) == len(data)
    assert unpack(bytes(data), name, px.size).tolist() == px.tolist()


def test_too_few_bytes_is_said_not_read_past():
    from sssi_capture.drivers.pfnc import unpack

    with pytest.raises(ValueError, match="Mono12p: 4 pixels take 6 bytes, got 5"):
        unpack(bytes(5), "Mono12p", 4)


# ---------------------------------------------------------------------------- through the Aravis driver
class _Buffer:
    """A filled Aravis buffer: the Fake has no fill pattern for packed formats (it sends no bytes, and says
    "Unsupported pixel format"), so the camera's bytes are built here, as a camera lays them out."""

    def __init__(self, data: bytes, w: int, h: int):
        self.data, self.w, self.h = data, w, h

    def get_status(self):
        from gi.repository import Aravis

        return Aravis.BufferStatus.SUCCESS

    def get_frame_id(self):
        return 1

    def get_image_width(self):
        return self.w

    def get_image_height(self):
        return self.h

    def get_data(self):
        return self.data

    def get_timestamp(self):
        return 0

    def get_system_timestamp(self):
        return 0


def test_a_camera_offering_mono12p_is_offered_and_its_frames_unpacked(fake_xml):
    from sssi_capture.drivers.aravis import AravisCamera
    from sssi_capture.frames import Layout

    # PFNC codes: Mono12p 0x010C0047, Mono12Packed 0x010C0006
    fake_xml(lambda x: with_pixel_formats(x, {"Mono12p": 0x010C0047, "Mono12Packed": 0x010C0006}))
    with AravisCamera("Fake_1") as cam:
        assert {"Mono12p", "Mono12Packed"} <= set(cam.settings()["pixel_format"].choices)
        cam.configure(pixel_format="Mono12p", width=4, height=2)
        assert cam.cam.get_payload() == 12  # 8 pixels of 12 bits
        cam._begin_burst()
        px = np.array([[0, 1, 0x800, 0xFFF], [0xABC, 0x123, 7, 4095]])
        fr = cam._to_frame(_Buffer(_lsb_stream(px.ravel(), 12), 4, 2))
        assert fr.pixels.dtype == np.uint16 and fr.pixels.tolist() == px.tolist()
        assert fr.pixel_format.layout == Layout.MONO and fr.pixel_format.bit_depth == 12
        assert cam._to_frame(_Buffer(bytes(11), 4, 2)) is None and cam.stats.dropped_reasons == {"size_mismatch": 1}


@pytest.mark.parametrize("name,code,layout,bits", [("Mono14", 0x01100025, "MONO", 14),
                                                   ("BayerRG10", 0x0110000D, "BAYER_RGGB", 10),
                                                   ("BayerGB10", 0x0110000E, "BAYER_GBRG", 10)])
def test_a_camera_set_to_a_16_bit_container_of_fewer_bits_is_read_as_that(fake_xml, name, code, layout, bits):
    # Mono14 and the Bayer 10-bit formats (each pixel in a uint16, unpacked) were refused: "pixel format
    # Mono14 is not handled", and not offered.
    import struct

    from sssi_capture.drivers.aravis import AravisCamera
    from sssi_capture.frames import Layout

    fake_xml(lambda x: with_pixel_formats(x, {name: code}))
    with AravisCamera("Fake_1") as cam:
        assert name in cam.settings()["pixel_format"].choices
        cam.configure(pixel_format=name, width=2, height=2)
        cam._begin_burst()
        px = [[0, 1], [(1 << bits) - 1, 5]]
        fr = cam._to_frame(_Buffer(struct.pack("<4H", *px[0], *px[1]), 2, 2))
        assert fr.pixels.tolist() == px and fr.pixel_format.layout == Layout[layout]
        assert fr.pixel_format.bit_depth == bits


def test_a_camera_whose_frames_do_not_fit_its_pixel_format_is_not_a_lost_camera(fake_xml):
    # Aravis's Fake offering Mono12p sends frames of no bytes for it: each was counted as dropped
    # (size_mismatch), and the burst never ended (its no-frame limit was looked at only when no buffer
    # came), saying nothing; the fix is another pixel format.
    from test_drivers import BurstThread

    from sssi_capture.drivers.aravis import AravisCamera
    from sssi_capture.drivers.base import CameraDisconnected, CameraError

    fake_xml(lambda x: with_pixel_formats(x, {"Mono12p": 0x010C0047}))
    with AravisCamera("Fake_1", stall_limit_s=1.0) as cam:
        cam.configure(pixel_format="Mono12p", width=8, height=4, interval_s=0.02)
        th = BurstThread(cam.frames(n_frames=2))
        th.join(timeout=30)  # a hang guard
        if th.is_alive():
            cam.interrupt()
            th.join(timeout=5)
            pytest.fail("the burst went on without a usable frame, and said nothing")
        assert cam.stats.dropped_reasons.get("size_mismatch", 0) > 0
    assert isinstance(th.error, CameraError) and not isinstance(th.error, CameraDisconnected), th.error
    msg = str(th.error)
    assert "Mono12p" in msg and "48 bytes" in msg and "pixel_format" in msg and "cable" not in msg, msg
