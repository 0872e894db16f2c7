"""The blur fill against truth from the simulated camera (tripod long exposure over the whole span)."""
import math

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from sssi_capture.blurfill import BlurConfig, make_blur_fill
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import IncrementalStacker

from conftest import interior, psnr

BASE = dict(width=480, height=360, n_frames=10, shake_px=4, photons_full=3000, exposure_s=0.01, interval_s=0.04)


def stack(frames, mode, cfg=None):
    bf = make_blur_fill(mode, cfg)
    st = IncrementalStacker(observer=bf)
    for f in frames:
        assert st.add(f).accepted
    plain = st.finish()
    return (plain.image, {"mode": "off"}) if bf is None else bf.finish(plain)


@pytest.fixture(scope="module")
def sprite_scene():
    cfg = SimConfig(**BASE, sprite=True, sprite_speed_px_s=300, seed=11)  # 12 px per gap: ghosts
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(cfg.n_frames)]
    return sc, frames, sc.tripod_truth(), sc.moving_mask() & interior((cfg.height, cfg.width))


def test_ghosting_scene_auto_beats_plain_by_2db_and_beats_paper(sprite_scene):
    sc, frames, truth, moving = sprite_scene
    off, _ = stack(frames, "off")
    paper, pstats = stack(frames, "paper")
    auto, astats = stack(frames, "auto")
    p_off, p_paper, p_auto = (psnr(x, truth, moving) for x in (off, paper, auto))
    assert p_auto >= p_off + 2.0, (p_off, p_auto)
    assert p_auto > p_paper, (p_paper, p_auto)
    assert astats["applied"] and astats["max_motion_px"] > 2 and astats["S_max"] >= 2
    assert pstats["S"] == math.ceil(pstats["max_motion_px"])  # the paper's S = largest motion
    # The sidecar's flow statistics per gap, including where the fallback was used.
    regions = [r for g in astats["gaps"] for r in g.get("regions", [])]
    assert regions and all("fallback_fraction" in r for r in regions)


def test_static_scene_fill_does_no_harm():
    cfg = SimConfig(**BASE, seed=12)
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(cfg.n_frames)]
    truth = sc.tripod_truth()
    m = interior(truth.shape)
    off, _ = stack(frames, "off")
    auto, stats = stack(frames, "auto")
    assert abs(psnr(auto, truth, m) - psnr(off, truth, m)) <= 0.2
    assert stats["applied"] is False  # nothing moved, so nothing was touched


def test_fast_non_rigid_motion_is_never_made_worse():
    cfg = SimConfig(**BASE, water=True, seed=13)
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(cfg.n_frames)]
    truth = sc.tripod_truth()
    moving = sc.moving_mask() & interior(truth.shape)
    off, _ = stack(frames, "off")
    auto, _ = stack(frames, "auto")
    assert psnr(auto, truth, moving) >= psnr(off, truth, moving) - 0.3


def arc_step_energy(img: np.ndarray, center: np.ndarray, radius: float) -> float:
    """Energy of the angular derivative along a circle: steps (separate copies of the spokes)
    make it large, a smooth motion blur makes it small."""
    th = np.linspace(0, 2 * np.pi, 2048, endpoint=False, dtype=np.float32)
    xs = (center[0] + radius * np.cos(th)).astype(np.float32)[None, :]
    ys = (center[1] + radius * np.sin(th)).astype(np.float32)[None, :]
    prof = cv2.remap(img.astype(np.float32), xs, ys, cv2.INTER_LINEAR)[0]
    return float(np.mean(np.diff(np.r_[prof, prof[:1]]) ** 2))


def test_rotating_region_is_a_smooth_arc():
    cfg = SimConfig(**BASE, rotator=True, rotator_dps=120, seed=14)
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(cfg.n_frames)]
    truth = sc.tripod_truth()
    inv = np.linalg.inv(sc.camera_matrix(sc.reference_pose()))
    c = (inv @ np.r_[sc.rot_center, 1.0])[:2]
    r = 0.7 * sc.rot_r
    off, _ = stack(frames, "off")
    auto, _ = stack(frames, "auto")
    e_off, e_auto, e_truth = (arc_step_energy(x, c, r) for x in (off, auto, truth))
    assert e_auto < 0.5 * e_off, (e_off, e_auto, e_truth)
    assert abs(e_auto - e_truth) < abs(e_off - e_truth)


def test_no_gap_means_no_fill():
    cfg = SimConfig(**{**BASE, "interval_s": 0.01}, sprite=True, seed=15)  # exposure == interval
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(4)]
    _, stats = stack(frames, "auto")
    assert stats["applied"] is False
    assert len(stats["gaps"]) == 3 and all(g.get("skipped") for g in stats["gaps"])  # each gap seen, each skipped


def test_fill_failure_falls_back_to_plain_sum(sprite_scene, monkeypatch):
    _, frames, _, _ = sprite_scene
    from sssi_capture import blurfill

    def boom(*a, **k):
        raise RuntimeError("flow exploded")

    monkeypatch.setattr(blurfill.AutoBlurFill, "_render_region", boom)
    off, _ = stack(frames[:4], "off")
    img, stats = stack(frames[:4], "auto")
    assert stats["applied"] is False and "flow exploded" in stats["error"]
    assert np.array_equal(img, off)


def test_unknown_mode_is_a_clear_error():
    with pytest.raises(ValueError, match="off, paper or auto"):
        make_blur_fill("fancy")
    with pytest.raises(ValidationError, match="nonsense"):
        BlurConfig(nonsense=1)


