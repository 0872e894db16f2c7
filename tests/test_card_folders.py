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


def test_a_raw_and_its_dng_conversion_in_one_folder_stack_each_shot_once(frames, tmp_path, capsys):
    """IMG_0001.CR2 beside IMG_0001.dng made from it (Adobe's converter writes it into the same
    folder): both were stacked, each shot twice at the same instant; the same times made the capture
    times unusable (30 fps assumed) and the integrated exposure was doubled."""
    pytest.importorskip("pidng")
    import dng

    d = tmp_path / "card"
    d.mkdir()
    for k in range(N):
        raw = cf.dng_with_exif(dng.mosaic_rggb((frames[k] / 255.0) ** 2.2), shot(k), 0.01)
        (d / f"IMG_{k + 1:04d}.CR2").write_bytes(raw)  # LibRaw reads by content: the DNG's bytes stand in
        (d / f"IMG_{k + 1:04d}.dng").write_bytes(raw)
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    err = capsys.readouterr().err
    side = sidecar(out)
    assert side["frames_seen"] == N and side["frames_accepted"] == N
    assert [f["file"] for f in side["frames"]] == [f"IMG_{k + 1:04d}.CR2" for k in range(N)]  # the camera's own
    assert [f["t_start_s"] for f in side["frames"]] == pytest.approx([k * INTERVAL_S for k in range(N)], abs=1e-6)
    assert side["integrated_exposure_s"] == pytest.approx(N * 0.01)
    assert "IMG_0001.dng" in err and "DNG" in err and "IMG_0001.CR2" in err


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


def _icc(desc_text: str, primaries, curve: bytes) -> bytes:
    """A minimal ICC v2 RGB display profile: description, D50 white, colorants, one tone curve."""
    import struct

    def s15(v):
        return struct.pack(">i", int(round(v * 65536)))

    def xyz(x, y, z):
        return b"XYZ \0\0\0\0" + s15(x) + s15(y) + s15(z)

    a = desc_text.encode() + b"\0"
    desc = b"desc\0\0\0\0" + struct.pack(">I", len(a)) + a + b"\0" * 8 + b"\0" * 3 + b"\0" * 67
    tags = [(b"desc", desc), (b"wtpt", xyz(0.9642, 1.0, 0.8249))] + [
        (sig, xyz(*p)) for sig, p in zip((b"rXYZ", b"gXYZ", b"bXYZ"), primaries)] + [
        (b"rTRC", curve), (b"gTRC", curve), (b"bTRC", curve)]
    off, entries, body = 128 + 4 + 12 * len(tags), [], b""
    for sig, d in tags:
        entries.append(struct.pack(">4sII", sig, off + len(body), len(d)))
        body += d + b"\0" * ((-len(d)) % 4)
    table = struct.pack(">I", len(tags)) + b"".join(entries)
    head = (struct.pack(">I", 128 + len(table) + len(body)) + b"\0" * 4 + struct.pack(">I", 0x02100000) + b"mntrRGB XYZ "
            + b"\0" * 12 + b"acsp" + b"\0" * 28 + s15(0.9642) + s15(1.0) + s15(0.8249) + b"\0" * 48)
    return head + table + body


_SRGB_CURVE = b"para\0\0\0\0\0\x03\0\0" + b"".join(
    int(round(v * 65536)).to_bytes(4, "big") for v in (2.4, 1 / 1.055, 0.055 / 1.055, 1 / 12.92, 0.04045))
ADOBE_RGB = _icc("Adobe RGB (1998)", ((0.6097559, 0.3111242, 0.0194811), (0.2052401, 0.6256560, 0.0608902),
                                      (0.1492240, 0.0632197, 0.7448387)), b"curv\0\0\0\0\0\0\0\x01\x02\x33\0\0")
DISPLAY_P3 = _icc("Display P3", ((0.5151, 0.2412, -0.0011), (0.2920, 0.6922, 0.0419), (0.1571, 0.0666, 0.7841)),
                  _SRGB_CURVE)
