"""Odd frame shapes and odd content through the stacker and `sssi stack` (found by driving the CLI
as a user with unusual cameras): line-scan strips, tiny frames, bright discs on 24 MP frames,
frame borders. A crash inside OpenCV/numpy would kill the daemon, so the CLI runs are child
processes (as in tests/test_flow.py)."""
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

from sssi_capture.frames import Encoding, Frame, Layout, PixelFormat
from sssi_capture.stacker import IncrementalStacker, StackConfig


def _run(code: str, timeout_s: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout_s)


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Smooth noise at a few scales, in [0, 1] (float32)."""
    img = np.zeros((h, w), np.float32)
    for cell, amp in ((max(2, min(h, w) // 8), 0.5), (4, 0.3), (1, 0.1)):
        n = rng.random((h // cell + 3, w // cell + 3), dtype=np.float32)
        img += amp * cv2.resize(n, (w + 3 * cell, h + 3 * cell), interpolation=cv2.INTER_CUBIC)[:h, :w]
    return (img - img.min()) / max(1e-6, float(img.max() - img.min()))


def _shaken(w: int, h: int, n: int, seed: int, shake_px: float = 1.5):
    """``n`` frames (8-bit sRGB codes) of one texture, each shifted by up to ``shake_px``; with the shifts."""
    rng = np.random.default_rng(seed)
    big = _texture(rng, h + 16, w + 16)
    out = []
    for k in range(n):
        dx, dy = (rng.uniform(-shake_px, shake_px), rng.uniform(-shake_px, shake_px)) if k else (0.0, 0.0)
        m = np.float32([[1, 0, dx], [0, 1, dy]])
        img = cv2.warpAffine(big, m, (w + 16, h + 16), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        out.append(((dx, dy), np.clip(img[8:8 + h, 8:8 + w] * 255 + 0.5, 0, 255).astype(np.uint8)))
    return out


def _frame(k: int, px: np.ndarray) -> Frame:
    return Frame(pixels=px, seq=k, t_start_s=k * 0.04, exposure_s=0.01,
                 pixel_format=PixelFormat(Layout.MONO if px.ndim == 2 else Layout.RGB, 8), encoding=Encoding.SRGB)


def _write_folder(d: Path, frames) -> Path:
    d.mkdir()
    for k, (_, px) in enumerate(frames):
        assert cv2.imwrite(str(d / f"f_{k:04d}.png"), px)
    return d


@pytest.mark.parametrize("w, h", [(1, 640), (640, 1), (2048, 4), (5, 5)])
def test_frames_too_small_to_register_are_rejected_saying_so_not_a_registration_crash(tmp_path, w, h):
    # Found: `sssi stack` on 640x1 (or 1x640, 2048x4) frames failed with "registration failed:
    # ValueError: registration box None leaves no points inside the 640x1 level".
    src = _write_folder(tmp_path / "in", _shaken(w, h, 4, seed=1))
    out = tmp_path / "o"
    out.mkdir()
    r = _run(f"""
        import sys
        from sssi_capture.cli import main
        sys.exit(main(["stack", {str(src)!r}, "-o", {str(out / "r.tiff")!r}, "-q"]))
        """)
    assert r.returncode == 1, (r.returncode, r.stderr[-2000:])
    assert "ValueError" not in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert "too_small" in r.stderr and "too small to register" in r.stderr, r.stderr[-2000:]
    assert f"{w}x{h}" in r.stderr and "at least 8 px" in r.stderr, r.stderr[-2000:]
    assert not list(out.iterdir())  # a run that fails writes nothing


def test_a_strip_of_eight_rows_still_registers(tmp_path):
    st = IncrementalStacker()
    frames = _shaken(2048, 8, 4, seed=2)
    reps = [st.add(_frame(k, px)) for k, (_, px) in enumerate(frames)]
    assert all(r.accepted for r in reps), [(r.reason, r.detail) for r in reps]


@pytest.mark.parametrize("w, h", [(8, 8), (9, 9), (10, 10), (11, 11), (14, 14), (24, 8), (32, 8), (8, 16)])
def test_tiny_frames_are_never_blended_turned_or_far_off(w, h):
    # Found: on 8x8 frames shaken by at most 1.5 px, frames registered as turned by 177 degrees
    # (their corners 10.5 px off) were accepted and blended: the search range judged the centre only.
    bound = 0.25 * min(w, h) + 1.5 * 2 ** 0.5  # the search range, plus the true shift
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    worst = 0.0
    for seed in range(12):
        st = IncrementalStacker()
        for k, ((dx, dy), px) in enumerate(_shaken(w, h, 8, seed)):
            rep = st.add(_frame(k, px))
            if rep.accepted and k:
                err = np.sqrt((((np.array(rep.matrix) @ corners) - (corners[:2] + [[dx], [dy]])) ** 2).sum(0)).max()
                worst = max(worst, float(err))
                assert err <= bound, (seed, k, err, rep.rotation_deg, rep.correlation)
    assert worst > 0.0


def test_a_24mp_scene_with_a_bright_disc_is_not_taken_for_a_star_field():
    # Found: `sssi stack` on a 24 MP hand-held burst (texture, a white disc) took it for a star field:
    # the disc's outline gave 16 "stars" on the working copy, each wider than the measuring window
    # (median FWHM 11.9 px, the window's ceiling, under the 12 px limit); the star matcher then
    # blended frames turned by 20 and 90 degrees, and the blur fill was skipped as for stars.
    from sssi_capture.align import small_grey
    from sssi_capture.stacker import default_align_factor
    from sssi_capture.starreg import looks_like_stars

    w, h = 6000, 4000
    t = _texture(np.random.default_rng(0), h + 16, w + 16)[8:8 + h, 8:8 + w].copy()
    cv2.circle(t, (int(w * 0.2), h // 2), min(h, w) // 6, 1.0, -1)
    px = np.clip(t * 255 + 0.5, 0, 255).astype(np.uint8)
    assert not looks_like_stars(small_grey(px, default_align_factor(px.shape)), 5.0)


@pytest.mark.parametrize("fwhm_px, w, h", [(3.0, 1920, 1080), (20.0, 640, 480), (8.0, 1304, 976)])
def test_star_fields_of_wide_stars_are_still_star_fields(fwhm_px, w, h):
    from sssi_capture.align import small_grey
    from sssi_capture.sim.scene import Scene, SimConfig
    from sssi_capture.stacker import default_align_factor
    from sssi_capture.starreg import looks_like_stars

    for kind in ("dim", "bright"):
        px = Scene(SimConfig(width=w, height=h, n_frames=1, stars=kind, star_fwhm_px=fwhm_px, bit_depth=16,
                             seed=1)).frame(0).pixels
        assert looks_like_stars(small_grey(px, default_align_factor(px.shape)), 5.0), (kind, fwhm_px)


@pytest.mark.parametrize("w, h, model, turn_deg, merge", [(2048, 16, "euclidean", 0.05, "mean"),
                                                          (320, 240, "euclidean", 0.6, "mean"),
                                                          (320, 240, "homography", 0.6, "mean"),
                                                          (2048, 16, "euclidean", 0.05, "kappa-sigma"),
                                                          (2048, 16, "euclidean", 0.05, "winsorized")])
def test_the_mean_never_leaves_the_range_of_its_samples_at_the_frame_borders(w, h, model, turn_deg, merge):
    # Found: a 2048x16 strip's result was 1.04-1.10 at its top row and a 320x240 subject-tracked one
    # 2.95 in a corner, from 8-bit frames (full scale 1.0): at the border a frame's warped sample is
    # partly outside it (bilinear with 0), so it adds a share of its value, while the count map counted
    # only frames covering the pixel whole; the mean then divided too little.
    rng = np.random.default_rng(3)
    big = _texture(rng, h + 40, w + 40) * 0.4 + 0.3  # linear 0.3-0.7 of full scale
    st = IncrementalStacker(StackConfig(model=model, merge=merge))
    lo, hi = [], []
    for k in range(6):
        a, (dx, dy) = (0.0, (0.0, 0.0)) if k == 0 else (rng.uniform(-turn_deg, turn_deg), rng.uniform(-1, 1, 2) * min(3.5, 0.1 * h))
        m = cv2.getRotationMatrix2D(((w + 39) / 2, (h + 39) / 2), a, 1.0)
        m[:, 2] += (dx, dy)
        img = cv2.warpAffine(big, m, (w + 40, h + 40), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)[20:20 + h,
                                                                                                            20:20 + w]
        px = np.round(img * 65535).astype(np.uint16)
        lo.append(px.min() / 65535)
        hi.append(px.max() / 65535)
        rep = st.add(Frame(pixels=px, seq=k, t_start_s=k * 0.04, exposure_s=0.01,
                           pixel_format=PixelFormat(Layout.MONO, 16), encoding=Encoding.LINEAR))
        assert rep.accepted, (rep.reason, rep.detail)
    res = st.finish()
    covered = res.count > 0
    assert res.image[covered].max() <= max(hi) + 1e-4, (res.image.max(), max(hi), np.argwhere(res.image > max(hi))[:5])
    assert res.image[covered].min() >= min(lo) - 1e-4
    assert (res.image[~covered] == 0).all()


@pytest.mark.parametrize("box", ["0,0,16,16", "1900,1060,20,20", "1880,1050,30,30"])
def test_a_subject_box_at_the_frame_edge_is_refused_naming_the_fix(tmp_path, box):
    # 1880,1050,30,30: 7x2 working px of it lie inside the band registration uses; the same on a
    # 320x240 burst (subject:310,230,10,10, 4x4 px inside) was tracked drifting 8 px off and blended.
    # Found: `--align-to subject:0,0,16,16` on 1920x1080 frames failed with "registration failed:
    # ValueError: registration box (0, 0, 8, 8) leaves no points inside the 960x540 level": the box lay in
    # the band along the edge that registration leaves out.
    src = _write_folder(tmp_path / "in", _shaken(1920, 1080, 3, seed=4))
    out = tmp_path / "o"
    out.mkdir()
    r = _run(f"""
        import sys
        from sssi_capture.cli import main
        sys.exit(main(["stack", {str(src)!r}, "-o", {str(out / "r.tiff")!r}, "-q", "--align-to", "subject:{box}"]))
        """)
    assert r.returncode in (1, 2), (r.returncode, r.stderr[-2000:])
    assert "leaves no points" not in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert "too close to the frame's edge" in r.stderr and "--align-to subject:X,Y,W,H" in r.stderr, r.stderr[-2000:]
    assert not list(out.iterdir())


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_float_fits_frames_with_non_finite_pixels_are_stacked_as_dead_pixels(tmp_path, bad):
    # Found: float FITS frames with four +inf (or -inf) pixels: every frame but the first was rejected
    # as `divergence`, and the result held 3.4e38 (inf turned into float32's largest) at those pixels.
    import tifffile
    from astropy.io import fits

    from sssi_capture.cli import main as cli_main

    src = tmp_path / "in"
    src.mkdir()
    for k, (_, px) in enumerate(_shaken(320, 240, 5, seed=5)):
        img = px.astype(np.float32) / 255
        img[50:52, 50:52] = bad
        fits.writeto(src / f"f_{k:04d}.fits", img)
    out = tmp_path / "r.tiff"
    assert cli_main(["stack", str(src), "-o", str(out), "-q", "--fps", "25", "--exposure-s", "0.01"]) == 0
    img = tifffile.imread(out)
    assert np.isfinite(img).all() and img.max() <= 1.0 + 1e-4, img.max()
    import json
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["frames_accepted"] == 5, [(f["seq"], f.get("reason")) for f in side["frames"]]


def test_a_detected_subject_in_the_band_along_the_edge_falls_back_instead_of_ending_the_exposure():
    # The same band as above, for a subject found by detection (or a given box's outline): its box
    # there raised "registration box ... leaves no points" from the registration thread, ending the
    # exposure; now the tracker says it cannot use it (the burst registers to the background).
    from sssi_capture.align import Aligner
    from sssi_capture.subject import SubjectTracker

    rng = np.random.default_rng(6)
    ref = _texture(rng, 540, 960) * 255
    tracker = SubjectTracker(None, ref, 2, (1080, 1920),
                             lambda **roi: Aligner(ref, 2, (1080, 1920), **roi), min_correlation=0.6)
    mask = np.zeros(ref.shape, bool)
    mask[0:10, 0:10] = True  # a moving region in the top-left corner, inside the 13 px band
    assert tracker._use_box((0, 0, 20, 20), mask) is False
    assert tracker.aligner is None
    mask[:] = False
    mask[100:160, 100:160] = True  # one well inside is taken
    assert tracker._use_box((200, 200, 120, 120), mask) is True and tracker.aligner is not None


@pytest.mark.parametrize("axis", [0, 1])
def test_stripes_register_across_them_and_are_stacked_not_rejected(axis):
    # Found: a burst of vertical stripes (the aperture problem: the content does not change along
    # them) had every frame but the first rejected as out_of_range, "shift 116.0 px": phase correlation
    # gave an arbitrary shift along the stripes, where nothing pins it, and the fit started from it.
    rng = np.random.default_rng(7)
    h, w = 240, 320
    x = np.arange(w + 40, dtype=np.float32)
    row = 0.5 + 0.3 * np.sign(np.sin(x / 3.0)) + 0.1 * np.sin(x / 17.0)
    base = np.tile(row, (h + 40, 1))
    if axis:  # horizontal stripes
        base = np.tile(row[:h + 40, None], (1, w + 40))
    st = IncrementalStacker()
    for k in range(5):
        d = (0.0, 0.0) if k == 0 else tuple(rng.uniform(-2, 2, 2))
        m = np.float32([[1, 0, d[0]], [0, 1, d[1]]])
        img = cv2.warpAffine(base, m, (w + 40, h + 40), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        px = np.clip(img[20:20 + h, 20:20 + w] * 255 + 0.5, 0, 255).astype(np.uint8)
        rep = st.add(_frame(k, px))
        assert rep.accepted, (k, rep.reason, rep.detail)
        across = rep.shift_xy_px[axis]  # the shift across the stripes is found; along them nothing moves
        assert abs(across - d[axis]) < 0.25, (k, rep.shift_xy_px, d)  # the content moved by +d
        assert abs(rep.shift_xy_px[1 - axis]) < 3.0, (k, rep.shift_xy_px)


def test_frames_of_pure_noise_are_rejected_as_matching_nowhere_not_as_out_of_range():
    # Independent noise: no fit means anything, so "beyond the search range" (a shift where it
    # happened to end) would send the user after the wrong fix.
    rng = np.random.default_rng(7)
    st = IncrementalStacker()
    reps = [st.add(_frame(k, (rng.random((240, 320)) * 255).astype(np.uint8))) for k in range(8)]
    assert reps[0].accepted and not any(r.accepted for r in reps[1:])
    reasons = [r.reason for r in reps[1:]]
    assert "out_of_range" not in reasons and reasons.count("low_correlation") >= 5, reasons
