"""Subject-tracking pan (``--align-to subject``) against the panning simulator's truth."""
import json

import cv2
import numpy as np
import pytest
import tifffile
from pydantic import ValidationError

from sssi_capture.capture import ExposureRequest
from sssi_capture.cli import main as cli_main
from sssi_capture.color import linearize
from sssi_capture.notation import parse_align_to
from sssi_capture.align import project
from sssi_capture.sim.burst import write_burst
from sssi_capture.sim.scene import Scene, SimConfig
from sssi_capture.stacker import IncrementalStacker, StackConfig

from conftest import psnr

PAN = SimConfig(width=640, height=480, n_frames=10, sprite=True, pan=True, shake_px=4, seed=1)


@pytest.fixture(scope="module")
def pan(tmp_path_factory):
    """A panning burst on disk, its scene, the tracking camera's truth and the oracle: the same
    frames registered with the true subject motion (the best any registration could do)."""
    d = tmp_path_factory.mktemp("pan")
    write_burst(PAN, d, truths=False)
    scene = Scene(PAN)
    truth = scene.tracking_truth()
    acc = np.zeros(truth.shape, np.float32)
    for k in range(PAN.n_frames):
        lin = linearize(cv2.imread(str(d / f"frame_{k:04d}.png"), cv2.IMREAD_UNCHANGED), 8, PAN.resolved_encoding)
        acc += cv2.warpAffine(lin, scene.subject_transform(k)[:2].astype(np.float32), truth.shape[::-1],
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    x, y, w, h = scene.sprite_box()
    yy, xx = np.mgrid[0:truth.shape[0], 0:truth.shape[1]]
    r = np.hypot(xx - (x + w / 2), yy - (y + h / 2))
    return {"dir": d, "scene": scene, "truth": truth, "oracle": acc / PAN.n_frames,
            "disc": r < scene.sprite_r - 2, "around": r < scene.sprite_r + 8}


def _stack(pan, tmp_path, name, *flags):
    out = tmp_path / f"{name}.tiff"
    assert cli_main(["stack", str(pan["dir"]), "-o", str(out), *flags]) == 0
    return tifffile.imread(out), json.loads((tmp_path / f"{name}.json").read_text())


def _corners(box):
    """A box's (x, y, w, h) corners, 3x4 homogeneous."""
    x, y, w, h = box
    return np.array([[x, y, 1], [x + w, y, 1], [x, y + h, 1], [x + w, y + h, 1]], float).T


def _corner_rms(matrix, truth_xy, corners):
    """RMS distance (px) between where ``matrix`` puts the corners and where they truly went."""
    return float(np.sqrt(np.mean(np.sum((project(np.array(matrix), corners) - truth_xy) ** 2, axis=0))))


def _along_pan_energy(img, mask):
    """Mean squared difference between neighbours along the pan (x), after a slight blur (sigma 1 px,
    which takes most of the noise and keeps the copies): separate copies of the background, one per
    frame, 16 px apart, put back the edges that a smooth streak has lost."""
    d = np.diff(cv2.GaussianBlur(img, (0, 0), 1.0), axis=1)
    return float(np.mean(d[mask[:, 1:] & mask[:, :-1]] ** 2))


def test_pan_subject_sharp_and_background_streaked(pan, tmp_path):
    """Found automatically: the subject within 1 dB of the best registration could give against the
    tracking camera's truth, where aligning to the background smears it; the background one
    smooth streak (as smooth along the pan as the truth's), where the plain sum shows copies."""
    img, side = _stack(pan, tmp_path, "subject", "--align-to", "subject")
    plain, _ = _stack(pan, tmp_path, "plain", "--align-to", "subject", "--blur-fill", "off")
    bg_img, _ = _stack(pan, tmp_path, "background")
    truth, disc = pan["truth"], pan["disc"]
    best = psnr(pan["oracle"], truth, disc)
    assert psnr(img, truth, disc) >= best - 1.0
    assert psnr(bg_img, truth, disc) < best - 10  # the usual alignment: the subject is smeared
    # The background: the fill streaks it (frames cover it all: away from the subject and the borders).
    back = np.zeros(truth.shape, bool)
    back[40:-40, 60:-60] = True
    back &= ~pan["around"]
    assert psnr(img, truth, back) > psnr(plain, truth, back) + 6
    e_truth = _along_pan_energy(truth, back)
    assert _along_pan_energy(img, back) < 1.3 * e_truth  # measured 1.07
    assert _along_pan_energy(plain, back) > 3 * e_truth  # the copies the fill removed (measured 8.6)
    # The sidecar: the mode, the box found, every frame tracked, the subject left out of the fill.
    assert side["stack_config"]["align_to"] == "subject"
    subj = side["registration"]["subject"]
    assert subj["source"] == "detected" and subj["detected_on_seq"] == 1
    x, y, w, h = pan["scene"].sprite_box()
    bx, by, bw, bh = subj["box_px"]
    assert x - 8 <= bx + bw / 2 <= x + w + 8 and y - 8 <= by + bh / 2 <= y + h + 8  # its centre is on the sprite
    assert side["frames_accepted"] == PAN.n_frames
    assert all(f["subject"]["inside"] == 1.0 for f in side["frames"][1:])
    assert side["blur_fill"]["applied"] and side["blur_fill"]["subject_kept_px"] > 0.5 * disc.sum()


def test_given_box_tracks_the_subject(pan):
    """``subject:X,Y,W,H``: the box is registered and tracked through the burst: each frame's map
    puts the box's corners within 0.5 px of where the subject truly went (the background moved
    16 px a frame), and the sidecar records the box and where it was in every frame."""
    scene = pan["scene"]
    box = scene.sprite_box()
    st = IncrementalStacker(StackConfig(align_to="subject:" + ",".join(f"{v:.0f}" for v in box)))
    x, y, w, h = (round(v) for v in box)
    corners = _corners((x, y, w, h))
    for k in range(PAN.n_frames):
        rep = st.add(scene.frame(k))
        assert rep.accepted, rep.detail
        truth = project(scene.subject_transform(k), corners)
        assert _corner_rms(rep.matrix, truth, corners) < 0.5
        assert rep.subject["box_px"][:2] == pytest.approx(truth.min(axis=1), abs=1.0)
        if k:
            assert np.hypot(*(project(scene.true_transform(k), corners) - truth).mean(axis=1)) > 10 * k
    reg = st.finish().registration
    assert reg["align_to"].startswith("subject:")
    assert {k: reg["subject"][k] for k in ("source", "box_px")} == {"source": "given", "box_px": [x, y, w, h]}
    # The box was narrowed to the sprite's outline on the first frame after the reference, inside it.
    assert reg["subject"]["outline_found_on_seq"] == 1
    rx, ry, rw, rh = reg["subject"]["registered_px"]
    assert x <= rx and y <= ry and rx + rw <= x + w and ry + rh <= y + h and rw * rh < 0.9 * w * h
    assert st._subject.aligner.roi_px == (rx, ry, rw, rh)


def test_given_box_on_a_crossing_registers_inside_the_subjects_outline():
    """A hand-held burst, the sprite crossing a still background, ``subject:`` its box padded by a
    quarter: the box's corners are background, moving against the subject. Only the box inside the
    sprite's outline registers from the second frame on (so the fit no longer weighs the corners
    down frame after frame), and the subject is tracked within 0.5 px at the box's corners."""
    cfg = SimConfig(width=640, height=480, n_frames=8, sprite=True, pan=False, shake_px=4, seed=5)
    scene = Scene(cfg)
    x, y, w, h = scene.sprite_box()
    pad = w / 4
    box = (round(x - pad), round(y - pad), round(w + 2 * pad), round(h + 2 * pad))
    st = IncrementalStacker(StackConfig(align_to="subject:" + ",".join(str(v) for v in box)))
    bx, by, bw, bh = box
    corners = _corners(box)
    for k in range(cfg.n_frames):
        rep = st.add(scene.frame(k))
        assert rep.accepted, rep.detail
        assert _corner_rms(rep.matrix, project(scene.subject_transform(k), corners), corners) < 0.5
    subj = st.finish().registration["subject"]
    assert subj["source"] == "given" and subj["box_px"] == list(box) and subj["outline_found_on_seq"] == 1
    rx, ry, rw, rh = subj["registered_px"]
    # Inside the padded box, about the sprite, and no larger than the sprite's own box (2 px around
    # its disc): the padded box is 2.25 times that.
    assert bx <= rx and by <= ry and rx + rw <= bx + bw and ry + rh <= by + bh
    assert rx <= x + w / 2 <= rx + rw and ry <= y + h / 2 <= ry + rh and rw * rh <= w * h
    assert st._subject.aligner.roi_px == (rx, ry, rw, rh)


def test_lost_subject_is_rejected_with_a_reason(pan):
    """A frame in which the subject is hidden, and frames in which its box has left the frame, are
    rejected as subject_lost (never blended); the frames around them are kept."""
    scene = pan["scene"]
    x, y, w, h = (round(v) for v in scene.sprite_box())
    st = IncrementalStacker(StackConfig(align_to=f"subject:{x},{y},{w},{h}"))
    reps = []
    for k in range(6):
        f = scene.frame(k)
        if k == 3:  # something passes in front of the subject
            px = f.pixels.copy()
            px[y - 10:y + h + 10, x - 10:x + w + 10] = np.random.default_rng(0).integers(0, 255, (h + 20, w + 20))
            f = f.replace(pixels=px)
        reps.append(st.add(f))
    assert [r.accepted for r in reps] == [True, True, True, False, True, True]
    assert reps[3].reason == "subject_lost" and "below min_correlation" in reps[3].detail
    # Tracking a piece of the background while the camera pans past it: it runs out of the frame.
    # Nothing in that box moves against the background, so the whole box registers.
    st = IncrementalStacker(StackConfig(align_to="subject:110,200,64,64"))
    reps = [st.add(scene.frame(k)) for k in range(PAN.n_frames)]
    assert "whole box registers" in st._subject.info["outline"] and "registered_px" not in st._subject.info
    assert st._subject.aligner.roi_px == (110, 200, 64, 64)
    assert all(r.accepted for r in reps[:5])
    lost = [r for r in reps if not r.accepted]
    assert lost and all(r.reason in ("subject_lost", "divergence") for r in lost)
    assert any(r.reason == "subject_lost" and "left the frame" in r.detail for r in lost)


def test_nothing_moving_falls_back_to_the_background_and_says_so():
    cfg = SimConfig(width=320, height=240, n_frames=4, seed=2)
    sc = Scene(cfg)
    st = IncrementalStacker(StackConfig(align_to="subject"))
    reps = [st.add(sc.frame(k)) for k in range(cfg.n_frames)]
    assert all(r.accepted for r in reps)
    subj = st.finish().registration["subject"]
    assert "nothing moves" in subj["fallback"] and "box_px" not in subj


@pytest.mark.parametrize("text, expect", [
    ("background", ("background", None)), ("subject", ("subject", None)),
    ("subject:800,400,240,200", ("subject", (800.0, 400.0, 240.0, 200.0))),
    (" subject: 1.5, 2 ,30,40 ", ("subject", (1.5, 2.0, 30.0, 40.0)))])
def test_align_to_forms(text, expect):
    assert parse_align_to(text) == expect


@pytest.mark.parametrize("bad", ["subjects", "subject:1,2,3", "subject:1,2,0,4", "subject:-1,2,3,4", "box:1,2,3,4", ""])
def test_bad_align_to_is_a_clear_error(bad, tmp_path, capsys, pan):
    with pytest.raises(ValueError, match="subject:X,Y,W,H|X, Y >= 0"):
        parse_align_to(bad)
    with pytest.raises(ValidationError, match="align_to"):
        StackConfig(align_to=bad)
    with pytest.raises(ValidationError, match="align_to"):
        ExposureRequest(n_frames=3, align_to=bad)
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(pan["dir"]), "-o", str(tmp_path / "r.tiff"), "--align-to", bad])
    assert e.value.code == 2 and "--align-to" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_box_outside_the_frame_is_refused_naming_the_fix(pan, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(pan["dir"]), "-o", str(tmp_path / "r.tiff"), "--align-to", "subject:600,400,100,100"])
    err = capsys.readouterr().err
    # A wrong flag value (exit 2, as README's table has it), not a failed stage (exit 1); and no
    # "frame(s) were not stacked because the exposure stopped (failed)" after it.
    assert e.value.code == 2 and "not stacked" not in err, err
    assert "reaches outside the first frame (640x480)" in err and "X + W <= 640" in err
    # Said as the refusal it is, not as a crash of the registration; and no stage that did not run.
    assert "ValueError" not in err and "registration failed" not in err
    assert "blur fill" not in err and "writing" not in err, err
    assert not [p for p in tmp_path.iterdir() if p.suffix in (".tiff", ".json", ".jpg")]