SRGB = _icc("sRGB IEC61966-2.1", ((0.4360747, 0.2225045, 0.0139322), (0.3850649, 0.7168786, 0.0971045),
                                  (0.1430804, 0.0606169, 0.7141733)), _SRGB_CURVE)


@pytest.mark.parametrize("profile, name", [(ADOBE_RGB, "Adobe RGB (1998)"), (DISPLAY_P3, "Display P3"), (SRGB, None)])
def test_a_jpeg_in_another_colour_space_than_srgb_is_said(frames, tmp_path, capsys, profile, name):
    """A camera set to Adobe RGB (or a phone's Display P3) embeds that profile: the files are decoded
    as sRGB and the result is labelled linear sRGB, so its colours are off. At least say so."""
    d = tmp_path / "in"
    d.mkdir()
    for k in range(N):
        (d / f"DSC_{k:04d}.jpg").write_bytes(cf.exif_jpeg(frames[k], cf.camera_fields(shot(k)), icc=profile))
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    err = capsys.readouterr().err
    warnings = sidecar(out)["input"]["warnings"]
    if name is None:
        assert "ICC" not in err and not warnings
    else:
        assert f"'{name}'" in err and "DSC_0000.jpg" in err and "sRGB" in err
        assert any(name in w for w in warnings)


def test_a_camera_set_to_adobe_rgb_without_a_profile_is_said(frames, tmp_path, capsys):
    """Cameras in Adobe RGB mode often embed no ICC profile: EXIF ColorSpace is 'uncalibrated' and
    the DCF interoperability index R03 says Adobe RGB."""
    fields = lambda k: {**cf.camera_fields(shot(k)), "Exif.Photo.ColorSpace": "65535",
                        "Exif.Iop.InteroperabilityIndex": "R03"}
    d = write_jpegs(frames, tmp_path / "in", fields=fields, name=lambda k: f"_DSC{k:04d}.JPG")
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    err = capsys.readouterr().err
    assert "_DSC0000.JPG is in the colour space 'Adobe RGB" in err


def test_a_camera_turned_to_portrait_mid_burst_is_a_clear_error(tmp_path, capsys):
    """Frames 0-2 landscape (Orientation 1), 3-5 with the camera turned (Orientation 6: the sensor
    saw the scene turned a quarter): they cannot be registered to each other; they were rejected as
    out_of_range without a word on why. One error naming the first turned file and the fix."""
    d = tmp_path / "sim"
    write_burst(SimConfig(width=240, height=240, n_frames=N, sprite=False, color=True, seed=5, exposure_s=0.01,
                          interval_s=INTERVAL_S), d)
    src = [cv2.cvtColor(cv2.imread(str(d / f"frame_{k:04d}.png")), cv2.COLOR_BGR2RGB) for k in range(N)]
    turned = [1, 1, 1, 6, 6, 6]
    rgb = [src[k] if turned[k] == 1 else np.ascontiguousarray(np.rot90(src[k], -1)) for k in range(N)]
    card = write_jpegs(rgb, tmp_path / "in",
                       fields=lambda k: {**cf.camera_fields(shot(k)), "Exif.Image.Orientation": str(turned[k])})
    out_dir = tmp_path / "o"
    out_dir.mkdir()
    assert stack(card, out_dir / "r.tiff") == 2
    err = capsys.readouterr().err
    assert "DSC_0003.jpg" in err and "Orientation 6" in err and "DSC_0000.jpg" in err and "move" in err
    assert list(out_dir.iterdir()) == []


