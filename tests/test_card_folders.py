"""Folders straight off a camera's card, stacked with `sssi stack` as a photographer would: RAW+JPEG
pairs, damaged files, odd JPEG kinds, and capture times that do not run with the file names."""
import datetime
import json

import cv2
import numpy as np
import pytest

from sssi_capture.cli import main as cli_main
from sssi_capture.sim.burst import write_burst
from sssi_capture.sim.scene import SimConfig

import camera_files as cf

T0 = datetime.datetime(2026, 12, 12, 21, 30, 5, 120000)
INTERVAL_S, N = 0.05, 6


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """A small simulated hand-held burst (sRGB uint8 RGB frames), 50 ms apart."""
    d = tmp_path_factory.mktemp("sim")
    write_burst(SimConfig(width=320, height=240, n_frames=N, sprite=True, color=True, seed=21, exposure_s=0.01,
                          interval_s=INTERVAL_S, sprite_speed_px_s=300), d)
    return [cv2.cvtColor(cv2.imread(str(d / f"frame_{k:04d}.png")), cv2.COLOR_BGR2RGB) for k in range(N)]


def shot(k: int, dt_s: float = INTERVAL_S) -> datetime.datetime:
    return T0 + datetime.timedelta(seconds=k * dt_s)


def write_jpegs(frames, d, fields=lambda k: cf.camera_fields(shot(k)), name=lambda k: f"DSC_{k:04d}.jpg"):
    d.mkdir(parents=True, exist_ok=True)
    for k in range(N):
        (d / name(k)).write_bytes(cf.exif_jpeg(frames[k], fields(k)))
    return d


def stack(d, out, *args):
    """`sssi stack` in this process: its exit code (0 when it returns normally)."""
    try:
        return cli_main(["stack", str(d), "-o", str(out), *args])
    except SystemExit as e:
        return e.code


def sidecar(out):
    return json.loads(out.with_suffix(".json").read_text())


def test_raw_plus_jpeg_pairs_stack_each_shot_once(frames, tmp_path, capsys):
    """A camera set to RAW+JPEG writes IMG_0001.JPG and IMG_0001.DNG of the same shot: each shot is
    one frame (the RAW, said on stderr), not two copies of it blended at the same instant."""
    pytest.importorskip("pidng")
    import dng

    d = tmp_path / "DCIM"
    d.mkdir()
    for k in range(N):
        f = {**cf.camera_fields(shot(k)), "Exif.Image.Make": "sssi", "Exif.Image.Model": "test"}  # as pidng's DNG
        (d / f"IMG_{k + 1:04d}.JPG").write_bytes(cf.exif_jpeg(frames[k], f))
        (d / f"IMG_{k + 1:04d}.DNG").write_bytes(cf.dng_with_exif(dng.mosaic_rggb((frames[k] / 255.0) ** 2.2),
                                                                  shot(k), 0.01))
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur", "--raw", "full") == 0
    err = capsys.readouterr().err
    side = sidecar(out)
    assert side["frames_seen"] == N and side["frames_accepted"] == N, side["frames_seen"]
    starts = [f["t_start_s"] for f in side["frames"]]
    assert starts == pytest.approx([k * INTERVAL_S for k in range(N)], abs=1e-6)
    assert "IMG_0001.JPG" in err and "RAW" in err