def test_tiled_regions_match_untiled(sprite_scene):
    """Big moving regions are rendered in tiles with a motion-wide halo (bounded memory);
    the picture must not change beyond noise."""
    sc, frames, truth, moving = sprite_scene
    whole, s1 = stack(frames, "auto")
    tiled, s2 = stack(frames, "auto", BlurConfig(max_tile_px=48))
    def tiles(stats):
        return sum(r["tiles"] for g in stats["gaps"] for r in g.get("regions", []))

    assert tiles(s2) > tiles(s1)  # it really tiled
    # Same flow for the whole region, halos as wide as the motion: the tiles join seamlessly.
    assert np.abs(tiled - whole).max() < 1e-4


@pytest.fixture(scope="module")
def fast_disc():
    cfg = SimConfig(**BASE, rotator=True, rotator_dps=300, seed=14)  # 12 degrees per gap
    sc = Scene(cfg)
    frames = [sc.frame(k) for k in range(cfg.n_frames)]
    truth = sc.tripod_truth()
    return frames, truth, sc.moving_mask() & interior(truth.shape)


def test_turning_disc_follows_arcs_1db_over_straight_lines(fast_disc):
    frames, truth, moving = fast_disc
    straight, _ = stack(frames, "auto", BlurConfig(trajectory="linear"))  # today's auto
    arcs, stats = stack(frames, "auto")
    assert psnr(arcs, truth, moving) >= psnr(straight, truth, moving) + 1.0
    regions = [r for g in stats["gaps"] for r in g.get("regions", [])]
    turned = [r for r in regions if r["trajectory"] == "rotation"]
    assert len(turned) >= len(regions) // 2
    assert any(r["rotation"]["frames_fitted"] == 3 for r in turned)  # the centre confirmed by the gap before
    assert all(9 <= abs(r["rotation"]["turn_deg"]) <= 14 for r in turned)  # 12 degrees per gap, as simulated
    # A turning body is no rigid region for the affine warps (rigid.py): it turns too far a gap.
    assert stats["trajectory"] == {"mode": "auto", "regions": len(regions), "on_arcs": len(turned), "affine": 0}


def test_straight_motion_keeps_the_straight_path(sprite_scene):
    _, frames, _, _ = sprite_scene
    straight, _ = stack(frames, "auto", BlurConfig(trajectory="linear"))
    auto, stats = stack(frames, "auto")
    assert np.array_equal(straight, auto)  # a translating sprite is no turn: bit for bit the old fill
    assert all(r["trajectory"] == "linear" for g in stats["gaps"] for r in g.get("regions", []))


def test_tiled_arcs_match_untiled(fast_disc):
    """Tiles read a halo as wide as the arc's reach (the refined turn can reach further than the
    flow): tiled and whole renderings of a turning region agree."""
    frames, _, _ = fast_disc
    whole, s1 = stack(frames, "auto")
    tiled, s2 = stack(frames, "auto", BlurConfig(max_tile_px=40))
    regions = [r for g in s2["gaps"] for r in g.get("regions", [])]
    assert any(r["tiles"] > 1 and r["trajectory"] == "rotation" for r in regions)
    assert np.abs(tiled - whole).max() < 1e-4


@pytest.mark.parametrize("unit", [65535.0, 4095.0])
def test_flow_grey_of_integer_frames_by_table_is_the_curve(unit):
    """The flow's 8-bit grey of a uint16 frame comes from a table; it must be the square-root
    curve's values exactly (the flow, hence every fill, would move otherwise)."""
    from sssi_capture.blurfill import _grey_u8
    img = np.random.default_rng(1).integers(0, 65536, (60, 70), dtype=np.uint16)
    img[0, :3] = (0, int(unit), 65535)
    want = np.clip(np.sqrt(np.maximum(img.astype(np.float32) / np.float32(unit), 0)) * 255.0, 0, 255).astype(np.uint8)
    assert np.array_equal(_grey_u8(img, unit), want)
    rgb = np.dstack([img] * 3)  # colour: OpenCV's integer grey, exact for a grey image
    assert np.array_equal(_grey_u8(rgb, unit), want)
    rgb = np.random.default_rng(2).integers(0, 65536, (60, 70, 3), dtype=np.uint16)
    g = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    want = np.clip(np.sqrt(np.maximum(g / np.float32(unit), 0)) * 255.0, 0, 255).astype(np.uint8)
    off = np.abs(_grey_u8(rgb, unit).astype(int) - want)
    assert off.max() <= 1 and off.mean() < 0.01  # grey rounded to the uint16 step moves a few codes by one


def test_a_burst_without_gaps_says_its_gap_is_zero_not_minus_zero():
    """Frames exposed for their whole period leave no gap; the float difference of their times can
    come out a hair below zero, which the sidecar must not print as -0.0 (a real overlap still
    shows as negative)."""
    import json

    from sssi_capture.blurfill import AutoBlurFill
    from sssi_capture.frames import AlignedFrame

    img = np.zeros((8, 8), np.uint16)
    fill = AutoBlurFill(BlurConfig())
    try:
        a = AlignedFrame(0, 0.1, 0.2, img, 65535.0, img.astype(np.float32), 1)
        b = AlignedFrame(1, 0.3, 0.2, img, 65535.0, img.astype(np.float32), 1)
        assert (0.3 - 0.1) - 0.2 < 0  # the float difference itself is below zero
        fill._gap(a, b)
        c = AlignedFrame(2, 0.45, 0.2, img, 65535.0, img.astype(np.float32), 1)  # overlaps b by 0.05 s
        fill._gap(b, c)
    finally:
        fill.close()
    assert json.dumps([g["gap_s"] for g in fill.gaps]) == "[0.0, -0.05]"
    assert all(g["skipped"] == "no gap worth filling" for g in fill.gaps)