@pytest.mark.parametrize("suffix", [".tif", ".png"])
def test_a_16_bit_file_with_a_non_linear_profile_is_said_to_be_taken_as_linear(frames, tmp_path, capsys, suffix):
    """16-bit TIFF/PNG exports from a raw converter are usually sRGB-encoded, and they say so in their
    ICC profile; 16-bit files are taken as linear unless told, so the result came out far too bright,
    silently. Say so, naming --encoding srgb; with it, nothing to say."""
    import tifffile

    d = tmp_path / "in"
    d.mkdir()
    for k in range(N):
        px = frames[k].astype(np.uint16) * 257
        if suffix == ".tif":
            tifffile.imwrite(d / f"f{k}.tif", px, photometric="rgb", iccprofile=SRGB)
        else:
            (d / f"f{k}.png").write_bytes(_png_with_icc(px, SRGB))
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    err = capsys.readouterr().err
    assert f"f0{suffix}" in err and "taken as linear" in err and "--encoding srgb" in err
    assert stack(d, tmp_path / "s.tiff", "--no-blur", "--encoding", "srgb") == 0
    assert "taken as linear" not in capsys.readouterr().err


def _png_with_icc(rgb16: np.ndarray, profile: bytes) -> bytes:
    """A 16-bit RGB PNG (OpenCV's encoder) with an iCCP chunk put in after IHDR."""
    import struct
    import zlib

    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb16, cv2.COLOR_RGB2BGR))
    data = buf.tobytes()
    body = b"sRGB\0\0" + zlib.compress(profile)
    chunk = struct.pack(">I", len(body) - 0) + b"iCCP" + body + struct.pack(">I", zlib.crc32(b"iCCP" + body))
    return data[:33] + chunk + data[33:]


def test_a_rejected_frame_is_named_by_its_file(frames, tmp_path, capsys):
    """Frames go in capture order, so `frame 1 rejected` is not DSC_0001.jpg: with names running
    backwards, the blank frame (DSC_0001.jpg, shot 5th) must be named by its file on stderr and in
    the sidecar's frame list."""
    blank = [f if k != N - 2 else np.full_like(f, 128) for k, f in enumerate(frames)]
    d = write_jpegs(blank, tmp_path / "in", name=lambda k: f"DSC_{N - 1 - k:04d}.jpg")
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    err = capsys.readouterr().err
    line = next(ln for ln in err.splitlines() if "rejected: blank" in ln)
    assert "DSC_0001.jpg" in line, line
    side = sidecar(out)
    assert [f["file"] for f in side["frames"]] == [f"DSC_{N - 1 - k:04d}.jpg" for k in range(N)]
    assert [f["file"] for f in side["frames"] if not f["accepted"]] == ["DSC_0001.jpg"]


def test_a_float_tiff_with_nan_and_inf_pixels_stacks_without_nan(frames, tmp_path, capsys):
    """Float TIFFs from other tools may mark dead pixels NaN or inf (as FITS ones do, which were
    already cleaned): they took every frame's registration and the result to NaN."""
    import tifffile

    d = tmp_path / "in"
    d.mkdir()
    for k in range(N):
        lin = ((frames[k] / 255.0) ** 2.2).astype(np.float32)
        lin[10:12, 20:30] = np.nan
        lin[50, 50] = np.inf
        tifffile.imwrite(d / f"f{k}.tif", lin, photometric="rgb")
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    img = tifffile.imread(out)
    assert np.isfinite(img).all()
    assert sidecar(out)["frames_accepted"] == N


def test_a_folder_of_files_we_do_not_read_says_what_they_are(tmp_path, capsys):
    """An iPhone's HEIC burst: the error names the kind found and the fix, not only what we read."""
    d = tmp_path / "in"
    d.mkdir()
    for k in range(3):
        (d / f"IMG_{k:04d}.HEIC").write_bytes(b"\0\0\0\x18ftypheic" + bytes(200))
    (d / ".DS_Store").write_bytes(bytes(10))
    assert stack(d, tmp_path / "r.tiff") == 2
    err = capsys.readouterr().err
    assert "3 .heic files" in err and "convert" in err and "DS_Store" not in err