def test_daemon_config_and_request_carry_align_to(tmp_path):
    from sssi_capture.service.config import SettingsError, load_settings

    toml = tmp_path / "sssi.toml"
    toml.write_text('[stack]\nalign_to = "subject:10,20,64,48"\n')
    s = load_settings(toml)
    assert s.stack.align_to == "subject:10,20,64,48" and s.pipeline.stack.align_to == s.stack.align_to
    toml.write_text('[stack]\nalign_to = "subjekt"\n')
    with pytest.raises(SettingsError, match="align_to"):
        load_settings(toml)
    from sssi_capture.service.protocol import ARGS_MODELS

    assert ARGS_MODELS["expose"].model_validate({"n_frames": 4, "align_to": "subject"}).align_to == "subject"


def test_panning_simulator_truths():
    """The panning camera: the background moves by the sprite's travel each frame (the shake
    aside), the sprite stays put; the tracking truth holds the sprite sharp, as in the first frame."""
    sc = Scene(PAN)
    step = PAN.sprite_speed_px_s * PAN.interval_s
    for k in (3, 6):
        bg_shift = sc.true_transform(k)[:2, 2] - sc.true_transform(0)[:2, 2]
        assert np.hypot(*bg_shift) == pytest.approx(step * k, abs=3 * PAN.shake_px)
        assert np.hypot(*sc.subject_transform(k)[:2, 2]) < 3 * PAN.shake_px
    truth = sc.tracking_truth(samples_per_s=200)
    first = sc.render(float(sc._sample_times(0).mean()), sc.reference_pose())
    x, y, w, h = sc.sprite_box()
    yy, xx = np.mgrid[0:PAN.height, 0:PAN.width]
    disc = np.hypot(xx - (x + w / 2), yy - (y + h / 2)) < sc.sprite_r - 3
    assert psnr(truth, first, disc) > 40  # sharp where it was
    assert psnr(truth[:, :100], first[:, :100]) < 30  # the background streaked
    with pytest.raises(ValidationError, match="sprite"):
        SimConfig(pan=True)


