import threading
import time

import numpy as np
import pytest

from sssi_capture.color import decode_lut, linear_to_srgb, linearize, linearize_u16, srgb_to_linear
from sssi_capture.frames import MONO8, Encoding, Frame
from sssi_capture.ringbuffer import Closed, OverflowPolicy, RingBuffer
from sssi_capture.stacker import IncrementalStacker, StackConfig


def test_srgb_round_trip_and_known_values():
    v = np.linspace(0, 1, 1001, dtype=np.float32)
    assert np.allclose(linear_to_srgb(srgb_to_linear(v)), v, atol=1e-5)
    # sRGB 0.5 is about 21.4% linear light.
    assert abs(float(srgb_to_linear(np.float32(0.5))) - 0.2140) < 1e-3
    lut = decode_lut(8, Encoding.SRGB)
    assert lut[0] == 0 and lut[255] == pytest.approx(1.0) and lut[128] == pytest.approx(0.2158, abs=1e-3)


def test_linearize_u16_and_float_agree():
    codes = np.arange(256, dtype=np.uint8).reshape(16, 16)
    f = linearize(codes, 8, Encoding.SRGB)
    u = linearize_u16(codes, 8, Encoding.SRGB)
    assert np.allclose(u / 65535.0, f, atol=1 / 65535)
    # 12-bit linear codes in a 16-bit container.
    c12 = np.array([[0, 2048, 4095]], np.uint16)
    assert np.allclose(linearize(c12, 12, Encoding.LINEAR), [[0, 2048 / 4095, 1.0]])


def test_srgb_frames_are_summed_in_linear_light():
    """Half the frames black, half white: the linear mean is 0.5 light, i.e. sRGB code ~188.
    Averaging the encoded codes would give 127.5 (only 21% light) - the wrong answer."""
    rng = np.random.default_rng(1)
    tex = (rng.random((120, 160)) * 60 + 100).astype(np.uint8)  # texture so frames align
    bright = np.clip(tex.astype(int) + 120, 0, 255).astype(np.uint8)
    st = IncrementalStacker(StackConfig(min_correlation=-1))
    for k in range(4):
        px = tex if k % 2 == 0 else bright
        st.add(Frame(pixels=px, seq=k, t_start_s=k * 0.1, exposure_s=0.01, pixel_format=MONO8, encoding=Encoding.SRGB))
    img = st.finish().image
    lin = decode_lut(8, Encoding.SRGB)
    want = (lin[tex] + lin[bright]) / 2
    wrong = lin[np.round((tex.astype(float) + bright) / 2).astype(int)]
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(img[inner] - want[inner]).mean() < 1e-3
    assert np.abs(wrong[inner] - want[inner]).mean() > 0.02  # the encoded-domain mean is visibly off


def test_ring_block_policy_waits_and_loses_nothing():
    rb = RingBuffer(2, OverflowPolicy.BLOCK)
    rb.put(1)
    rb.put(2)
    with pytest.raises(TimeoutError):
        rb.put(3, timeout_s=0.05)
    got = []

    def consume():
        while True:
            try:
                got.append(rb.get(timeout_s=1))
            except Closed:
                return

    th = threading.Thread(target=consume)
    th.start()
    for i in range(3, 50):
        rb.put(i, timeout_s=1)
    rb.close()
    th.join()
    assert got == list(range(1, 50))
    assert rb.stats.dropped == 0 and rb.stats.high_water == 2


class _F:
    def __init__(self, seq):
        self.seq = seq


def test_ring_drop_oldest_counts_every_drop():
    rb = RingBuffer(3, OverflowPolicy.DROP_OLDEST)
    dropped = [rb.put(_F(i)) for i in range(10)]
    assert [d.seq for d in dropped if d is not None] == list(range(7))
    assert rb.stats.dropped == 7 and rb.stats.dropped_seqs == list(range(7))
    assert [rb.get(0).seq for _ in range(3)] == [7, 8, 9]
    rb.close()
    with pytest.raises(Closed):
        rb.get(0)
    with pytest.raises(Closed):
        rb.put(_F(11))


def test_ring_get_times_out_when_nothing_arrives():
    rb = RingBuffer(1)
    t0 = time.monotonic()
    with pytest.raises(TimeoutError):
        rb.get(timeout_s=0.05)
    assert time.monotonic() - t0 >= 0.04
    with pytest.raises(ValueError):
        RingBuffer(0)


@pytest.mark.parametrize("layout", ["bayer_rggb", "bayer_bggr", "bayer_grbg", "bayer_gbrg"])
def test_bayer_half_bins_each_quad(layout):
    from sssi_capture.color import bayer_half
    from sssi_capture.frames import Layout, PixelFormat

    rgb = np.zeros((4, 6, 3), np.uint16)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 1000, 2000, 3000
    pos = {"bayer_rggb": "RGGB", "bayer_bggr": "BGGR", "bayer_grbg": "GRBG", "bayer_gbrg": "GBRG"}[layout]
    mosaic = np.empty((4, 6), np.uint16)
    for i, ch in enumerate(pos):
        y, x = divmod(i, 2)
        mosaic[y::2, x::2] = rgb[y::2, x::2, "RGB".index(ch)]
    fr = Frame(pixels=mosaic, seq=0, t_start_s=0, exposure_s=0.01, pixel_format=PixelFormat(Layout(layout), 12))
    out = bayer_half(fr)
    assert out.shape == (2, 3, 3) and out.dtype == np.uint16
    assert (out[..., 0] == 1000).all() and (out[..., 1] == 2000).all() and (out[..., 2] == 3000).all()


@pytest.mark.parametrize("decoder", ["default", "opencv"])
def test_jpeg_decodes_in_rgb_order_and_grey_stays_mono(decoder, monkeypatch):
    import cv2

    from sssi_capture import decode
    from sssi_capture.decode import decode_bytes, read_exif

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
    assert read_exif(data).exposure_s is None and read_exif(b"garbage").time_s is None


def test_pyturbojpeg_decodes_exactly_like_opencv():
    import cv2

    from sssi_capture import decode

    if decode._turbo() is None:
        from conftest import require_or_skip

        require_or_skip("PyTurboJPEG or the system's libturbojpeg is missing (apt-get install libturbojpeg0)")
    rng = np.random.default_rng(3)
    rgb = (rng.random((48, 64, 3)) * 255).astype(np.uint8)
    data = cv2.imencode(".jpg", rgb, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    ref = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)
    got = decode.decode_bytes(data, "f.jpg").pixels
    assert got.shape == ref.shape and np.array_equal(got, ref)
    with pytest.raises(decode.DecodeError):
        decode.decode_bytes(data[:300], "cut.jpg")