def test_offsets_on_some_files_only_do_not_shift_those_an_hour(frames, tmp_path, capsys):
    """One file re-saved by an editor that dropped OffsetTimeOriginal: one clock, so the local times
    are compared as they are (putting only the others in UTC moved them an hour from it)."""
    d = write_jpegs(frames, tmp_path / "in", fields=lambda k: cf.camera_fields(shot(k), offset=None if k == 2
                                                                              else "+01:00"))
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    assert [f["t_start_s"] for f in sidecar(out)["frames"]] == pytest.approx(
        [k * INTERVAL_S for k in range(N)], abs=1e-6)


def test_a_motion_photo_s_video_after_the_jpeg_is_not_taken_for_truncation(frames, tmp_path):
    """Phones append a video after the JPEG's end (motion photos): its bytes may hold anything,
    0xFFDA included; the JPEG itself is whole and must be stacked."""
    d = write_jpegs(frames, tmp_path / "in")
    rng = np.random.default_rng(3)
    trailer = b"\0\0\0\x18ftypmp42" + rng.integers(0, 256, 4096, dtype=np.uint8).tobytes() + b"\xff\xda\x00\x08"
    for k in range(N):
        p = d / f"DSC_{k:04d}.jpg"
        p.write_bytes(p.read_bytes() + trailer)
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    assert sidecar(out)["frames_accepted"] == N


def test_an_earlier_result_written_into_the_folder_is_not_stacked_again(frames, tmp_path, capsys):
    """`sssi stack DIR -o DIR/result.tiff`, then again: the first run's result.tiff and its preview
    result.jpg were taken as frames (the preview blended in, the float TIFF crashed the warp:
    'warp and sum failed: TypeError', a partial result, exit 1). Skip them, saying so."""
    d = write_jpegs(frames, tmp_path / "in")
    assert stack(d, d / "result.tiff", "--no-blur") == 0
    capsys.readouterr()
    out = tmp_path / "again.tiff"
    assert stack(d, out, "--no-blur") == 0
    err = capsys.readouterr().err
    side = sidecar(out)
    assert side["frames_seen"] == N and side["frames_accepted"] == N and side["partial"] is False
    assert side["input"]["timing"]["times"] == "metadata"
    assert "result.tiff" in err and "result.jpg" in err and "earlier result" in err


def test_a_float_tiff_among_jpegs_is_a_clear_error_not_a_crash(frames, tmp_path, capsys):
    """An exported float TIFF dropped among the camera's JPEGs: one error naming it, not 'warp and
    sum failed: TypeError' with a partial result."""
    import tifffile

    d = write_jpegs(frames, tmp_path / "in")
    tifffile.imwrite(d / "DSC_0099.tif", ((frames[0] / 255.0) ** 2.2).astype(np.float32), photometric="rgb")
    out_dir = tmp_path / "o"
    out_dir.mkdir()
    assert stack(d, out_dir / "r.tiff", "--no-blur") == 2
    err = capsys.readouterr().err
    assert "DSC_0099.tif" in err and "float" in err and "move" in err and "TypeError" not in err
    assert list(out_dir.iterdir()) == []


def test_a_grey_frame_among_colour_ones_is_said_to_be_grey(frames, tmp_path, capsys):
    """The error said 'f8.png is 320x240 but the burst is 320x240': the sizes agree, the channels
    do not; say that."""
    d = write_jpegs(frames, tmp_path / "in")
    cv2.imwrite(str(d / "DSC_0099.png"), cv2.cvtColor(frames[0], cv2.COLOR_RGB2GRAY))
    assert stack(d, tmp_path / "r.tiff", "--no-blur") == 2
    err = capsys.readouterr().err
    assert "DSC_0099.png is greyscale" in err and "colour" in err and "320x240 but the burst is 320x240" not in err


