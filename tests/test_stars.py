"""Star fields: the simulated star field's truths, star detection and matching, and the stacker's
star registration (dim fields, long drift, field rotation, slews, clouds, quality rejection)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from sssi_capture.align import corner_rms_error
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import IncrementalStacker, StackConfig, TwoStage
from sssi_capture.stars import Stars, detect_stars, grey, match_stars

W, H = 640, 480


def star_scene(**kw) -> Scene:
    base = dict(width=W, height=H, n_frames=40, exposure_s=5.0, interval_s=45.0, bit_depth=16)
    return Scene(SimConfig(**{**base, **kw}))


def stack(scene: Scene, **cfg) -> tuple[IncrementalStacker, list]:
    st = IncrementalStacker(StackConfig(**cfg))
    reps = TwoStage(st).run(scene.frame(k) for k in range(scene.cfg.n_frames))
    return st, reps


def error_px(scene: Scene, rep, ref_seq: int = 0) -> float:
    """Corner RMS error of a frame's map against the truth, relative to the stack's reference."""
    true = scene.true_transform(rep.seq) @ np.linalg.inv(scene.true_transform(ref_seq))
    return corner_rms_error(np.array(rep.matrix), true[:2], (scene.cfg.height, scene.cfg.width))


# --- the simulated star field -----------------------------------------------------------------
def test_star_field_off_by_default_and_levels_differ():
    assert SimConfig().stars is None and Scene(SimConfig(width=64, height=64)).starfield is None
    dim, bright = star_scene(stars="dim"), star_scene(stars="bright")
    n_dim = [dim.starfield.n_above(k) for k in range(0, 40, 8)]
    n_bright = [bright.starfield.n_above(k) for k in range(0, 40, 8)]
    assert all(5 <= n <= 25 for n in n_dim), n_dim  # a dim field: a dozen stars above 5 sigma
    assert all(n >= 100 for n in n_bright), n_bright
    with pytest.raises(ValidationError):
        SimConfig(stars="medium")


def test_detected_stars_sit_where_the_truth_puts_them():
    sc = star_scene(stars="bright", star_drift_px_s=(0.3, -0.1), star_fwhm_px=3.0)
    k = 7
    found = detect_stars(grey(sc.frame(k).pixels).astype(np.float32) / 65535)
    xy, peak = sc.starfield.positions(k)
    strong = xy[peak > 20 * sc.starfield.noise_sigma(k)]
    strong = strong[(strong[:, 0] > 8) & (strong[:, 0] < W - 8) & (strong[:, 1] > 8) & (strong[:, 1] < H - 8)]
    d = np.linalg.norm(strong[:, None, :] - found.xy[None, :, :], axis=2).min(axis=1)
    assert np.median(d) < 0.15 and np.mean(d < 1.0) > 0.9, (np.median(d), np.mean(d < 1.0))
    assert abs(found.median_fwhm_px - 3.0) < 0.3
    assert abs(found.background - 0.01) < 0.001


def test_hot_pixels_are_not_stars():
    rng = np.random.default_rng(1)
    img = rng.normal(0.02, 0.002, (300, 400)).astype(np.float32)
    ys, xs = rng.integers(10, 290, 40), rng.integers(10, 390, 40)
    img[ys, xs] = 0.5  # single hot pixels
    assert len(detect_stars(img)) == 0


def _stars(xy: np.ndarray, flux: np.ndarray) -> Stars:
    order = np.argsort(-flux)
    return Stars(xy[order], flux[order], flux[order], np.full(len(xy), 3.0), 0.0, 1.0)


def test_matcher_finds_a_large_rotation_and_shift_and_refuses_unrelated_fields():
    rng = np.random.default_rng(2)
    xy = rng.uniform(0, 1000, (60, 2))
    flux = rng.pareto(1.5, 60) + 1
    th = math.radians(97.0)
    r = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    moved = xy @ r.T + [650.0, -420.0]
    keep = rng.random(60) > 0.3  # a third lost off the edge
    extra = rng.uniform(0, 1000, (10, 2))  # and stars the reference never saw
    cur = _stars(np.vstack([moved[keep], extra]), np.concatenate([flux[keep], rng.pareto(1.5, 10) + 1]))
    m = match_stars(_stars(xy, flux), cur)
    assert m is not None and m.matched >= 0.9 * keep.sum()
    np.testing.assert_allclose(m.matrix[:, :2], r, atol=1e-9)
    np.testing.assert_allclose(m.matrix[:, 2], [650.0, -420.0], atol=1e-6)
    other = _stars(rng.uniform(0, 1000, (60, 2)), rng.pareto(1.5, 60) + 1)
    assert match_stars(_stars(xy, flux), other) is None


# --- registration ----------------------------------------------------------------------------
def test_dim_field_registers_every_frame_with_8_stars_above_5_sigma():
    """The target: on a dim field (a dozen stars above 5 sigma, Siril's "not enough stars"
    territory) with 300 px of drift, every frame with at least 8 such stars is registered."""
    sc = star_scene(stars="dim", star_drift_px_s=(0.16, 0.06))  # ~300 px over 30 minutes
    st, reps = stack(sc)
    eligible = [r for r in reps if sc.starfield.n_above(r.seq) >= 8]
    assert len(eligible) >= 20
    assert all(r.accepted for r in eligible), [(r.seq, r.reason, r.detail) for r in eligible if not r.accepted]
    errs = [error_px(sc, r) for r in reps if r.accepted]
    assert max(errs) < 1.0 and np.mean(errs) < 0.35, (max(errs), np.mean(errs))
    assert reps[-1].shift_px > 280
    assert all(r.stars and r.fwhm_px and r.background for r in reps)  # quality figures on every frame
    assert st.finish().registration["stars"]["star_field"] is True


def test_bright_field_drift_far_beyond_the_gradient_search_range():
    sc = star_scene(stars="bright", star_drift_px_s=(0.16, 0.06))
    st, reps = stack(sc)
    assert all(r.accepted for r in reps), [(r.seq, r.reason) for r in reps if not r.accepted]
    assert reps[-1].shift_px > 2 * st._aligner.max_shift_px  # 300 px against a 120 px search range
    errs = [error_px(sc, r) for r in reps]
    assert max(errs) < 0.2, max(errs)
    assert all(r.registered_by in ("stars", "stars+gradient") for r in reps[1:])


def test_the_gradient_refines_a_bright_field_where_it_agrees_with_the_stars():
    sc = Scene(SimConfig(width=480, height=360, n_frames=12, exposure_s=5.0, interval_s=45.0, bit_depth=16,
                         stars="bright", star_drift_px_s=(0.1, 0.05)))
    _, reps = stack(sc)
    refined = [r for r in reps if r.registered_by == "stars+gradient"]
    assert len(refined) >= 8
    assert np.mean([error_px(sc, r) for r in refined]) < 0.05  # the stars alone: ~0.06 px


@pytest.mark.parametrize("level,tol_px", [("dim", 1.0), ("bright", 0.2)])
def test_field_rotation_of_20_degrees_about_an_off_centre_point(level, tol_px):
    sc = star_scene(stars=level, star_rotation_dps=20.0 / (39 * 45.0), star_rotation_center=(0.3, 0.6))
    _, reps = stack(sc)
    ok = [r for r in reps if sc.starfield.n_above(r.seq) >= 8]
    assert all(r.accepted for r in ok), [(r.seq, r.reason) for r in ok if not r.accepted]
    assert abs(reps[-1].rotation_deg - 20.0) < 0.1
    assert max(error_px(sc, r) for r in reps if r.accepted) < tol_px


def test_a_slew_ends_the_stack_and_starts_a_new_one_on_the_new_field():
    sc = star_scene(stars="bright", n_frames=24, star_slew_frame=12, star_drift_px_s=(0.1, 0.0))
    st, reps = stack(sc, slew_frames=3)
    assert len(st.segments) == 1
    first = st.segments[0]
    assert first.accepted == 12 and first.registration["ended_by"] == "slew"
    assert [r.reason for r in first.reports[12:]] == ["no_star_match"] * 2  # 12 and 13 counted, 14 restarts
    res = st.finish()
    assert res.reference_seq == 14 and res.accepted == 10
    assert "slew" in reps[14].detail
    assert max(error_px(sc, r, ref_seq=14) for r in res.reports if r.accepted) < 0.2


def test_after_a_slew_the_rejecting_merge_starts_again():
    """The new field's stack rejects its outliers about as a stack of those frames alone does (their
    registrations differ a little): the merge's extremes and sums are not carried over from the
    field before the slew (which left it rejecting 30x fewer)."""
    from sssi_capture.sim.sensor import SensorConfig

    sc = star_scene(stars="bright", n_frames=30, star_slew_frame=12, star_drift_px_s=(0.1, 0.0),
                    sensor=SensorConfig(trail_frames=(20,)))
    st, _ = stack(sc, slew_frames=3, merge="kappa-sigma")
    res = st.finish()
    assert res.reference_seq == 14 and len(st.segments) == 1
    alone = IncrementalStacker(StackConfig(merge="kappa-sigma"))
    for k in range(14, 30):
        alone.add(sc.frame(k))
    want = alone.finish().merge
    assert want["samples_rejected_high"] > 300  # the trail, at least
    assert res.merge["samples_rejected_high"] == pytest.approx(want["samples_rejected_high"], rel=0.15)
    assert res.merge["samples_rejected_low"] == pytest.approx(want["samples_rejected_low"], rel=0.15, abs=200)


def test_clouds_and_bad_seeing_are_rejected_with_a_reason_not_a_crash():
    # (on a dim field, bad seeing spreads the few stars below the threshold: few_stars too)
    sc = star_scene(stars="bright", n_frames=12, star_cloud_frames=(3, 4), star_blur_frames=(7,))
    st, reps = stack(sc, max_fwhm_px=5.0)
    by = {r.seq: r for r in reps}
    assert by[3].reason == by[4].reason == "few_stars" and "clouds" in by[3].detail
    assert by[7].reason == "poor_fwhm" and "max_fwhm_px" in by[7].detail
    assert by[7].fwhm_px == pytest.approx(7.5, rel=0.15) and by[2].fwhm_px == pytest.approx(3.0, rel=0.1)
    assert all(r.accepted for r in reps if r.seq not in (3, 4, 7))
    assert len(st.segments) == 0  # clouds are not a slew


def test_min_stars_rejects_frames_with_fewer_stars():
    sc = star_scene(stars="dim", n_frames=4)
    _, reps = stack(sc, min_stars=500)
    assert all(r.reason == "few_stars" and "min_stars" in r.detail for r in reps)


def test_a_textured_scene_keeps_the_gradient_path_and_stars_off_keeps_it_on_star_fields():
    sc = Scene(SimConfig(width=320, height=240, n_frames=4))
    _, reps = stack(sc)
    assert all(r.accepted and r.stars is None and r.registered_by is None for r in reps)
    sc = star_scene(stars="bright", n_frames=3)
    _, reps = stack(sc, stars="off")
    assert all(r.stars is None for r in reps)


def test_a_trail_is_not_a_star_field_but_a_star_field_with_a_trail_is():
    """A satellite trail across a dim textured first frame is a row of compact "stars": it must
    not switch the burst to star registration (which then finds no stars in the next frames)."""
    from sssi_capture.sim.sensor import SensorConfig

    dim = Scene(SimConfig(width=W, height=H, n_frames=3, bit_depth=16, brightness=0.12, photons_full=1000.0,
                          seed=11, sensor=SensorConfig(trail_frames=(0,))))
    _, reps = stack(dim)
    assert all(r.accepted and r.stars is None for r in reps), [(r.reason, r.detail) for r in reps]
    sc = star_scene(stars="dim", n_frames=3, sensor=SensorConfig(trail_frames=(0,)))
    _, reps = stack(sc)
    assert all(r.stars is not None for r in reps)


def test_a_truncated_star_frame_is_still_judged_corrupt():
    sc = star_scene(stars="bright", n_frames=3)
    st = IncrementalStacker(StackConfig())
    st.add(sc.frame(0))
    fr = sc.frame(1)
    fr.pixels[fr.pixels.shape[0] // 3:] = 0  # the bottom of the transfer never arrived
    rep = st.add(fr)
    assert rep.reason == "corrupt"
    assert st.add(sc.frame(2)).accepted


def test_a_dark_first_frame_does_not_decide_that_the_session_is_not_a_star_field():
    sc = star_scene(stars="dim", n_frames=4)
    st = IncrementalStacker(StackConfig())
    dark = sc.frame(0)
    dark.pixels[:] = 0  # the cover still on
    assert st.add(dark).reason == "blank"
    reps = [st.add(sc.frame(k)) for k in range(1, 4)]
    assert all(r.accepted for r in reps) and reps[-1].registered_by == "stars"


def test_a_noisy_dark_frame_with_hot_pixels_first_does_not_make_a_daytime_burst_a_star_field():
    """The cap still on: read noise and hot pixels, which the small copy shows as compact sources.
    They do not hold up as stars at full resolution, so they decide nothing; the textured frames
    after them stack on the gradient path (the star path refused every one as few_stars)."""
    sc = Scene(SimConfig(width=W, height=H, n_frames=5, bit_depth=16, seed=3))
    first = sc.frame(0)
    rng = np.random.default_rng(0)
    dark = np.clip(rng.normal(300, 40, first.pixels.shape), 0, 65535).astype(np.uint16)
    ys, xs = rng.integers(0, H, 40), rng.integers(0, W, 40)
    dark[ys, xs] = 8000
    st = IncrementalStacker(StackConfig())
    assert st.add(first.replace(pixels=dark)).reason == "blank"
    reps = [st.add(sc.frame(k)) for k in range(1, 5)]
    assert all(r.accepted and r.stars is None for r in reps), [(r.reason, r.detail) for r in reps]


def test_star_frames_after_a_reference_that_is_no_star_field_are_judged_not_raised():
    """A dark with saturated hot pixels first (the cap still on, or a dark frame in the lights'
    folder): not blank, no star field, so it became the gradient's reference; the star frames
    after it then turned the star path on with no reference stars, and registration raised
    TypeError (the whole stack failed, "registration failed", with only the darks in it). Once
    the reference is taken, the burst stays on its path: every frame gets a report."""
    sc = star_scene(stars="bright", n_frames=4)
    rng = np.random.default_rng(0)
    darks = []
    for k in range(2):
        d = np.clip(rng.normal(1300, 40, (H, W)), 0, 65535).astype(np.uint16)
        d[rng.integers(0, H, 60), rng.integers(0, W, 60)] = 65535
        darks.append(sc.frame(0).replace(pixels=d, seq=k))
    st = IncrementalStacker(StackConfig())
    reps = [st.add(f) for f in darks] + [st.add(sc.frame(k).replace(seq=k + 2)) for k in range(4)]
    assert reps[0].accepted and reps[0].stars is None  # the dark: the reference, as before
    assert len(reps) == 6 and all(r.reason is None or r.detail for r in reps)


def test_a_subject_to_track_and_star_registration_do_not_mix():
    with pytest.raises(ValidationError, match="give one of them"):
        StackConfig(stars="on", align_to="subject")
    sc = star_scene(stars="bright", n_frames=3)
    _, reps = stack(sc, align_to="subject:100,100,200,200")  # auto: a tracked box, not star patterns
    assert all(r.stars is None for r in reps)


def test_hot_pixels_of_an_uncalibrated_bayer_sensor_are_not_stars_and_a_cloudy_frame_is_rejected():
    """No darks (live stacking as it comes): the bilinear demosaic spreads each hot pixel of the
    mosaic over 3x3 pixels, which passed the single-pixel test; fixed to the sensor, they matched
    the reference's own, so a cloudy frame (nothing but them) was stacked at the identity, 28 px
    off the drifting field."""
    from sssi_capture.sim.sensor import SensorConfig

    sc = Scene(SimConfig(width=W, height=H, n_frames=12, exposure_s=5.0, interval_s=6.0, bit_depth=16, color=True,
                         stars="bright", star_drift_px_s=(0.5, 0.2), star_cloud_frames=(9,), seed=11,
                         sensor=SensorConfig(bias=0.02, dark_e_per_s=30.0, hot_pixels=40, hot_e_per_s=2000.0,
                                             bayer="RGGB")))
    st, reps = stack(sc)
    by_seq = {r.seq: r for r in reps}
    assert by_seq[9].reason == "few_stars", (by_seq[9].reason, by_seq[9].stars, by_seq[9].fwhm_px)
    for r in reps:
        if r.accepted and r.seq:
            assert error_px(sc, r) < 0.5, (r.seq, error_px(sc, r))


def test_a_trail_frame_the_gradient_alone_misregisters_is_refused_not_stacked():
    """A satellite trail's pieces crowd the brightest "stars", so the triangles match nothing and
    the gradient alone is tried; on an uncalibrated sensor the pattern fixed to it (dark current,
    hot pixels) held it at the identity (correlation 0.92), and the frame was stacked 16 px off the
    drifting field. Its answer must bring the reference's stars onto this frame's."""
    from sssi_capture.sim.sensor import SensorConfig

    sc = Scene(SimConfig(width=W, height=H, n_frames=8, exposure_s=5.0, interval_s=6.0, bit_depth=16, color=True,
                         stars="bright", star_drift_px_s=(0.5, 0.2), star_rotation_dps=0.005, seed=11,
                         sensor=SensorConfig(bias=0.02, dark_e_per_s=30.0, hot_pixels=40, hot_e_per_s=2000.0,
                                             vignetting=0.3, trail_frames=(5,), bayer="RGGB")))
    st, reps = stack(sc)
    by_seq = {r.seq: r for r in reps}
    assert by_seq[5].accepted is False or error_px(sc, by_seq[5]) < 0.5, (by_seq[5].registered_by,
                                                                       error_px(sc, by_seq[5]))
    assert all(r.accepted for r in reps if r.seq != 5)


def test_a_field_too_sparse_to_register_by_stars_says_so_not_clouds():
    """``stars = "on"`` on a tiny frame (64x64: 2 stars): every frame was refused "clouds, dew or a
    closed cover?", which sends the user outside to look at the sky; with no reference yet, the
    field itself is too sparse, and the fix is the setting."""
    sc = Scene(SimConfig(width=64, height=64, n_frames=3, exposure_s=5.0, interval_s=6.0, bit_depth=16,
                         stars="bright", seed=3))
    st, reps = stack(sc, stars="on")
    assert all(r.reason == "few_stars" for r in reps)
    assert "clouds" not in reps[0].detail and 'stars = "off"' in reps[0].detail, reps[0].detail
    sc = star_scene(stars="bright", n_frames=4, star_cloud_frames=(2,))
    st, reps = stack(sc)
    assert reps[2].reason == "few_stars" and "clouds" in reps[2].detail  # after a reference: clouds


def test_a_star_field_stack_does_not_announce_a_blur_fill_it_skips(tmp_path, capsys):
    # The fill is not run on a star field (said in the summary); the progress must not show it
    # as a stage that ran, nor may the daemon's closing event say it starts.
    import json

    from sssi_capture.cli import main as cli_main
    from sssi_capture.sim.burst import write_burst

    write_burst(SimConfig(width=320, height=240, n_frames=4, stars="bright", bit_depth=16, seed=1,
                          star_drift_px_s=(2.0, 1.0)), tmp_path / "b")
    assert cli_main(["stack", str(tmp_path / "b"), "-o", str(tmp_path / "r.fits")]) == 0
    err = capsys.readouterr().err
    assert "not applied: a star field" in err and "sssi: blur fill (" not in err, err
    assert json.loads((tmp_path / "r.json").read_text())["blur_fill"]["applied"] is False


def test_a_satellite_trail_is_no_star_and_its_frame_is_registered_by_the_stars_around_it():
    """A trail's pieces are the brightest "stars" of its frame (16 times longer than wide): they
    crowded out the real stars from the triangles, so the frame matched nothing and was lost
    (no_star_match), though its stars are all there and kappa-sigma would take the trail out.
    Detections that long form no triangles; the frame registers by its real stars."""
    from sssi_capture.sim.sensor import SensorConfig

    sc = Scene(SimConfig(width=480, height=360, n_frames=8, exposure_s=2.0, interval_s=2.5, bit_depth=16,
                         stars="bright", star_drift_px_s=(0.4, 0.2), seed=7,
                         sensor=SensorConfig(bias=0.02, dark_e_per_s=5.0, hot_pixels=30, trail_frames=(5,), seed=3)))
    trail = detect_stars(grey(sc.frame(5).pixels.astype(np.float32) / 65535))
    clean = detect_stars(grey(sc.frame(4).pixels.astype(np.float32) / 65535))
    assert trail.elongated[:20].sum() >= 15  # the brightest "stars" are the trail's pieces ...
    assert abs(len(trail.round_xy) - len(clean.round_xy)) <= 8  # ... and are all that is marked so
    st, reps = stack(sc)
    by_seq = {r.seq: r for r in reps}
    assert by_seq[5].accepted, (by_seq[5].reason, by_seq[5].detail)
    assert error_px(sc, by_seq[5]) < 0.5 and all(r.accepted for r in reps)


def test_a_map_from_the_gradient_is_checked_against_the_stars_it_brings_onto_the_frames():
    """The gradient alone (no star match) is kept only if its map brings the reference's stars onto
    this frame's, scored as the matcher scores its own maps: a frame 16 px off, held at the
    identity by a pattern fixed to the sensor, is refused; the true map (2x3 or 3x3) is kept."""
    from sssi_capture.starreg import StarRegistrar
    from sssi_capture.stars import map_brings_stars

    rng = np.random.default_rng(4)
    xy = rng.uniform(20, 460, (60, 2))
    flux = np.sort(rng.uniform(1, 10, 60))[::-1]
    ref = Stars(xy, flux, flux, np.full(60, 3.0), 0.03, 0.002)
    shift = np.array([16.0, 7.0])
    cur = Stars(xy + shift + rng.normal(0, 0.2, xy.shape), flux, flux, np.full(60, 3.0), 0.03, 0.002)
    true = np.array([[1.0, 0, shift[0]], [0, 1.0, shift[1]]])
    assert map_brings_stars(true, ref, cur) and map_brings_stars(np.vstack([true, [0, 0, 1]]), ref, cur)
    assert not map_brings_stars(np.eye(3)[:2], ref, cur)
    reg = StarRegistrar()
    reg.reference = ref
    assert reg._stars_agree(true, cur) and not reg._stars_agree(np.eye(3)[:2], cur)
    few = Stars(cur.xy[:5], flux[:5], flux[:5], np.full(5, 3.0), 0.03, 0.002)
    assert reg._stars_agree(np.eye(3)[:2], few)  # too few stars to judge: the gradient's own checks decide
