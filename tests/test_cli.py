import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from sssi_capture.cli import main as cli_main
from sssi_capture.drivers.base import CameraError
from sssi_capture.drivers.fake import ReplayCamera
from sssi_capture.frames import Encoding
from sssi_capture.sim.scene import SimConfig
from sssi_capture.sim.burst import write_burst

from conftest import SHARED, interior, psnr


def test_replay_keeps_natural_order_and_default_encodings(tmp_path):
    for i in (10, 2, 1, 33):
        img = np.full((40, 50), i, np.uint8)
        cv2.imwrite(str(tmp_path / f"f_{i}.png"), img)
    cam = ReplayCamera(str(tmp_path), fps=10)
    with cam:
        frames = list(cam.frames())
    assert [int(f.pixels[0, 0]) for f in frames] == [1, 2, 10, 33]
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    assert [f.t_start_s for f in frames] == pytest.approx([0, 0.1, 0.2, 0.3])
    assert all(f.encoding == Encoding.SRGB for f in frames)  # 8-bit files are sRGB
    d16 = tmp_path / "d16"
    d16.mkdir()
    cv2.imwrite(str(d16 / "a.tiff"), np.full((8, 8), 1000, np.uint16))
    with ReplayCamera(str(d16)) as cam:
        f = next(iter(cam.frames()))
    assert f.encoding == Encoding.LINEAR and f.pixel_format.bit_depth == 16
    with ReplayCamera(str(d16), encoding="srgb") as cam:
        assert next(iter(cam.frames())).encoding == Encoding.SRGB


def test_replay_video_takes_every_kth_frame(tmp_path):
    p = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    for i in range(12):
        w.write(np.full((48, 64, 3), i * 20, np.uint8))
    w.release()
    with ReplayCamera(str(p), step=3) as cam:
        frames = list(cam.frames())
    assert [f.metadata["source_index"] for f in frames] == [0, 3, 6, 9]
    assert frames[1].t_start_s == pytest.approx(0.1)  # 3 frames at 30 fps
    assert frames[1].exposure_s == pytest.approx(1 / 30)  # so there is a 2-frame gap
    vals = [int(f.pixels.mean()) for f in frames]
    assert vals == sorted(vals)


def test_replay_rejects_mixed_sizes(tmp_path):
    cv2.imwrite(str(tmp_path / "a1.png"), np.zeros((40, 50), np.uint8))
    cv2.imwrite(str(tmp_path / "a2.png"), np.zeros((41, 50), np.uint8))
    with ReplayCamera(str(tmp_path)) as cam, pytest.raises(CameraError, match="same size"):
        list(cam.frames())


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    write_burst(SimConfig(width=320, height=240, n_frames=8, sprite=True, color=True, seed=21), d)
    return d


def test_simulate_then_stack_end_to_end(sim_dir, tmp_path, capsys):
    meta = json.loads((sim_dir / "burst.json").read_text())
    assert len(meta["files"]) == 8 and (sim_dir / "truth_tripod.tiff").exists()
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


@pytest.mark.parametrize("case", ["missing", "empty", "unreadable", "mixed", "suffix", "exists"])
def test_bad_stack_input_is_a_clear_error_with_no_output(case, sim_dir, tmp_path, capsys):
    src = tmp_path / "in"
    src.mkdir()
    out_dir = tmp_path / "o"
    out_dir.mkdir()
    out = out_dir / "x.tiff"
    if case == "missing":
        src = tmp_path / "nope"
    elif case == "unreadable":
        for i in range(3):
            (src / f"f{i}.png").write_bytes((sim_dir / f"frame_000{i}.png").read_bytes())
        (src / "f3.png").write_bytes(b"not a png at all")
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
    expect = {"missing": "does not exist", "empty": "no frames", "unreadable": "cannot read f3.png",
              "mixed": "same size", "suffix": "must end in .tiff", "exists": "exists"}[case]
    assert expect in err
    if case == "exists":
        assert (out_dir / "x.tiff").read_bytes() == b"precious"
    else:
        assert _no_outputs(out_dir)


def test_bad_simulate_settings_are_reported(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli_main(["simulate", str(tmp_path / "s"), "--exposure-s", "0.5", "--interval-s", "0.1"])
    assert "exposure_s must not exceed interval_s" in capsys.readouterr().err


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