def test_an_unsupported_first_file_is_the_same_error_with_the_fill_off(tmp_path, capsys):
    """The fill's exposure probe reads frames first and gave exit 2 with the file's own error; with
    --no-blur the same folder gave exit 1, 'no frame was accepted, so there is nothing to write: ...'."""
    import tifffile as tf

    d = tmp_path / "in"
    d.mkdir()
    for i in range(3):
        tf.imwrite(d / f"f{i}.tiff", np.full((64, 64), 0.5, np.float64))
    for args in ((), ("--no-blur",)):
        assert stack(d, tmp_path / "r.tiff", *args) == 2
        err = capsys.readouterr().err
        assert "cannot read f0.tiff" in err and "no frame was accepted" not in err


def test_a_camera_file_s_metadata_is_read_without_opening_it_again(frames, tmp_path, monkeypatch):
    """exiv2 reads the file; only a PNG's bit depth (IHDR, which exiv2 does not give) needs its header
    read again: every JPEG and RAW of a card folder was opened a second time for it."""
    import builtins

    from sssi_capture import metadata

    jpg = write_jpegs(frames, tmp_path / "in") / "DSC_0000.jpg"
    png = tmp_path / "in" / "f.png"
    cv2.imwrite(str(png), frames[0].astype(np.uint16) * 257)
    opened = []
    real_open = builtins.open
    monkeypatch.setattr(builtins, "open", lambda f, *a, **k: opened.append(str(f)) or real_open(f, *a, **k))
    assert metadata.read_meta(jpg).time_s is not None
    assert opened == []
    assert metadata.read_meta(png).bits_per_sample == 16 and opened == [str(png)]


def test_a_file_without_sub_seconds_among_ones_with_them_keeps_its_place(frames, tmp_path, capsys):
    """One file re-saved without SubSecTimeOriginal, in a burst whose others have it: the times are
    not used (that is said), so the order must not be taken from them either; its whole-second time
    sorted it before the frames of its own second (DSC_0003 stacked first, 'names disagree')."""
    d = write_jpegs(frames, tmp_path / "in", fields=lambda k: cf.camera_fields(shot(k), subsec=k != 3))
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    err = capsys.readouterr().err
    assert "DSC_0003.jpg has a capture time without sub-seconds" in err and "disagree" not in err, err
    from sssi_capture.drivers.fake import ReplayCamera

    cam = ReplayCamera(str(d))
    cam.open()
    assert [f.name for f in cam.files] == [f"DSC_{k:04d}.jpg" for k in range(N)]


def test_sssi_stack_reads_each_file_s_metadata_once(frames, tmp_path, monkeypatch):
    """`sssi stack` opened the folder to check it, again to run it, and a third time to read frames
    ahead for the exposure estimate: every file's metadata was read three times."""
    from sssi_capture import metadata

    d = tmp_path / "in"
    d.mkdir()
    for k in range(N):  # PNGs: no timing anywhere, so the exposure is estimated (the frames read ahead)
        cv2.imwrite(str(d / f"f{k}.png"), cv2.cvtColor(frames[k], cv2.COLOR_RGB2BGR))
    read = []
    real = metadata.read_meta
    monkeypatch.setattr(metadata, "read_meta", lambda f, *a, **k: read.append(str(f)) or real(f, *a, **k))
    assert stack(d, tmp_path / "r.tiff") == 0
    assert "estimate" in json.dumps(sidecar(tmp_path / "r.tiff")["timing"])
    assert sorted(read) == sorted(str(d / f"f{k}.png") for k in range(N))


def test_a_16_bit_file_among_8_bit_ones_is_a_clear_error_not_a_blend(frames, tmp_path, capsys):
    """A 16-bit PNG (taken as linear) among the camera's 8-bit JPEGs (sRGB) was blended in, far too
    bright; now one error naming it."""
    d = write_jpegs(frames, tmp_path / "in")
    cv2.imwrite(str(d / "DSC_0099.png"), cv2.cvtColor(frames[0], cv2.COLOR_RGB2BGR).astype(np.uint16) * 257)
    out_dir = tmp_path / "o"
    out_dir.mkdir()
    assert stack(d, out_dir / "r.tiff", "--no-blur") == 2
    err = capsys.readouterr().err
    assert "DSC_0099.png" in err and "16-bit" in err and "8-bit" in err and "move" in err
    assert list(out_dir.iterdir()) == []