def test_a_jpeg_cut_short_on_the_card_is_rejected_not_blended(frames, tmp_path, capsys):
    """A JPEG cut off mid-file (card pulled while writing, an interrupted copy): libjpeg decodes the
    part it has and greys the rest, so the frame must be rejected as corrupt, the others stacked."""
    d = write_jpegs(frames, tmp_path / "in")
    data = (d / "DSC_0003.jpg").read_bytes()
    (d / "DSC_0003.jpg").write_bytes(data[: len(data) * 2 // 3])
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    err = capsys.readouterr().err
    side = sidecar(out)
    assert side["frames_accepted"] == N - 1
    assert [f["reason"] for f in side["frames"] if not f["accepted"]] == ["corrupt"]
    assert "DSC_0003.jpg" in err and "truncated" in err


def test_a_dng_cut_short_is_one_rejected_frame_not_the_end_of_the_stack(frames, tmp_path, capsys):
    """LibRaw opens a truncated DNG and fails only while unpacking it: that is one damaged frame."""
    pytest.importorskip("pidng")
    import dng

    d = tmp_path / "in"
    d.mkdir()
    for k in range(N):
        (d / f"IMG_{k:04d}.DNG").write_bytes(cf.dng_with_exif(dng.mosaic_rggb((frames[k] / 255.0) ** 2.2),
                                                              shot(k), 0.01))
    data = (d / "IMG_0002.DNG").read_bytes()
    (d / "IMG_0002.DNG").write_bytes(data[: len(data) // 2])
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    err = capsys.readouterr().err
    side = sidecar(out)
    assert side["partial"] is False and side["frames_seen"] == N and side["frames_accepted"] == N - 1
    assert [f["reason"] for f in side["frames"] if not f["accepted"]] == ["corrupt"]
    assert "IMG_0002.DNG" in err


def test_a_cmyk_jpeg_is_a_clear_error_not_a_black_result(tmp_path, capsys):
    """A CMYK JPEG (a print separation) decoded as if it were RGB came out nearly black: refuse it,
    saying how to convert it, and write nothing."""
    turbojpeg = pytest.importorskip("turbojpeg")
    try:
        tj = turbojpeg.TurboJPEG()
    except (RuntimeError, OSError):
        pytest.skip("libturbojpeg is missing")
    d = tmp_path / "in"
    d.mkdir()
    rng = np.random.default_rng(1)
    for k in range(3):
        cmyk = rng.integers(0, 120, (96, 128, 4), dtype=np.uint8)
        (d / f"f{k}.jpg").write_bytes(tj.encode(cmyk, pixel_format=turbojpeg.TJPF_CMYK,
                                                jpeg_subsample=turbojpeg.TJSAMP_444))
    out_dir = tmp_path / "o"
    out_dir.mkdir()
    assert stack(d, out_dir / "r.tiff") == 2
    err = capsys.readouterr().err
    assert "f0.jpg" in err and "CMYK" in err and "convert" in err
    assert list(out_dir.iterdir()) == []


def test_offset_time_puts_a_burst_across_a_dst_change_in_order(frames, tmp_path, capsys):
    """A phone's clock falls back an hour mid-burst (02:59:59.95 +02:00, then 02:00:00.00 +01:00):
    OffsetTimeOriginal says so, and the frames stay 50 ms apart in order, not an hour back."""
    start = datetime.datetime(2026, 10, 25, 2, 59, 59, 900000)

    def fields(k):
        t, off = start + datetime.timedelta(seconds=k * INTERVAL_S), "+02:00"
        if t.hour == 3:
            t, off = t - datetime.timedelta(hours=1), "+01:00"
        return cf.camera_fields(t, offset=off)

    d = write_jpegs(frames, tmp_path / "in", fields=fields)
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    err = capsys.readouterr().err
    assert "disagree" not in err
    assert [f["t_start_s"] for f in sidecar(out)["frames"]] == pytest.approx(
        [k * INTERVAL_S for k in range(N)], abs=1e-6)


def test_identical_capture_times_are_not_taken_as_simultaneous_frames(frames, tmp_path, capsys):
    """A camera that writes the same time (sub-seconds and all) on every frame of a burst: the frames
    were all put at t = 0; the times cannot be used, that is said, and the frames are spaced."""
    def fields(k):
        f = cf.camera_fields(T0)
        f["Exif.Photo.SubSecTimeOriginal"] = "12"
        return f

    d = write_jpegs(frames, tmp_path / "in", fields=fields)
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    err = capsys.readouterr().err
    starts = [f["t_start_s"] for f in sidecar(out)["frames"]]
    assert len(set(starts)) == N, starts
    assert "same capture time" in err and "--fps" in err


def test_whole_second_times_still_order_a_burst_that_rolled_over(frames, tmp_path, capsys):
    """Whole-second capture times are too coarse to time a burst, but they still say which file came
    first: IMG_9998, IMG_9999, IMG_0001, ... 1 s apart must stack in that order, not by name."""
    names = ["IMG_9998.JPG", "IMG_9999.JPG", "IMG_0001.JPG", "IMG_0002.JPG", "IMG_0003.JPG", "IMG_0004.JPG"]
    d = write_jpegs(frames, tmp_path / "in", fields=lambda k: cf.camera_fields(shot(k, 1.0), subsec=False),
                    name=lambda k: names[k])
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    err = capsys.readouterr().err
    assert "capture order" in err
    from sssi_capture.drivers.fake import ReplayCamera

    cam = ReplayCamera(str(d))
    cam.open()  # the order the frames are delivered in (the sidecar's seq numbers index it)
    assert [f.name for f in cam.files] == names


def test_a_frame_from_hours_later_is_a_clear_error_not_a_gap_to_fill(frames, tmp_path, capsys):
    """One file of the folder was shot three hours after the burst (the card's next subject): it
    was stacked as the burst's last frame, its 3 h gap filled with motion blur. Refuse, naming it."""
    d = write_jpegs(frames, tmp_path / "in", fields=lambda k: cf.camera_fields(
        shot(k) + datetime.timedelta(hours=3 if k == N - 1 else 0)))
    out_dir = tmp_path / "o"
    out_dir.mkdir()
    assert stack(d, out_dir / "r.tiff") == 2
    err = capsys.readouterr().err
    assert f"DSC_{N - 1:04d}.jpg" in err and "move" in err
    assert list(out_dir.iterdir()) == []


def test_the_sidecar_lists_each_warning_once(frames, tmp_path, capsys):
    d = write_jpegs(frames, tmp_path / "in", name=lambda k: f"DSC_{N - 1 - k:04d}.jpg")
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    warnings = sidecar(out)["input"]["warnings"]
    assert len(warnings) == 1 and "capture order" in warnings[0], warnings


def test_the_card_s_dcim_folder_says_which_subfolder_holds_the_frames(frames, tmp_path, capsys):
    """`sssi stack /media/card/DCIM`: the frames are in DCIM/100CANON; the error must say so."""
    write_jpegs(frames, tmp_path / "DCIM" / "100CANON", name=lambda k: f"IMG_{k + 1:04d}.JPG")
    (tmp_path / "DCIM" / "101CANON").mkdir()
    assert stack(tmp_path / "DCIM", tmp_path / "r.tiff") == 2
    err = capsys.readouterr().err
    assert "100CANON" in err and f"{N} frames" in err and "101CANON" not in err
