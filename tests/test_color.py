"""Colour and transfer functions (sssi_capture/color.py): sRGB, linearisation, Bayer binning."""
import numpy as np
import pytest

from sssi_capture.color import decode_lut, linear_to_srgb, linearize, linearize_u16, srgb_to_linear
from sssi_capture.frames import MONO8, Encoding, Frame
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


def test_linear_8bit_to_u16_is_the_lut_exactly_into_the_buffer_given(monkeypatch):
    """Linear 8-bit codes take a faster path than the LUT (v * 257 as bytes); it must give the
    LUT's values to the bit, for mono and RGB and a cropped (strided) frame, written into the
    pooled buffer the stacker passes."""
    from sssi_capture.color import decode_lut_u16
    lut = decode_lut_u16(8, Encoding.LINEAR)

    def no_lut(*a):
        raise AssertionError("linear 8-bit went through the LUT pass")
    monkeypatch.setattr("sssi_capture.color._apply_lut", no_lut)
    rng = np.random.default_rng(3)
    codes = np.arange(256, dtype=np.uint8).reshape(16, 16)
    assert np.array_equal(linearize_u16(codes, 8, Encoding.LINEAR), lut[codes])
    for shape in ((37, 53), (37, 53, 3)):
        px = rng.integers(0, 256, shape, dtype=np.uint8)
        out = np.zeros(shape, np.uint16)
        got = linearize_u16(px, 8, Encoding.LINEAR, out=out)
        assert got is out and np.array_equal(out, lut[px])
        crop = px[3:30, 5:41]  # not contiguous
        assert np.array_equal(linearize_u16(crop, 8, Encoding.LINEAR), lut[crop])


@pytest.mark.parametrize("bits", [10, 12, 14])
def test_linear_10_to_14_bit_codes_widen_to_the_nearest_16_bit_step_without_the_lut(monkeypatch, bits):
    """Mono10/12/14 in a 16-bit container: every code goes to round(v * 65535 / (2^b - 1)), the
    LUT's value (worked out here in integers), codes above full scale to 65535 as the LUT
    clamps them; for mono and RGB, into the buffer given, and never through the table gather
    (6.8 ms a 1080p frame)."""
    from sssi_capture.color import decode_lut_u16
    full = 2**bits - 1
    lut = decode_lut_u16(bits, Encoding.LINEAR)
    codes = np.arange(full + 1, dtype=np.int64)
    assert np.array_equal(lut[:full + 1], (codes * 65535 * 2 + full) // (2 * full))  # nearest, in integers
    assert (lut[full:] == 65535).all()

    def no_lut(*a):
        raise AssertionError("linear 16-bit container went through the LUT pass")
    monkeypatch.setattr("sssi_capture.color._apply_lut", no_lut)
    every = np.concatenate([codes, [full + 1, 40000, 65535]]).astype(np.uint16)
    px = np.tile(every, 3).reshape(3, -1)
    assert np.array_equal(linearize_u16(px, bits, Encoding.LINEAR), lut[px])
    rgb = np.random.default_rng(bits).integers(0, full + 1, (29, 41, 3), dtype=np.uint16)
    out = np.zeros_like(rgb)
    assert linearize_u16(rgb, bits, Encoding.LINEAR, out=out) is out and np.array_equal(out, lut[rgb])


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


@pytest.mark.parametrize("bits", [8, 10, 12, 14])
def test_linear_16_bit_container_of_one_pixel_is_the_lut(bits):
    """A 1x1 frame (a one-pixel ROI): OpenCV reads a 1x1 array as a scalar, and swapped the operands
    of the fast path's multiply, giving a wrong value (or uninitialised memory) for every code."""
    from sssi_capture.color import decode_lut_u16
    lut = decode_lut_u16(bits, Encoding.LINEAR)
    for v in (0, 1, 100, 2**bits - 1, 65535):
        px = np.array([[min(v, lut.size - 1)]], np.uint16)
        assert linearize_u16(px, bits, Encoding.LINEAR).tolist() == lut[px].tolist()
        out = np.zeros((1, 1), np.uint16)
        assert linearize_u16(px, bits, Encoding.LINEAR, out=out) is out and out.tolist() == lut[px].tolist()


@pytest.mark.parametrize("bits", [10, 12, 14])
def test_linear_16_bit_container_linearised_in_place_is_the_lut(bits):
    """``out`` the frame itself (the LUT path's gather allows it): the fast path overwrote the codes
    with its first pass, then read them back as codes for its second."""
    from sssi_capture.color import decode_lut_u16
    px = np.random.default_rng(bits).integers(0, 2**bits, (7, 9), dtype=np.uint16)
    want = decode_lut_u16(bits, Encoding.LINEAR)[px]
    assert linearize_u16(px, bits, Encoding.LINEAR, out=px) is px and np.array_equal(px, want)