def test_one_file_without_exif_keeps_the_bursts_own_timing(frames, tmp_path, capsys):
    """One frame re-saved by an editor (its EXIF gone) among the camera's: it took the whole burst's
    timing to 30 fps, exposure = frame period, and so no blur fill. Now the burst keeps its capture
    times and exposures; the bare file is timed between its neighbours by name, and named."""
    d = write_jpegs(frames, tmp_path / "in")
    cv2.imwrite(str(d / "DSC_0003.jpg"), cv2.cvtColor(frames[3], cv2.COLOR_RGB2BGR))  # re-saved: no EXIF
    out = tmp_path / "r.tiff"
    assert stack(d, out) == 0
    err = capsys.readouterr().err
    assert "DSC_0003.jpg has no EXIF" in err
    side = sidecar(out)
    assert side["input"]["timing"]["times"] == "metadata" and side["input"]["timing"]["exposure"] == "metadata"
    assert [f["t_start_s"] for f in side["frames"]] == pytest.approx([k * INTERVAL_S for k in range(N)], abs=1e-6)
    assert side["frames_accepted"] == N and side["blur_fill"]["applied"]


def test_a_folder_of_one_camera_jpeg_is_stacked_as_one_frame_not_a_failure_to_open(frames, tmp_path, capsys):
    """A folder holding one shot off the card (EXIF time and exposure): it ended "opening the camera
    failed: IndexError", exit 1, as if a bug. One frame is a result of one frame, with its exposure."""
    d = tmp_path / "in"
    d.mkdir()
    (d / "IMG_0001.JPG").write_bytes(cf.exif_jpeg(frames[0], cf.camera_fields(shot(0))))
    out = tmp_path / "r.tiff"
    assert stack(d, out) == 0
    side = sidecar(out)
    assert side["frames_accepted"] == 1 and side["integrated_exposure_s"] == pytest.approx(0.01)
    assert "IndexError" not in capsys.readouterr().err


def test_a_portrait_burst_of_16_bit_tiffs_is_read_and_stays_portrait(frames, tmp_path, capsys):
    """A camera set to TIFF (Nikon's TIFF-RGB), held in portrait: each file says Orientation 6.
    OpenCV reads no TIFF whose Orientation is 5-8, so every frame was 'corrupt' and the stack failed;
    our own portrait result could not be read back either (as a --flat, or stacked again)."""
    import tifffile

    d = tmp_path / "in"
    d.mkdir()
    for k in range(N):
        lin = ((frames[k] / 255.0) ** 2.2 * 65535).astype(np.uint16)
        tifffile.imwrite(d / f"DSC_{k:04d}.TIF", lin, photometric="rgb", extratags=[(274, "H", 1, 6, True)])
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--fps", "20", "--exposure-s", "0.01") == 0
    side = sidecar(out)
    assert side["frames_accepted"] == N, capsys.readouterr().err
    with tifffile.TiffFile(out) as tf:
        assert int(tf.pages[0].tags["Orientation"].value) == 6
        assert tf.pages[0].shape[:2] == (240, 320)  # the sensor's rows, turned by the tag as the frames were
    again = tmp_path / "again"
    again.mkdir()
    out.rename(again / "r1.tiff")  # without its sidecar: a result copied elsewhere, stacked as a frame
    assert stack(again, tmp_path / "r2.tiff", "--no-blur") == 0
    assert sidecar(tmp_path / "r2.tiff")["frames_accepted"] == 1