def test_expose_request_align_to_overrides_the_daemon_config(tmp_path):
    """The expose request's align_to wins over [stack] align_to for that exposure only: the simulated
    camera pans, and the exposure tracks the subject it found, said so in the sidecar."""
    from sssi_capture.capture import Exposure, PipelineConfig
    from sssi_capture.sim.camera import SyntheticCamera

    sim = SimConfig(width=320, height=240, n_frames=6, sprite=True, pan=True, shake_px=2, seed=3)
    config = PipelineConfig(stack=StackConfig(align_to="background"))
    with SyntheticCamera(sim, realtime=False) as cam:
        out = Exposure(cam, ExposureRequest(n_frames=6, name="pan", align_to="subject"), tmp_path, config=config).run()
        plain = Exposure(cam, ExposureRequest(n_frames=6, name="bg"), tmp_path, config=config).run()
    side = json.loads((tmp_path / "pan.json").read_text())
    assert side["stack_config"]["align_to"] == "subject" and out.summary["frames_accepted"] == 6
    assert side["registration"]["subject"]["source"] == "detected"
    assert all("subject" in f for f in side["frames"][1:])
    assert json.loads((tmp_path / "bg.json").read_text())["stack_config"]["align_to"] == "background"
    assert "subject" not in plain.summary["registration"]


