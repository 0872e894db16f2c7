"""Large regions that move as one (rigid.py): the background of a subject-tracked pan, filled by
whole-region affine warps instead of the general per-pixel renderer."""
import math

import cv2
import numpy as np
import pytest

from sssi_capture import rigid
from sssi_capture.blurfill import BlurConfig, make_blur_fill
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import IncrementalStacker, StackConfig
from sssi_capture.subject import KeepSubject

from conftest import psnr

HS, WS = 120, 160


def _affine_flow(m: np.ndarray) -> np.ndarray:
    yy, xx = np.mgrid[0:HS, 0:WS].astype(np.float32)
    grid = np.dstack([xx, yy])
    return (cv2.transform(grid.reshape(-1, 1, 2), m[:2]).reshape(HS, WS, 2) - grid).astype(np.float32)


def _fit(fa, fb, **kw):
    ones = np.ones((HS, WS), np.float32)
    args = dict(box=(0, 2 * HS, 0, 2 * WS), still_px=0.5, tol_px=0.75, min_share=0.8, max_turn_deg=5.0)
    args.update(kw)
    return rigid.fit_rigid(fa, fb, ones, ones, **args)


def _pan_matrix(turn_deg=0.5, dx=6.0, dy=1.5):
    t = math.radians(turn_deg)
    c = np.array([WS / 2, HS / 2])
    m = np.eye(3)
    m[:2, :2] = [[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]]
    m[:2, 2] = c - m[:2, :2] @ c + [dx, dy]
    return m


def test_fit_finds_the_affine_map_and_leaves_the_blob_that_moves_otherwise_out():
    m = _pan_matrix()
    fa, fb = _affine_flow(m), _affine_flow(np.linalg.inv(m))
    fa[40:70, 60:100] = 0.0  # a subject that stays put while the background pans past
    fb[40:70, 60:100] = 0.0
    got = _fit(fa, fb)
    assert got is not None and got.inlier_share > 0.9
    assert np.abs(got.matrix - m).max() < 1e-3
    assert got.turn_deg == pytest.approx(0.5, abs=1e-3)
    # Members: 0 on the blob, 1 away from it (the soft seam is 1 flow px wide).
    assert got.member_a[45:65, 65:95].max() < 1e-3 and got.member_b[45:65, 65:95].max() < 1e-3
    assert got.member_a[:30].min() > 0.999 and got.member_a[80:].min() > 0.999
    # Flow scale -> image px (the region was resized by 2): the same motion at twice the scale.
    p = np.array([10.0, 20.0, 1.0])
    q_flow = got.matrix @ (p / [2, 2, 1] - [0.25, 0.25, 0])  # image px -> flow px (pixel centres)
    assert got.matrix_full @ p == pytest.approx(np.r_[(q_flow[:2] + 0.25) * 2, 1.0], abs=1e-6)