def test_a_frame_from_another_canon_is_named_by_its_model_without_the_make_twice(frames, tmp_path, capsys):
    """Canon's EXIF says Make "Canon", Model "Canon EOS R5": the error said "taken with Canon Canon
    EOS R5"; it names the camera as the FITS INSTRUME does."""
    def fields(k):
        return {**cf.camera_fields(shot(k), model="Canon EOS R6" if k == 4 else "Canon EOS R5"),
                "Exif.Image.Make": "Canon"}
    d = write_jpegs(frames, tmp_path / "in", fields=fields, name=lambda k: f"IMG_{k + 1:04d}.JPG")
    assert stack(d, tmp_path / "r.tiff") == 2
    err = capsys.readouterr().err
    assert "IMG_0005.JPG was taken with Canon EOS R6 but IMG_0001.JPG with Canon EOS R5" in err, err


def test_an_odd_file_mid_folder_with_overwrite_keeps_the_earlier_result(frames, tmp_path, capsys):
    """`stack DIR -o r.tiff --overwrite` where a 16-bit file sits among the JPEGs: the frames before
    it were written over the earlier r.tiff (said as "sssi: writing"), then deleted, so the earlier
    result was lost to a run that failed. A run refused for its input writes nothing."""
    good = write_jpegs(frames, tmp_path / "good")
    out = tmp_path / "o" / "r.tiff"
    out.parent.mkdir()
    assert stack(good, out, "--no-blur") == 0
    before = {p.name: p.read_bytes() for p in out.parent.iterdir()}
    d = write_jpegs(frames, tmp_path / "in")
    cv2.imwrite(str(d / "DSC_0003b.png"), cv2.cvtColor(frames[3], cv2.COLOR_RGB2BGR).astype(np.uint16) * 257)
    capsys.readouterr()
    assert stack(d, out, "--no-blur", "--overwrite") == 2
    err = capsys.readouterr().err
    assert "DSC_0003b.png" in err and "16-bit" in err and "sssi: writing" not in err, err
    assert {p.name: p.read_bytes() for p in out.parent.iterdir()} == before


def test_a_file_still_being_written_is_said_to_be_empty_in_words(frames, tmp_path, capsys):
    """A camera (or a card reader's copy) still writing IMG_0007.JPG: 0 bytes. It was rejected as
    "not a readable PNG/TIFF/JPEG image", after a warning "metadata unreadable ((<ErrorCode.
    kerInputDataReadFailed: 21>, 'Failed to read input data'))": exiv2's error tuple, not words."""
    d = write_jpegs(frames, tmp_path / "in", name=lambda k: f"IMG_{k + 1:04d}.JPG")
    (d / "IMG_0007.JPG").write_bytes(b"")
    out = tmp_path / "r.tiff"
    assert stack(d, out, "--no-blur") == 0
    err = capsys.readouterr().err
    assert "ErrorCode" not in err and "IMG_0007.JPG" in err and "empty" in err and "being written" in err, err
    assert sidecar(out)["frames_accepted"] == N


def test_a_shot_copied_twice_is_stacked_once_and_the_burst_keeps_its_times(frames, tmp_path, capsys):
    """The card copied twice into one folder leaves IMG_0003 (1).JPG beside IMG_0003.JPG (the same
    bytes): that shot was stacked twice, and its twin's equal capture time threw the whole burst's
    timing away ("the camera's clock does not tell the frames apart": 30 fps, no fill)."""
    import shutil

    d = write_jpegs(frames, tmp_path / "in", name=lambda k: f"IMG_{k + 1:04d}.JPG")
    shutil.copy(d / "IMG_0003.JPG", d / "IMG_0003 (1).JPG")
    out = tmp_path / "r.tiff"
    assert stack(d, out) == 0
    err = capsys.readouterr().err
    assert "IMG_0003 (1).JPG" in err and "copy of IMG_0003.JPG" in err, err
    side = sidecar(out)
    assert side["frames_seen"] == N and side["input"]["timing"]["times"] == "metadata"
    assert [f["t_start_s"] for f in side["frames"]] == pytest.approx([k * INTERVAL_S for k in range(N)], abs=1e-6)


