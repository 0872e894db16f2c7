"""The ``sssi`` command line (sssi_capture/cli.py): stacking folders, videos and RAW files; its errors."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from sssi_capture.cli import main as cli_main
from sssi_capture.sim.scene import SimConfig
from sssi_capture.sim.burst import write_burst

from conftest import SHARED, interior, psnr


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    write_burst(SimConfig(width=320, height=240, n_frames=8, sprite=True, color=True, seed=21), d)
    return d


def test_simulate_then_stack_end_to_end(sim_dir, tmp_path, capsys):
    out = tmp_path / "r.tiff"
    assert cli_main(["stack", str(sim_dir), "-o", str(out)]) == 0
    assert capsys.readouterr().out.strip().endswith("r.tiff")
    img = tifffile.imread(out)
    truth = tifffile.imread(sim_dir / "truth_tripod.tiff")
    assert img.dtype == np.float32 and img.shape == truth.shape
    assert psnr(img, truth, interior(truth.shape)) > 38
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["frames_accepted"] == 8 and len(side["frames"]) == 8
    assert {"matrix", "correlation", "timings_ms", "accepted"} <= set(side["frames"][1])
    assert side["blur_fill"]["mode"] == "auto"
    assert (tmp_path / "r.jpg").stat().st_size > 1000
    # Timing came from burst.json: the gaps are real.
    assert side["frames"][1]["t_start_s"] == pytest.approx(0.04)
    # 16-bit output and --no-blur
    assert cli_main(["stack", str(sim_dir), "-o", str(tmp_path / "r16.tiff"), "--bits", "16", "--no-blur"]) == 0
    assert tifffile.imread(tmp_path / "r16.tiff").dtype == np.uint16
    assert json.loads((tmp_path / "r16.json").read_text())["blur_fill"]["mode"] == "off"


def _no_outputs(d: Path) -> bool:
    return not [p for p in d.iterdir() if p.suffix in (".tiff", ".jpg", ".json")]


@pytest.mark.parametrize("case", ["missing", "empty", "mixed", "suffix", "exists"])
def test_bad_stack_input_is_a_clear_error_with_no_output(case, sim_dir, tmp_path, capsys):
    src = tmp_path / "in"
    src.mkdir()
    out_dir = tmp_path / "o"
    out_dir.mkdir()
    out = out_dir / "x.tiff"
    if case == "missing":
        src = tmp_path / "nope"
    elif case == "mixed":
        for i in range(3):
            (src / f"f{i}.png").write_bytes((sim_dir / f"frame_000{i}.png").read_bytes())
        cv2.imwrite(str(src / "f3.png"), np.zeros((10, 10), np.uint8))
    elif case == "suffix":
        out = out_dir / "x.png"
    elif case == "exists":
        src = sim_dir
        (out_dir / "x.tiff").write_bytes(b"precious")
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(src), "-o", str(out)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "sssi: error:" in err
    expect = {"missing": "does not exist", "empty": "no frames",
              "mixed": "same size", "suffix": "must end in .tiff", "exists": "exists"}[case]
    assert expect in err
    if case == "exists":
        assert (out_dir / "x.tiff").read_bytes() == b"precious"
    else:
        assert _no_outputs(out_dir)


@pytest.mark.parametrize("bad", [0, 3])
def test_a_damaged_file_is_one_rejected_frame_named_and_the_rest_stacked(bad, sim_dir, tmp_path, capsys):
    """One unreadable file in a folder (first or in the middle) is reported by name and rejected
    as corrupt; the other frames are stacked and written, and the stack is complete, not partial."""
    src = tmp_path / "in"
    src.mkdir()
    for i in range(5):
        (src / f"f{i}.png").write_bytes((sim_dir / f"frame_000{i}.png").read_bytes())
    (src / f"f{bad}.png").write_bytes((sim_dir / f"frame_000{bad}.png").read_bytes()[:300])  # cut off mid-transfer
    out = tmp_path / "r.tiff"
    assert cli_main(["stack", str(src), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"f{bad}.png" in err and "rejected: corrupt" in err and "4 of 5 frames stacked, 1 rejected" in err
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["frames_accepted"] == 4 and side["partial"] is False
    rejected = [f for f in side["frames"] if not f["accepted"]]
    assert [f["reason"] for f in rejected] == ["corrupt"] and f"f{bad}.png" in rejected[0]["detail"]
    assert tifffile.imread(out).shape[:2] == cv2.imread(str(sim_dir / "frame_0001.png")).shape[:2]


def test_a_folder_of_only_damaged_files_is_an_error_with_no_output(sim_dir, tmp_path, capsys):
    src = tmp_path / "in"
    src.mkdir()
    for i in range(3):
        (src / f"f{i}.png").write_bytes(b"not a png at all")
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(src), "-o", str(tmp_path / "r.tiff")])
    assert e.value.code != 0
    assert "sssi: error:" in capsys.readouterr().err
    assert not list(tmp_path.glob("r.*"))


@pytest.mark.parametrize("container_count", [None, 3, 12])
def test_a_whole_video_is_stacked_and_complete_whatever_its_container_count(container_count, sim_dir, tmp_path,
                                                                            monkeypatch):
    """A video's frame count is the container's estimate: short or long, every frame is stacked
    and a video stacked to its end is not partial."""
    video = tmp_path / "clip.avi"
    frames = [cv2.imread(str(sim_dir / f"frame_{i:04d}.png")) for i in range(6)]
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25, frames[0].shape[1::-1])
    for f in frames:
        wr.write(f)
    wr.release()
    if container_count is not None:
        real = cv2.VideoCapture.get

        def get(self, prop):
            return float(container_count) if prop == cv2.CAP_PROP_FRAME_COUNT else real(self, prop)
        monkeypatch.setattr(cv2.VideoCapture, "get", get)
    assert cli_main(["stack", str(video), "-o", str(tmp_path / "v.tiff"), "--no-blur"]) == 0
    side = json.loads((tmp_path / "v.json").read_text())
    assert side["frames_seen"] == 6 and side["partial"] is False
    # the video's own rate, as said on stderr (the CLI's second open took it for --fps)
    assert side["input"]["timing"] == {"times": "video", "exposure": "video", "fps": 25.0}


@pytest.mark.parametrize("args, said", [
    (["--exposure-s", "0.5", "--interval-s", "0.1"], "--exposure-s must not exceed --interval-s"),
    (["--frames", "0"], "--frames: Input should be greater than or equal to 1"),  # was "n_frames: ..."
    (["--photons", "0"], "--photons: Input should be greater than 0"),  # was "photons_full: ..."
])
def test_bad_simulate_settings_are_reported_by_their_flags(tmp_path, capsys, args, said):
    with pytest.raises(SystemExit) as e:
        cli_main(["simulate", str(tmp_path / "s"), *args])
    err = capsys.readouterr().err
    assert e.value.code == 2 and said in err, err
    assert not (tmp_path / "s").exists()


def test_real_footage_bedroom_stacks(tmp_path):
    video = SHARED / "data" / "real" / "bedroom.mp4"
    if not video.exists():
        pytest.skip("../shared/data/real/bedroom.mp4 not present (fresh machine)")
    out = tmp_path / "bed.tiff"
    assert cli_main(["stack", str(video), "-o", str(out), "--step", "3", "--max-frames", "8"]) == 0
    side = json.loads((tmp_path / "bed.json").read_text())
    assert side["frames_accepted"] >= 7


def test_stack_a_folder_of_raw_files(tmp_path):
    pytest.importorskip("pidng")
    from dng import dng_bytes, mosaic_rggb

    from sssi_capture.color import frame_to_linear
    from sssi_capture.sim.scene import Scene

    sc = Scene(SimConfig(width=320, height=240, n_frames=4, color=True, shake_px=3, seed=8))
    src = tmp_path / "raw"
    src.mkdir()
    for k in range(4):
        (src / f"IMG_{k:04d}.dng").write_bytes(dng_bytes(mosaic_rggb(frame_to_linear(sc.frame(k)))))
    out = tmp_path / "raw.tiff"
    assert cli_main(["stack", str(src), "-o", str(out), "--no-blur"]) == 0
    img = tifffile.imread(out)
    assert img.shape == (120, 160, 3)  # half-size RAW decode: one RGB pixel per Bayer quad
    side = json.loads((tmp_path / "raw.json").read_text())
    assert side["frames_accepted"] == 4
    # Linear in, linear out: the stack's mean light matches the scene's.
    assert abs(float(img.mean()) - float(frame_to_linear(sc.frame(0)).mean())) < 0.02


@pytest.mark.parametrize("frames, why", [(1, "fewer than two frames"), (4, "frames have no gaps")])
def test_the_blur_fill_stage_is_not_said_when_there_is_nothing_to_fill(sim_dir, tmp_path, capsys, frames, why):
    """One frame, or frames back to back (exposure = frame period): the fill has nothing to do, and
    the summary says so, but the stage line "sssi: blur fill (0.2 s)" was printed before it, as if
    the fill ran."""
    assert cli_main(["stack", str(sim_dir), "-o", str(tmp_path / "r.tiff"), "--max-frames", str(frames),
                     "--exposure-s", "0.04", "--fps", "25"]) == 0
    err = capsys.readouterr().err
    assert f"blur fill auto (not applied: {why}" in err and "sssi: blur fill (" not in err, err
    assert "sssi: writing (" in err


@pytest.mark.parametrize("cmd", ["stack", "master"])
def test_kappa_without_a_rule_that_clips_is_refused_not_ignored(sim_dir, tmp_path, capsys, cmd):
    """`--kappa 2` without `--merge kappa-sigma` (`--rule kappa-sigma` for master): the plain mean
    (median) was made and the flag ignored without a word, so the user believed outliers were clipped."""
    args = (["stack", str(sim_dir), "-o", str(tmp_path / "r.tiff"), "--kappa", "2"] if cmd == "stack"
            else ["master", "dark", str(sim_dir), "-o", str(tmp_path / "d.fits"), "--kappa", "2"])
    with pytest.raises(SystemExit) as e:
        cli_main(args)
    err = capsys.readouterr().err
    fix = "--merge kappa-sigma" if cmd == "stack" else "--rule kappa-sigma"
    assert e.value.code == 2 and "--kappa" in err and fix in err, err
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("cmd", ["master", "simulate"])
def test_an_output_folder_that_cannot_be_written_is_one_error_not_a_traceback(sim_dir, tmp_path, capsys, cmd):
    """`sssi master ... -o FILE/d.fits` and `sssi simulate FILE/burst` (a folder that cannot be made
    or written: read-only, or a file of that name) ended in a Python traceback; `stack` says it, exit 2."""
    blocker = tmp_path / "notadir"
    blocker.write_text("")
    if cmd == "master":
        darks = tmp_path / "darks"
        darks.mkdir()
        for k in range(3):
            cv2.imwrite(str(darks / f"d{k}.png"), np.full((24, 32), 1000 + k, np.uint16))
        args = ["master", "dark", str(darks), "-o", str(blocker / "d.fits")]
    else:
        args = ["simulate", str(blocker / "burst"), "--frames", "2", "--width", "64", "--height", "64"]
    with pytest.raises(SystemExit) as e:
        cli_main(args)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "notadir" in err and "cannot be written" in err and "Traceback" not in err, err


def test_a_result_named_as_one_of_its_frames_is_refused_even_with_overwrite(tmp_path, capsys):
    """`sssi stack night/ -o night/frame_0000.tiff --overwrite` (16-bit TIFF frames): the result
    replaced the first frame of the burst it was made from. The frames are never written over."""
    src = tmp_path / "night"
    write_burst(SimConfig(width=96, height=64, n_frames=3, bit_depth=16, seed=2), src, truths=False)
    frame = src / "frame_0000.tiff"
    before = frame.read_bytes()
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(src), "-o", str(frame), "--overwrite", "-q"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "frame_0000.tiff" in err and "frames" in err, err
    assert frame.read_bytes() == before and not (src / "frame_0000.json").exists()


@pytest.mark.parametrize("args", [["--exposure-s", "1/5"], ["--fps", "100", "--exposure-s", "0.02"]])
def test_an_exposure_longer_than_the_frame_period_is_refused(sim_dir, tmp_path, capsys, args):
    """`--exposure-s 1/5` on frames 40 ms apart (burst.json), or 20 ms at --fps 100: no frame can be
    exposed longer than the time to the next. It was stacked, said as "frames have no gaps ... give
    --exposure-s if they were shorter" (the flag just given), with an integrated exposure of 8 x 0.2 s."""
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(sim_dir), "-o", str(tmp_path / "r.tiff"), *args])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--exposure-s" in err and "frame period" in err, err
    assert not list(tmp_path.iterdir())


def test_no_blur_beside_a_blur_fill_mode_is_refused_not_one_of_them_chosen(sim_dir, tmp_path, capsys):
    """`--blur-fill paper --no-blur`: the fill was off without a word, the paper mode asked for ignored."""
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(sim_dir), "-o", str(tmp_path / "r.tiff"), "--blur-fill", "paper", "--no-blur"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--no-blur" in err and "--blur-fill paper" in err, err
    assert not list(tmp_path.iterdir())