def test_fit_refuses_a_turn_and_two_motions():
    m = _pan_matrix(turn_deg=8.0)
    assert _fit(_affine_flow(m), _affine_flow(np.linalg.inv(m))) is None  # the arcs' business
    m1, m2 = _pan_matrix(dx=6.0), _pan_matrix(dx=-6.0)
    fa, fb = _affine_flow(m1), _affine_flow(np.linalg.inv(m1))
    fa[:, WS // 2:], fb[:, WS // 2:] = _affine_flow(m2)[:, WS // 2:], _affine_flow(np.linalg.inv(m2))[:, WS // 2:]
    assert _fit(fa, fb) is None  # half one way, half the other: no one map for the region


@pytest.mark.parametrize("turn_deg, dx, dy, cell, trail", [
    (0.5, 9.0, 1.5, 16, False), (0.5, 9.0, 1.5, 1, True), (0.0, -12.0, 1.5, 1, True), (0.0, 10.5, -6.5, 1, True),
    (4.0, 7.0, 1.5, 1, False),  # a turn: the displacement strays by 5 px over the region, the margin with it
])
def test_deviation_boxes_hold_every_weight_that_is_not_the_plain_share(turn_deg, dx, dy, cell, trail):
    """Outside the boxes the renderer uses the plain (1 - tau, tau) shares in one scalar pass: so
    there the exact per-pixel weights must be those shares, at every in-between time. With cells
    of one pixel the boxes are the swept mask itself, so the sweep's direction, length and margin
    are checked without the cells' slack; and a mover's boxes follow its trail, well inside the
    square of the motion's length around it."""
    m = _pan_matrix(turn_deg=turn_deg, dx=dx, dy=dy)
    fa, fb = _affine_flow(m), _affine_flow(np.linalg.inv(m))
    # movers of their own: one in A only, one in B only (A's pixels sweep along the motion, B's
    # against it), one in both, a little apart
    fa[10:22, 20:35] = 0.0
    fb[50:62, 110:125] = 0.0
    fa[90:102, 60:75] = 0.0
    fb[92:104, 64:79] = 0.0
    motion = _fit(fa, fb)
    boxes = rigid.deviation_boxes(motion, cell=cell)
    inside = np.zeros((HS, WS), bool)
    for x0, y0, x1, y1 in boxes:
        assert not inside[y0:y1, x0:x1].any()  # disjoint: no weight is added twice
        inside[y0:y1, x0:x1] = True
    assert 0 < inside.mean() < 0.6
    if trail:  # against the square of the motion's length around every pixel that does not follow
        off = cv2.compare(np.minimum(motion.member_a, motion.member_b), 1.0 - 1e-6, cv2.CMP_LT)
        r = int(math.ceil(rigid.largest_displacement(motion, HS, WS))) + 2
        square = cv2.dilate(off, np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0
        assert inside.sum() < 0.8 * square.sum()
    for tau in np.linspace(0.02, 0.98, 25):
        w_a, w_b, _ = rigid.inbetween_weights(motion, tau, 0.01, (0, 0, WS, HS))
        dev = np.dstack([w_a - np.float32(0.01 * (1 - tau)), w_b - np.float32(0.01 * tau)])
        assert np.abs(dev[~inside]).max() < 1e-7  # float32 rounding of 0.01 x (1 - tau)
        assert np.abs(dev[inside]).max() > 1e-3  # and the boxes do hold weights that differ
        # a box's own field is the whole frame's, cut out
        x0, y0, x1, y1 = boxes[0]
        part = rigid.inbetween_weights(motion, tau, 0.01, boxes[0])[:2]
        assert np.abs(np.dstack(part) - np.dstack([w_a, w_b])[y0:y1, x0:x1]).max() < 1e-6


@pytest.mark.parametrize("box, rows, cols", [
    ((0, 240, 0, 320), (0, 240), 256),  # flow scale 2, the whole region in one band
    ((17, 258, 23, 344), (60, 191), 256),  # a region inside the frame, one band of it: 241 px / 120 flow px
    ((17, 258, 23, 344), (17, 258), 40),  # the columns' weights in several products
])
def test_deviation_patches_hold_every_pixel_whose_upsampled_weight_is_not_the_plain_share(box, rows, cols,
                                                                                          monkeypatch):
    """The renderer adds each read at its plain share over the whole band, then only in the patches
    the upsampled field's difference from it: so the patches must be disjoint (nothing added twice)
    and hold every pixel that bilinear upsampling lets a box's weights reach, the box's edges
    included (here the weights differ right up to them), and ``field_patch`` must give the
    region-wide upsampling's values there."""
    monkeypatch.setattr(rigid, "PATCH_COLUMNS", cols)
    y0, y1, x0, x1 = box
    hs, ws = 120, 160
    rng = np.random.default_rng(3)
    share = 0.25
    field = np.full((hs, ws), share, np.float32)
    dboxes = [(0, 0, 32, 32), (32, 32, 96, 64), (64, 64, 96, 96), (128, 96, 160, 120), (96, 0, 128, 16)]
    for bx0, by0, bx1, by1 in dboxes:  # touching at corners and edges, and at the region's edges
        field[by0:by1, bx0:bx1] = rng.random((by1 - by0, bx1 - bx0), dtype=np.float32)
    patches = rigid.deviation_patches(dboxes, box, (hs, ws), rows)
    got = np.full((rows[1] - rows[0], x1 - x0), share, np.float64)
    seen = np.zeros(got.shape, bool)
    for r0, r1, c0, c1 in patches:
        assert rows[0] <= r0 < r1 <= rows[1] and x0 <= c0 < c1 <= x1
        sl = (slice(r0 - rows[0], r1 - rows[0]), slice(c0 - x0, c1 - x0))
        assert not seen[sl].any()  # disjoint
        seen[sl] = True
        got[sl] += rigid.field_patch(field, rigid.patch_taps(box, (hs, ws), (r0, r1, c0, c1))) - share
    want = _bilinear_up(field[..., None], y1 - y0, x1 - x0)[rows[0] - y0:rows[1] - y0, :, 0]
    assert np.abs(got - want).max() < 1e-6
    assert seen.mean() < 0.75  # the patches are the boxes' neighbourhoods, not one bounding box


@pytest.fixture(scope="module")
def pan_frames():
    cfg = SimConfig(width=640, height=480, n_frames=8, sprite=True, pan=True, shake_px=4, seed=1)
    scene = Scene(cfg)
    return scene, [scene.frame(k) for k in range(cfg.n_frames)]


def _subject_stack(frames, cfg):
    fill = make_blur_fill("auto", cfg)
    st = IncrementalStacker(StackConfig(align_to="subject"), observer=fill)
    for f in frames:
        assert st.add(f).accepted
    plain = st.finish()
    keep = KeepSubject(plain.image, st.subject_region())
    img, stats = fill.finish(plain)
    return keep.apply(img), stats


def test_pan_background_by_affine_warps_as_good_as_the_general_renderer(pan_frames):
    """Aligned to the subject, the whole background pans: every gap's region is rendered by the
    affine warps, and the result against the tracking camera's truth is within 0.5 dB of the
    general renderer's on the background (measured: 54.6 against 54.7 dB), the subject unchanged,
    and the streak as smooth along the pan."""
    scene, frames = pan_frames
    truth = scene.tracking_truth()
    fast, stats = _subject_stack(frames, BlurConfig())
    general, stats_g = _subject_stack(frames, BlurConfig(rigid=False))
    regions = [r for g in stats["gaps"] for r in g.get("regions", [])]
    assert regions and all(r["trajectory"] == "affine" and 0 <= r["off_map_fraction"] < 0.5 for r in regions)
    assert stats["trajectory"]["affine"] == len(regions) == len(frames) - 1
    assert not any(r["trajectory"] == "affine" for g in stats_g["gaps"] for r in g.get("regions", []))
    x, y, w, h = scene.sprite_box()
    yy, xx = np.mgrid[0:truth.shape[0], 0:truth.shape[1]]
    r = np.hypot(xx - (x + w / 2), yy - (y + h / 2))
    back = np.zeros(truth.shape, bool)
    back[40:-40, 60:-60] = True
    back &= r > scene.sprite_r + 8
    disc = r < scene.sprite_r - 2
    assert psnr(fast, truth, back) >= psnr(general, truth, back) - 0.5
    assert psnr(fast, truth, disc) >= psnr(general, truth, disc) - 0.05

    def along(img):
        d = np.diff(cv2.GaussianBlur(img, (0, 0), 1.0), axis=1)
        return float(np.mean(d[back[:, 1:] & back[:, :-1]] ** 2))
    assert along(fast) < 1.1 * along(general) and along(fast) < 1.3 * along(truth)


def _bilinear_up(field, H, W):
    """A flow-scale field at every image pixel: exact bilinear weights, pixel centres matched (flow px
    u is image px (u + 0.5) * s - 0.5), edges held."""
    hs, ws = field.shape[:2]
    py = np.clip((np.arange(H) + 0.5) * hs / H - 0.5, 0, hs - 1)
    px = np.clip((np.arange(W) + 0.5) * ws / W - 0.5, 0, ws - 1)
    y0, x0 = np.floor(py).astype(int), np.floor(px).astype(int)
    y1, x1 = np.minimum(y0 + 1, hs - 1), np.minimum(x0 + 1, ws - 1)
    fy, fx = (py - y0)[:, None, None], (px - x0)[None, :, None]
    f = field.astype(np.float64)
    top = f[y0][:, x0] * (1 - fx) + f[y0][:, x1] * fx
    bottom = f[y1][:, x0] * (1 - fx) + f[y1][:, x1] * fx
    return top * (1 - fy) + bottom * fy


def _pan_pair(H, W, ff, color, dtype, box=None):
    """A textured frame A and B = A moved by a pan (a slight turn too), both at full resolution;
    the map at flow scale (of the region ``box``, default the whole frame, resized by ``ff``) and at
    image scale."""
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.random((H, W, 3) if color else (H, W)).astype(np.float32), (0, 0), 2.0)
    tex = (tex - tex.min()) / np.ptp(tex)
    unit = 1.0 if dtype == np.float32 else 65535.0
    a_img = (tex * 0.8 * unit).astype(dtype)
    y0, y1, x0, x1 = box or (0, H, 0, W)
    hs, ws = (y1 - y0) // ff, (x1 - x0) // ff
    t, c = math.radians(0.6), np.array([ws / 2, hs / 2])
    m = np.eye(3)
    m[:2, :2] = [[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]]
    m[:2, 2] = c - m[:2, :2] @ c + [5.0, 1.5]
    sx, sy = (x1 - x0) / ws, (y1 - y0) / hs  # pixel centres: flow px u is image px x0 + (u + 0.5) * s - 0.5
    to_full = np.array([[sx, 0, x0 + 0.5 * sx - 0.5], [0, sy, y0 + 0.5 * sy - 0.5], [0, 0, 1]])
    m_full = to_full @ m @ np.linalg.inv(to_full)
    b_img = cv2.warpAffine(a_img, np.linalg.inv(m_full)[:2], (W, H), borderMode=cv2.BORDER_REPLICATE)
    return a_img, b_img, unit, m, m_full, hs, ws


@pytest.mark.parametrize("H, W, color, dtype, tile, box", [
    (240, 320, False, np.uint16, 1536, None),  # flow scale 2 exactly, one tile
    (241, 321, False, np.uint16, 1536, None),  # not a multiple of the flow scale: 241 / 120 px a flow px
    (241, 321, True, np.float32, 100, None),  # colour, float frames (unit 1), bands of 31 rows (in parallel)
    (240, 320, True, np.uint16, 1536, None),  # colour in one band: the shares, and the patches' differences
    (300, 400, False, np.uint16, 1536, (20, 261, 30, 351)),  # a region inside the frame, one band
    (300, 400, True, np.uint16, 1536, (20, 261, 30, 351)),  # ... colour
    (300, 400, True, np.uint16, 100, (21, 262, 33, 353)),  # ... in bands, colour
    (300, 400, False, np.uint16, 300, (20, 261, 30, 351)),  # one band, but the frame is more than a tile
])
@pytest.mark.parametrize("at_once", [8, 2])  # 2: the in-betweens (3) in two lots
def test_affine_render_gives_the_general_formulas_for_a_rigid_motion(H, W, color, dtype, tile, box, at_once,
                                                                     monkeypatch):
    """The correction the affine warps write is, pixel for pixel, what the general renderer's
    formulas give for that motion: per in-between the reads weighted ``rel * wa / den`` (the weights
    made at flow scale and upsampled bilinearly over the whole region), the cross-fade ``(1 - rel)``
    shares, stored as the difference from the plain sum ``half * (A + B)``. A subject (a disc that
    does not follow the map) spans several rows of weighted boxes, so boxes meet along its inside.
    A region inside the frame is written there only, read from the whole frames."""
    from sssi_capture.blurfill import AutoBlurFill
    from sssi_capture.frames import AlignedFrame

    monkeypatch.setattr("sssi_capture.blurfill.RIGID_PASSES", at_once)
    cfg = BlurConfig(flow_short_side=120, max_tile_px=tile)
    ff = 2
    a_img, b_img, unit, m, m_full, hs, ws = _pan_pair(H, W, ff, color, dtype, box)
    box = box or (0, H, 0, W)
    y0, y1, x0, x1 = box
    sl = (slice(y0, y1), slice(x0, x1))
    yy, xx = np.mgrid[0:hs, 0:ws]
    disc = (np.hypot(xx - 0.45 * ws, yy - 0.5 * hs) < 0.3 * min(hs, ws)).astype(np.float32)
    member = cv2.GaussianBlur(1 - disc, (0, 0), 1.0)
    motion = rigid.RigidMotion(m, m_full, member.copy(), member.copy(), 0.9, 0.6)
    assert len(rigid.deviation_boxes(motion)) >= 2  # boxes that meet inside the disc
    dt, e = 0.04, 0.01
    gap = dt - e
    corners = np.array([[0, 0, 1], [ws, 0, 1], [0, hs, 1], [ws, hs, 1]], float).T
    reach = float(np.sqrt(((m @ corners - corners)[:2] ** 2).sum(axis=0)).max()) * ff
    fill = AutoBlurFill(cfg)
    try:
        fill._render_rigid(AlignedFrame(0, 0.0, e, a_img, unit, None, 1), AlignedFrame(1, dt, e, b_img, unit, None, 1),
                           box, motion, reach, dt, e, gap, {}, hs, ws)
        got = fill._correction
        _s, taus, wt = fill._inbetween_times(reach, dt, e, gap)
        assert len(taus) > at_once or at_once == 8  # lots of 2: more than one lot
    finally:
        fill.close()
    # The general renderer's formulas for this motion, over the whole region at once.
    want = np.zeros(a_img.shape, np.float64)
    cross = np.zeros((hs, ws, 2), np.float32)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP

    def per_channel(f):
        return (f[..., 0:1], f[..., 1:2]) if color else (f[..., 0], f[..., 1])
    for tau in map(float, taus):
        back = np.linalg.inv((1 - tau) * np.eye(3) + tau * m)  # in-between -> A, flow scale
        oa = cv2.warpAffine(member, back[:2], (ws, hs), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        ob = cv2.warpAffine(member, (m @ back)[:2], (ws, hs), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        wa, wb = (1 - tau) * oa, tau * ob
        rel = np.clip(np.maximum(oa, ob), 0, 1)
        den = wa + wb + 1e-6
        weights = np.dstack([wt * rel * wa / den, wt * rel * wb / den]).astype(np.float32)
        cross[..., 0] += wt * (1 - rel) * (1 - tau)
        cross[..., 1] += wt * (1 - rel) * tau
        w_a, w_b = per_channel(_bilinear_up(weights, y1 - y0, x1 - x0))
        back_full = np.linalg.inv((1 - tau) * np.eye(3) + tau * m_full)
        read_a = cv2.warpAffine(a_img, back_full[:2], (W, H), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        read_b = cv2.warpAffine(b_img, (m_full @ back_full)[:2], (W, H), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        want[sl] += (read_a[sl] * w_a + read_b[sl] * w_b) / unit
    c_a, c_b = per_channel(_bilinear_up(cross, y1 - y0, x1 - x0))
    half = 0.5 * gap
    want[sl] += (a_img[sl] * (c_a - half) + b_img[sl] * (c_b - half)) / unit
    scale = float(np.abs(want).max())
    assert scale > 1e-3
    err = float(np.abs(got - want).max()) / scale
    assert err < 1e-4, f"the affine render is {err:.2%} of the correction's range off the general formulas"


class _Keep:
    """An observer that keeps copies of the aligned frames, to feed a fill by hand."""

    def __init__(self):
        self.frames = []

    def observe(self, f):
        from sssi_capture.frames import AlignedFrame
        self.frames.append(AlignedFrame(f.index, f.t_mid_s, f.exposure_s, f.image.copy(), f.unit,
                                        f.grey_small.copy(), f.factor))


def _fill_by_hand(frames, pan_goes_on=True, **config):
    from sssi_capture.blurfill import AutoBlurFill
    fill = AutoBlurFill(BlurConfig(**config))
    if not pan_goes_on:
        fill._pan_goes_on = lambda *args: False
    try:
        for f in frames:
            fill._take(f)
    finally:
        fill.close()
    return fill


@pytest.fixture(scope="module")
def pan_aligned(pan_frames):
    keep = _Keep()
    st = IncrementalStacker(StackConfig(align_to="subject"), observer=keep)
    for f in pan_frames[1]:
        assert st.add(f).accepted
    return keep.frames


def test_a_pan_that_goes_on_keeps_its_region_without_looking_for_movers_again(pan_aligned):
    """From the second gap of a subject-tracked pan on, the last gap's one affine region is filled
    again straight away: the same correction as looking for the movers first gives (the region
    found is the same), without that search (at the same flow scale: see the next test)."""
    fast = _fill_by_hand(pan_aligned, rigid_flow_short_side=540)
    slow = _fill_by_hand(pan_aligned, pan_goes_on=False)
    said = [[r.get("found_by") for r in g["regions"]] for g in fast.gaps]
    assert said[0] == [None] and all(s == ["the previous gap's region"] for s in said[1:]), said
    assert all("moving_fraction" not in g for g in fast.gaps[1:])  # the movers were not looked for
    assert all(r.get("found_by") is None and r["trajectory"] == "affine" for g in slow.gaps for r in g["regions"])
    assert [g["regions"][0]["box_yx"] for g in fast.gaps] == [g["regions"][0]["box_yx"] for g in slow.gaps]
    assert np.abs(fast._correction - slow._correction).max() <= 1e-6 * np.abs(slow._correction).max()


def test_a_pan_that_goes_on_is_fitted_on_coarser_flow_about_as_well(pan_frames):
    """The gaps after the first check and fit the pan's region on flow at half the usual resolution
    (``rigid_flow_short_side``); against the tracking camera's truth the result stays within 0.3 dB
    of the usual scale's, on the background and over the whole frame (measured: 0.01 and 0.07 dB)."""
    scene, frames = pan_frames
    truth = scene.tracking_truth()
    coarse, stats = _subject_stack(frames, BlurConfig())
    usual, stats_u = _subject_stack(frames, BlurConfig(rigid_flow_short_side=540))
    sizes = [g["regions"][0]["flow_size"] for g in stats["gaps"]]
    assert sizes[0] == [640, 480] and all(s == [320, 240] for s in sizes[1:]), sizes
    assert all(g["regions"][0]["flow_size"] == [640, 480] for g in stats_u["gaps"])
    x, y, w, h = scene.sprite_box()
    yy, xx = np.mgrid[0:truth.shape[0], 0:truth.shape[1]]
    back = np.zeros(truth.shape, bool)
    back[40:-40, 60:-60] = True
    back &= np.hypot(xx - (x + w / 2), yy - (y + h / 2)) > scene.sprite_r + 8
    every = np.ones(truth.shape, bool)
    print("dB coarse, usual: back", psnr(coarse, truth, back), psnr(usual, truth, back),
          "all", psnr(coarse, truth, every), psnr(usual, truth, every))
    assert psnr(coarse, truth, back) >= psnr(usual, truth, back) - 0.3
    assert psnr(coarse, truth, every) >= psnr(usual, truth, every) - 0.3


def test_a_pan_that_stops_is_looked_for_again(pan_aligned):
    """When the region no longer moves (the camera held still), nothing is filled on the last gap's
    say-so: the movers are looked for again, and the pan's region is forgotten."""
    from dataclasses import replace
    a, b = pan_aligned[0], pan_aligned[1]
    still = replace(b, index=2, t_mid_s=2 * b.t_mid_s - a.t_mid_s)  # B again, one period later
    fill = _fill_by_hand([a, b, still])
    assert fill.gaps[0]["regions"][0]["trajectory"] == "affine"
    last = fill.gaps[1]
    assert "moving_fraction" in last and not last.get("regions")  # looked again; nothing moves
    assert fill._pan_box is None


def _block_frames(n=5, step_px=14):
    """A large textured block (35 % of the frame) moving right over a still textured background:
    one region that moves as one, but not the whole frame, so its box moves with it."""
    from sssi_capture.frames import AlignedFrame
    H, W = 480, 640
    rng = np.random.default_rng(3)

    def texture(h, w, sigma):
        t = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), sigma)
        return (t - t.min()) / np.ptp(t)
    bg, blk = 0.2 + 0.3 * texture(H, W, 3.0), 0.4 + 0.5 * texture(300, 360, 2.0)
    frames = []
    for k in range(n):
        img = bg.copy()
        img[90:390, 40 + step_px * k:400 + step_px * k] = blk
        u16 = (img * 60000).astype(np.uint16)
        frames.append(AlignedFrame(k, 0.005 + 0.04 * k, 0.01, u16, 65535.0, u16.astype(np.float32) / 256, 1))
    return frames


def test_a_large_mover_that_moves_on_is_looked_for_again():
    """The shortcut is for a region that cannot move out of its box (a pan's background, the whole
    frame): a large block that moves as one across a still background leaves its last box, and
    filling that box again would leave the block's leading part unfilled. Its box is found again
    each gap, so the correction is the one the search gives."""
    frames = _block_frames()
    fast = _fill_by_hand(frames)
    slow = _fill_by_hand(frames, pan_goes_on=False)
    boxes = [g["regions"][0]["box_yx"] for g in slow.gaps]
    assert all(g["regions"][0]["trajectory"] == "affine" for g in slow.gaps)
    assert boxes[-1][1] > boxes[0][1] + 28  # the block's box moves on with it
    assert [g["regions"][0]["box_yx"] for g in fast.gaps] == boxes
    assert all(r.get("found_by") is None for g in fast.gaps for r in g["regions"])
    assert np.abs(fast._correction - slow._correction).max() <= 1e-6 * np.abs(slow._correction).max()


def test_a_pan_across_a_gap_too_short_for_its_motion_is_not_filled(pan_aligned):
    """The shortcut keeps the search's ``min_gap_motion_px``: a gap of 2 % of the period, across
    which the pan (~16 px a period) moves ~0.3 px, is left to the plain sum, as the search leaves it."""
    from dataclasses import replace
    a, b, c = pan_aligned[:3]
    period = b.t_mid_s - a.t_mid_s
    b = replace(b, exposure_s=0.975 * period)  # gap (b, c): period - (0.975 + 0.985) / 2 period
    c = replace(c, exposure_s=0.985 * period)
    assert 0.01 < 1 - 0.5 * (b.exposure_s + c.exposure_s) / period < 0.03
    fill = _fill_by_hand([a, b, c])
    assert fill.gaps[0]["regions"][0]["trajectory"] == "affine"  # the pan's region, kept for the next gap
    short = fill.gaps[1]
    assert "nothing to fill" in short.get("skipped", "") and not short.get("regions"), short