def test_one_shot_twice_among_distinct_times_is_named_not_taken_for_a_coarse_clock(frames, tmp_path, capsys):
    """IMG_0003.JPG and an edited copy of it (other bytes, the same EXIF) among frames 50 ms apart:
    the pair's equal time was taken for a clock that cannot tell frames apart, so the whole burst
    went to 30 fps and the shot was stacked twice. It is one error naming the pair (exit 2)."""
    d = write_jpegs(frames, tmp_path / "in", name=lambda k: f"IMG_{k + 1:04d}.JPG")
    (d / "IMG_0003-edit.JPG").write_bytes(cf.exif_jpeg(frames[2], cf.camera_fields(shot(2)), quality=80))
    out = tmp_path / "o" / "r.tiff"
    out.parent.mkdir()
    assert stack(d, out) == 2
    err = capsys.readouterr().err
    assert "IMG_0003.JPG" in err and "IMG_0003-edit.JPG" in err and "same shot" in err, err
    assert not list(out.parent.iterdir())


def test_frames_alike_in_their_first_64_kb_are_not_taken_for_copies(tmp_path):
    """A planetary camera's 8-bit frames: the black sky fills their first rows (the first 64 kB alike), one
    size, no time in a header. Only files the same to the last byte are copies; the others are all stacked."""
    from sssi_capture.drivers.cardfolder import byte_copies

    rng = np.random.default_rng(2)
    files = []
    for k in range(3):
        img = np.zeros((400, 640), np.uint8)  # 256 kB of pixels, the first 120 rows (75 kB) black in each
        img[120:] = rng.integers(0, 256, (280, 640), dtype=np.uint8)
        files.append(tmp_path / f"f{k}.pgm")
        files[-1].write_bytes(b"P5 640 400 255\n" + img.tobytes())
    (tmp_path / "f1 (1).pgm").write_bytes(files[1].read_bytes())
    files.append(tmp_path / "f1 (1).pgm")
    kept, copies = byte_copies(files)
    assert kept == files[:3] and copies == [(files[3], files[1])]


def test_many_frames_alike_in_their_first_64_kb_are_each_read_about_once(tmp_path, monkeypatch):
    """A lucky-imaging folder: hundreds of frames of one size whose first 64 kB are alike (black sky) and
    that are all distinct. Each frame was compared whole with every one kept before it, reading n^2 / 2
    pairs of files (a thousand frames: a terabyte, the stack never starting); each is read about once."""
    import builtins

    from sssi_capture.drivers import cardfolder
    from sssi_capture.drivers.cardfolder import byte_copies

    rng = np.random.default_rng(5)
    files = []
    for k in range(60):
        img = np.zeros((200, 512), np.uint8)  # 100 kB, the first 70 kB black
        img[140:] = rng.integers(0, 256, (60, 512), dtype=np.uint8)
        files.append(tmp_path / f"f{k:03d}.pgm")
        files[-1].write_bytes(b"P5 512 200 255\n" + img.tobytes())
    (tmp_path / "f007 (1).pgm").write_bytes(files[7].read_bytes())
    files.append(tmp_path / "f007 (1).pgm")
    read = [0]

    class Counted:
        def __init__(self, f):
            self.f = f

        def read(self, *a):
            data = self.f.read(*a)
            read[0] += len(data)
            return data

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    monkeypatch.setattr(cardfolder, "open", lambda *a, **k: Counted(builtins.open(*a, **k)), raising=False)
    kept, copies = byte_copies(files)
    assert kept == files[:60] and copies == [(files[60], files[7])]
    assert read[0] <= 3 * sum(p.stat().st_size for p in files), read[0]