def test_expose_client_refuses_a_bad_align_to_without_a_daemon(capsys):
    assert cli_main(["expose", "--frames", "3", "--align-to", "subject:1,2,3", "--connect",
                     "ipc:///nonexistent/sssi"]) == 2
    assert "--align-to" in capsys.readouterr().err


def test_found_subject_is_the_sprite_not_the_border_the_pan_shifted_in():
    """Colour, panning: registered to the background, the second frame's edge is a band the warp
    made up (the pan moved the view 16 px); the subject found is the sprite, whole, all frames
    kept, not that band."""
    cfg = SimConfig(width=480, height=320, n_frames=8, color=True, sprite=True, pan=True, seed=0)
    sc = Scene(cfg)
    st = IncrementalStacker(StackConfig(align_to="subject"))
    reps = [st.add(sc.frame(k)) for k in range(cfg.n_frames)]
    assert all(r.accepted for r in reps)
    bx, by, bw, bh = st.finish().registration["subject"]["box_px"]
    x, y, w, h = sc.sprite_box()
    overlap = max(0, min(bx + bw, x + w) - max(bx, x)) * max(0, min(by + bh, y + h) - max(by, y))
    assert overlap > 0.6 * w * h


@pytest.mark.slow
def test_pan_at_1080p_through_an_exposure(tmp_path):
    """The same at 1080p, through an exposure on the simulated camera (exact renderer): the subject
    within 1 dB of the oracle, the background streaked (measured: 0.25 dB below it; background
    53.5 dB filled against 41.4 dB plain)."""
    from sssi_capture.capture import Exposure, PipelineConfig
    from sssi_capture.sim.camera import SyntheticCamera

    sim = SimConfig(width=1920, height=1080, n_frames=8, sprite=True, pan=True, shake_px=12, seed=2)
    scene = Scene(sim)
    truth = scene.tracking_truth()
    with SyntheticCamera(sim, realtime=False) as cam:
        out = Exposure(cam, ExposureRequest(n_frames=8, name="hd", align_to="subject"), tmp_path,
                       config=PipelineConfig()).run()
    assert out.summary["frames_accepted"] == 8
    img = tifffile.imread(tmp_path / "hd.tiff")
    frames = [Scene(sim).frame(k) for k in range(sim.n_frames)]  # the same pixels (seeded)
    acc = np.zeros(truth.shape, np.float32)
    for k, f in enumerate(frames):
        lin = linearize(f.pixels, 8, f.encoding)
        acc += cv2.warpAffine(lin, scene.subject_transform(k)[:2].astype(np.float32), truth.shape[::-1],
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    x, y, w, h = scene.sprite_box()
    yy, xx = np.mgrid[0:truth.shape[0], 0:truth.shape[1]]
    r = np.hypot(xx - (x + w / 2), yy - (y + h / 2))
    disc = r < scene.sprite_r - 2
    assert psnr(img, truth, disc) >= psnr(acc / len(frames), truth, disc) - 1.0
    back = np.zeros(truth.shape, bool)
    back[120:-120, 200:-200] = True
    back &= r > scene.sprite_r + 16
    assert psnr(img, truth, back) > 48


def test_given_box_picks_the_mover_in_it_not_the_largest_one():
    """Two sprites cross the frame; detection (``subject``) takes the second one here. A box given
    on the first is narrowed to the first's outline, not the other's, and tracks it."""
    cfg = SimConfig(width=640, height=480, n_frames=4, sprite=True, sprites=2, pan=False, shake_px=4, seed=5)
    scene = Scene(cfg)
    found = IncrementalStacker(StackConfig(align_to="subject"))
    for k in range(2):
        found.add(scene.frame(k))
    fx, fy, fw, fh = found._subject.info["box_px"]
    x, y, w, h = (round(v) for v in scene.sprite_box())
    assert fx > x + w  # the detected subject is the other sprite
    st = IncrementalStacker(StackConfig(align_to=f"subject:{x},{y},{w},{h}"))
    for k in range(cfg.n_frames):
        assert st.add(scene.frame(k)).accepted
    rx, ry, rw, rh = st._subject.info["registered_px"]
    assert x <= rx and y <= ry and rx + rw <= x + w and ry + rh <= y + h and rw * rh < w * h


@pytest.mark.parametrize("stray", ["another scene", "the subject covered"])
def test_given_box_outline_not_taken_from_a_rejected_frame(stray):
    """The first frame after the reference is a stray one: a frame of another scene (its background
    does not register), or the subject covered by a patch (the background registers, the patch is
    found moving in the box, and the frame is then rejected). It is rejected, and the subject's
    outline is looked for again on the next frame, which gives the same narrowed box as the burst
    without the stray frame."""
    import dataclasses

    cfg = SimConfig(width=640, height=480, n_frames=6, sprite=True, pan=False, shake_px=4, seed=5)
    scene = Scene(cfg)
    x, y, w, h = scene.sprite_box()
    pad = w / 4
    bx, by, bw, bh = (round(v) for v in (x - pad, y - pad, w + 2 * pad, h + 2 * pad))
    spec = f"subject:{bx},{by},{bw},{bh}"
    frames = [scene.frame(k) for k in range(cfg.n_frames)]
    clean = IncrementalStacker(StackConfig(align_to=spec))
    assert all(clean.add(f).accepted for f in frames)
    if stray == "another scene":
        bad = Scene(SimConfig(width=640, height=480, n_frames=4, sprite=False, pan=False, shake_px=4, seed=11)).frame(3)
    else:
        px = frames[1].pixels.copy()
        px[by - 10:by + bh + 10, bx - 10:bx + bw + 10] = np.median(px)
        bad = dataclasses.replace(frames[1], pixels=px)
    st = IncrementalStacker(StackConfig(align_to=spec))
    burst = [frames[0], bad] + frames[1:]
    reps = [st.add(dataclasses.replace(f, seq=k)) for k, f in enumerate(burst)]
    assert [r.accepted for r in reps] == [True, False] + [True] * (len(frames) - 1)
    info = st._subject.info
    assert info["outline_found_on_seq"] == 2  # the first accepted frame after the reference
    assert info["registered_px"] == clean._subject.info["registered_px"]
    assert st._subject.aligner.roi_px == tuple(info["registered_px"]) and "outline" not in info


@pytest.mark.parametrize("error", ["cv2", "linalg"])
def test_given_box_background_registration_error_falls_back_to_the_whole_box(error):
    """The background registration that looks for a given box's outline fails with an OpenCV or
    LAPACK error on the second frame: that frame is still registered on the whole box (as it was
    before the outline was looked for, when no background registration ran), and the outline is
    looked for on the next frame."""
    import cv2 as _cv2

    cfg = SimConfig(width=640, height=480, n_frames=5, sprite=True, pan=False, shake_px=4, seed=5)
    scene = Scene(cfg)
    x, y, w, h = scene.sprite_box()
    pad = w / 4
    spec = "subject:" + ",".join(str(round(v)) for v in (x - pad, y - pad, w + 2 * pad, h + 2 * pad))
    st = IncrementalStacker(StackConfig(align_to=spec))
    assert st.add(scene.frame(0)).accepted
    background = st._aligner
    real, calls = background.align, []

    def failing_once(small, seed):
        calls.append(seed)
        if len(calls) == 1:
            raise _cv2.error("injected") if error == "cv2" else np.linalg.LinAlgError("Singular matrix")
        return real(small, seed)
    background.align = failing_once
    reps = [st.add(scene.frame(k)) for k in range(1, cfg.n_frames)]
    assert all(r.accepted for r in reps), [r.detail for r in reps]
    info = st._subject.info
    assert len(calls) == 2 and info["outline_found_on_seq"] == 2
    assert st._subject.aligner.roi_px == tuple(info["registered_px"])


def test_found_subject_not_detected_on_a_stray_frame():
    """``subject`` (found): the first frame after the reference is of another scene. Its background
    registration is no match, so nothing is detected from it (its "motion" would be everything): it
    is rejected, and the subject is found on the next frame, the same as without the stray frame."""
    import dataclasses

    cfg = SimConfig(width=640, height=480, n_frames=6, sprite=True, pan=True, shake_px=4, seed=1)
    scene = Scene(cfg)
    frames = [scene.frame(k) for k in range(cfg.n_frames)]
    clean = IncrementalStacker(StackConfig(align_to="subject"))
    assert all(clean.add(f).accepted for f in frames)
    bad = Scene(SimConfig(width=640, height=480, n_frames=4, sprite=False, pan=False, shake_px=4, seed=11)).frame(3)
    st = IncrementalStacker(StackConfig(align_to="subject"))
    reps = [st.add(dataclasses.replace(f, seq=k)) for k, f in enumerate([frames[0], bad] + frames[1:])]
    assert [r.accepted for r in reps] == [True, False] + [True] * (len(frames) - 1)
    info = st._subject.info
    assert info["detected_on_seq"] == 2 and "fallback" not in info
    assert info["box_px"] == clean._subject.info["box_px"]


def test_kept_subject_leaves_out_what_moved_inside_its_outline():
    """The plain sum is kept only where the subject stayed still: a mover inside the convex hull of
    the still part (here a square crossing a still scene, seen on 04_coffee.mp4 as the kettle's
    copies kept unfilled) is left to the fill. The hull used to swallow it whole."""
    from sssi_capture.subject import SubjectTracker

    rng = np.random.default_rng(0)
    h, w = 120, 160
    scene = cv2.GaussianBlur(rng.uniform(0.2, 0.8, (h, w)).astype(np.float32), (0, 0), 1.5)
    frames = []
    for k in range(6):
        img = scene.copy()
        x = 50 + 6 * k
        img[45:75, x:x + 30] = 1.0 if k % 2 else 0.05  # a mover, high temporal spread along its trail
        frames.append(img)
    tracker = SubjectTracker((0, 0, w, h), frames[0], 1, (h, w), lambda **kw: None, 0.5)
    ident = np.eye(2, 3, dtype=np.float32)
    for img in frames[1:]:
        tracker.observe(img, ident)
    region = tracker.still_mask()
    assert region is not None
    (x0, y0, x1, y1), alpha = region
    full = np.zeros((h, w), np.float32)
    full[y0:y1, x0:x1] = alpha
    assert full[:, :40].mean() > 0.9  # the still scene is kept
    assert full[50:70, 60:100].max() < 0.5  # the mover's trail is not
