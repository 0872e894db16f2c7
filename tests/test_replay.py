"""Replaying a folder of files or a video as a camera (ReplayCamera, sssi_capture/drivers/fake.py)."""
import cv2
import numpy as np
import pytest

from sssi_capture.drivers.base import CameraError
from sssi_capture.drivers.fake import ReplayCamera
from sssi_capture.frames import Encoding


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
    # Found from the files' headers when the folder is opened, before any frame is stacked.
    with pytest.raises(CameraError, match="a2.png is 50x41 but a1.png is 50x40: all frames of a burst must have "
                                          "the same size; move a2.png"):
        with ReplayCamera(str(tmp_path)) as cam:
            list(cam.frames())


def test_a_kept_mono_12_bit_burst_replays_in_the_cameras_full_scale(tmp_path):
    """keep_raw writes a Mono12 camera's frames as 16-bit TIFFs holding 12-bit counts, with
    bit_depth 12 in burst.json (no layout: only Bayer mosaics record one). Replayed, they must
    be 12-bit again (full scale 4095), as the live frames were, not 16-bit and 16x too dark."""
    from sssi_capture.capture import _RawKeeper
    from sssi_capture.frames import Frame, Layout, PixelFormat

    keeper = _RawKeeper(tmp_path / "mono12.burst", lambda *a: None)
    px = np.full((32, 48), 2000, np.uint16)
    for i in range(3):
        keeper.keep(Frame(pixels=px, seq=i, t_start_s=i * 0.1, exposure_s=0.05,
                          pixel_format=PixelFormat(Layout.MONO, 12), encoding=Encoding.LINEAR))
    keeper.close()
    with ReplayCamera(str(tmp_path / "mono12.burst")) as cam:
        frames = list(cam.frames())
    assert len(frames) == 3
    assert all(f.pixel_format == PixelFormat(Layout.MONO, 12) for f in frames), frames[0].pixel_format
    assert frames[0].pixels.max() == 2000


def test_a_frame_deleted_from_a_kept_burst_leaves_the_others_at_their_own_times(tmp_path, capsys):
    """A photographer deletes a blurred frame from `sssi simulate`'s folder (or a kept NAME.burst/):
    burst.json still lists it, and its times were given out by position, so every frame after the
    gap took the time of the one before it (frame_0004 at frame_0003's 0.12 s) and the fill filled
    a 0.03 s gap where 0.07 s had passed. Each file keeps the time burst.json gives its name."""
    import json

    from sssi_capture.cli import main as cli_main

    src = tmp_path / "burst"
    assert cli_main(["simulate", str(src), "--frames", "6", "--width", "96", "--height", "64", "-q",
                     "--no-truth", "--exposure-s", "0.01", "--interval-s", "0.04"]) == 0
    listed = json.loads((src / "burst.json").read_text())
    (src / listed["files"][3]).unlink()
    with ReplayCamera(str(src)) as cam:
        frames = list(cam.frames())
    assert [f.metadata["file"] for f in frames] == [n for k, n in enumerate(listed["files"]) if k != 3]
    assert [f.t_start_s for f in frames] == pytest.approx([t for k, t in enumerate(listed["t_start_s"]) if k != 3])
    assert any(listed["files"][3] in w and "burst.json" in w for w in cam.warnings), cam.warnings
