"""The exposure pipeline's failure paths (sssi_capture/capture.py), in-process: every way an
exposure can stop ends it, with the frames stacked so far written, the failing stage named,
and no thread left behind."""
import _thread
import faulthandler
import json
import threading
import time

import numpy as np
import pytest

from sssi_capture import cli, faults
from sssi_capture.capture import Exposure, ExposureFailed, ExposureRequest, PipelineConfig
from sssi_capture.frames import StopReason
from sssi_capture.sim.burst import write_burst
from sssi_capture.sim.camera import SyntheticCamera
from sssi_capture.sim.scene import SimConfig


@pytest.fixture(autouse=True)
def hang_guard():
    """A test that hangs is killed with every thread's traceback instead of blocking CI."""
    faulthandler.dump_traceback_later(120, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()
    faults.configure("")


def pipeline_threads() -> set[threading.Thread]:
    """The pipeline's threads (objects, not names: a leaked one is never hidden by a namesake)."""
    return {t for t in threading.enumerate() if t.name.startswith("sssi")}


def fast_camera(**sim) -> SyntheticCamera:
    """A camera far faster than the stacker: pre-rendered frames, not paced."""
    cfg = dict(width=960, height=540, color=True, sprite=True, exposure_s=0.01, interval_s=0.02, **sim)
    return SyntheticCamera(SimConfig(**cfg), realtime=False, prerender=6)


def run_in_thread(exp: Exposure):
    box = {}

    def target():
        try:
            box["outcome"] = exp.run()
        except BaseException as e:  # noqa: BLE001 - the test looks at it
            box["error"] = e

    th = threading.Thread(target=target, name="test-exposure")
    th.start()
    return th, box


def test_abort_with_frames_waiting_ends_and_writes_partial(tmp_path):
    """On main before this fix, both depth-2 queues filled and the exposure never ended."""
    before = pipeline_threads()
    with fast_camera() as cam:
        abort = threading.Event()
        exp = Exposure(cam, ExposureRequest(n_frames=3000, name="ab", blur_fill="auto"), tmp_path,
                       PipelineConfig(ring_capacity=32), abort=abort)
        th, box = run_in_thread(exp)
        deadline = time.monotonic() + 30
        while exp.ring.stats.high_water < 32 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert exp.ring.stats.high_water == 32, "the ring never filled: the test did not test the waiting case"
        abort.set()
        th.join(timeout=20)
        assert not th.is_alive(), "the exposure did not end after the abort"
    out = box["outcome"]
    assert out.stop_reason == StopReason.ABORTED and out.partial
    s = out.summary
    # Everything captured is accounted for: stacked, or reported as not stacked.
    assert s["frames_accepted"] + s["frames_rejected"] + s["dropped"]["not_stacked"] == s["frames_seen"]
    assert 1 <= s["frames_accepted"] < 3000
    assert json.loads((tmp_path / "ab.json").read_text())["stop_reason"] == "aborted"
    assert pipeline_threads() <= before


def test_an_error_in_warp_and_sum_is_named_not_masked(tmp_path):
    """On main before this fix the real error was replaced by AttributeError on None.timings_ms."""
    faults.configure("warp_sum:raise@3")
    events = []
    with fast_camera() as cam:
        out = Exposure(cam, ExposureRequest(n_frames=20, name="ws"), tmp_path,
                       emit=lambda k, p: events.append((k, p))).run()
    assert out.stop_reason == StopReason.FAILED and out.partial
    assert out.summary["frames_accepted"] == 3
    errs = [p for k, p in events if k == "error" and p.get("code") == "stage_failed"]
    assert len(errs) == 1 and errs[0]["stage"] == "warp_sum" and "warp and sum failed" in errs[0]["message"]
    assert "InjectedFault" in errs[0]["message"]


def test_a_failing_event_channel_stops_the_exposure_once(tmp_path):
    calls = []

    def emit(kind, payload):
        calls.append(kind)
        if kind == "progress" and calls.count("progress") == 4:
            raise ConnectionError("client went away")

    with fast_camera() as cam:
        out = Exposure(cam, ExposureRequest(n_frames=50, name="em"), tmp_path, emit=emit).run()
    assert out.stop_reason == StopReason.FAILED
    assert out.summary["errors"][0]["stage"] == "event_emit"
    assert "ConnectionError: client went away" in out.summary["errors"][0]["message"]
    assert 4 <= out.summary["frames_accepted"] < 50
    assert calls.count("progress") == 4, "events went on being sent through a broken channel"


def test_no_blur_fill_thread_is_left_after_a_failed_exposure(tmp_path):
    """On main before this fix every failed exposure leaked its sssi-blurfill thread."""
    before = pipeline_threads()
    for i in range(3):
        faults.configure("registration:raise@4")
        with fast_camera() as cam:
            out = Exposure(cam, ExposureRequest(n_frames=30, name=f"lk{i}", blur_fill="auto"), tmp_path).run()
        assert out.stop_reason == StopReason.FAILED and out.summary["errors"][0]["stage"] == "registration"
    assert pipeline_threads() <= before


def test_no_frame_stacked_is_a_failure_naming_the_stage(tmp_path):
    faults.configure("registration:raise@0")
    with fast_camera() as cam, pytest.raises(ExposureFailed) as ei:
        Exposure(cam, ExposureRequest(n_frames=10, name="none"), tmp_path).run()
    assert ei.value.reason == "stage_failed" and "registration failed" in str(ei.value)
    assert not (tmp_path / "none.tiff").exists()


def test_blur_fill_failure_writes_the_plain_sum_and_says_so(tmp_path):
    faults.configure("blurfill_worker:raise@2")
    events = []
    with SyntheticCamera(SimConfig(width=320, height=240, sprite=True, n_frames=8)) as cam:
        out = Exposure(cam, ExposureRequest(n_frames=8, name="bf", blur_fill="auto"), tmp_path,
                       emit=lambda k, p: events.append((k, p))).run()
    assert out.stop_reason == StopReason.COMPLETE and not out.partial
    fill = out.summary["blur_fill"]
    assert fill["applied"] is False and "InjectedFault" in fill["error"]
    assert any(p.get("stage") == "blurfill_worker" for k, p in events if k == "error")


# --------------------------------------------------------------------------- sssi stack
@pytest.fixture(scope="module")
def burst(tmp_path_factory):
    d = tmp_path_factory.mktemp("burst")
    write_burst(SimConfig(width=320, height=240, n_frames=16, sprite=True, exposure_s=0.01, interval_s=0.04), d,
                truths=False)
    return d


def stack(burst, out, *extra):
    """``sssi stack`` in-process; its exit code (errors exit through SystemExit)."""
    try:
        return cli.main(["stack", str(burst), "-o", str(out / "r.tiff"), *extra])
    except SystemExit as e:
        return e.code


def interrupt_when_hung():
    """Ctrl-C (KeyboardInterrupt in the main thread) once an injected hang holds a thread."""
    def run():
        if faults.hung.wait(30):
            time.sleep(0.05)
            _thread.interrupt_main()

    threading.Thread(target=run, name="test-ctrl-c", daemon=True).start()


def test_ctrl_c_during_stack_writes_the_partial_result_and_exits_130(burst, tmp_path, capsys):
    """On main before this fix: a three-exception traceback, exit 1, nothing written."""
    faults.configure("registration:hang@6")
    interrupt_when_hung()
    rc = stack(burst, tmp_path)
    err = capsys.readouterr().err
    assert rc == 130
    assert "interrupted: wrote the partial result of the" in err
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["partial"] is True and side["stop_reason"] == "interrupted"
    assert 1 <= side["frames_accepted"] <= 6
    assert "Traceback" not in err


@pytest.mark.parametrize("flags, message", [
    (["--step", "0"], "argument --step: must be at least 1, got 0"),
    (["--max-frames", "0"], "argument --max-frames: must be at least 1, got 0"),
    (["--fps", "-3"], "argument --fps: must be more than 0, got -3"),
    (["--exposure-s", "0"], "argument --exposure-s: must be more than 0, got 0"),
    (["--start", "-1"], "argument --start: must be at least 0, got -1"),
])
def test_bad_numbers_are_refused_naming_the_flag(burst, tmp_path, capsys, flags, message):
    """On main before this fix --step 0 hung forever, and --max-frames 0 and --fps -3 were accepted."""
    assert stack(burst, tmp_path, *flags) == 2
    assert message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


# The fault matrix through `sssi stack`: every stage boundary, an exception and a hang (ended
# by Ctrl-C). Each must end, say which stage, write what was stacked, leave no thread behind.
RAISE_EXPECT = {  # point: (exit code, partial result written, text in stderr)
    "driver_open": (1, False, "opening the camera failed"),
    "driver_frames": (1, True, "the camera's frames failed"),
    "ring_put": (1, True, "handing a frame to the stacker failed"),
    "ring_get": (1, True, "taking a frame from the ring buffer failed"),
    "registration": (1, True, "registration failed"),
    "warp_sum": (1, True, "warp and sum failed"),
    "blurfill_worker": (0, False, "the blur fill failed"),  # complete, written without the fill
    "blurfill_finish": (0, False, "finishing the blur fill failed"),
    "output_write": (1, False, "writing the result failed"),
    "event_emit": (1, True, "sending an event failed"),
}


@pytest.mark.parametrize("point", faults.POINTS)
def test_fault_matrix_stack_raise(point, burst, tmp_path, capsys):
    at = 0 if point in ("driver_open", "blurfill_finish", "output_write") else 3
    faults.configure(f"{point}:raise@{at}")
    before = pipeline_threads()
    rc = stack(burst, tmp_path)
    err = capsys.readouterr().err
    code, partial, text = RAISE_EXPECT[point]
    assert rc == code, err
    assert text in err and "InjectedFault" in err
    assert "Traceback" not in err
    tiff = tmp_path / "r.tiff"
    if point in ("driver_open", "output_write"):
        assert not tiff.exists()
    else:
        side = json.loads((tmp_path / "r.json").read_text())
        assert tiff.exists() and side["partial"] is partial
        if point == "event_emit":  # the 4th event, before frame 3 is stacked
            assert 1 <= side["frames_accepted"] < 3
        else:
            assert side["frames_accepted"] == (16 if not partial else 3)
    assert pipeline_threads() <= before


@pytest.mark.parametrize("point", faults.POINTS)
def test_fault_matrix_stack_hang_then_ctrl_c(point, burst, tmp_path, capsys):
    at = 0 if point in ("driver_open", "blurfill_finish", "output_write") else 3
    faults.configure(f"{point}:hang@{at}")
    before = pipeline_threads()
    interrupt_when_hung()
    rc = stack(burst, tmp_path)
    err = capsys.readouterr().err
    assert faults.hung.is_set(), "the hang was never reached"
    assert rc == 130, err
    assert "interrupted" in err and "Traceback" not in err
    tiff = tmp_path / "r.tiff"
    if point in ("driver_open", "output_write"):
        assert not tiff.exists()  # nothing stacked yet, or interrupted while writing
    else:
        side = json.loads((tmp_path / "r.json").read_text())
        assert tiff.exists() and side["stop_reason"] == "interrupted"
        assert side["frames_accepted"] >= 1
    assert pipeline_threads() <= before


def test_the_fake_fault_points_are_off_by_default(burst, tmp_path):
    faults.configure("")
    assert stack(burst, tmp_path) == 0
    side = json.loads((tmp_path / "r.json").read_text())
    assert side["frames_accepted"] == 16 and side["partial"] is False and side["stop_reason"] == "complete"
    img = np.asarray(__import__("tifffile").imread(tmp_path / "r.tiff"))
    assert np.isfinite(img).all() and img.mean() > 0.05


def test_a_stop_before_the_burst_starts_is_not_lost():
    """stop() that comes before the capture thread has asked the driver for frames (frames()
    clears the last burst's interrupt) still ends the burst at once: here the first frame is a
    30 s exposure, paced in real time, which the thread must not wait for."""
    from sssi_capture.capture import _Capture
    from sssi_capture.ringbuffer import RingBuffer

    cam = SyntheticCamera(SimConfig(width=64, height=64, n_frames=2, exposure_s=30.0, interval_s=30.0), realtime=True)
    cam.open()
    try:
        cap = _Capture(cam, ExposureRequest(n_frames=2), RingBuffer(4), threading.Event())
        cap.stop()  # before the thread has even started
        cap.start()
        cap._thread.join(10.0)  # generous: the point is not waiting 30 s, not speed
        assert not cap._thread.is_alive() and cap.error is None
    finally:
        cam.close()


def test_a_frame_waiting_for_room_in_the_ring_when_the_capture_stops_is_handed_over():
    """A live session's stop closes the ring while the capture thread waits in it for room (the
    stacker behind, ring_policy block): the frame it held, and those the driver still handed over
    after it (gphoto: downloaded, their originals kept), were lost, in no count and not in the
    kept burst's record (put's Closed ended the thread's loop). They are handed over, as they are
    when the stop comes between two frames."""
    from sssi_capture.capture import _Capture
    from sssi_capture.frames import Frame
    from sssi_capture.ringbuffer import RingBuffer

    second = threading.Event()

    class Driver:  # hands over what it already has even once interrupted, as a camera's downloads
        def frames(self, **_):
            for seq in range(3):
                if seq == 1:
                    second.set()
                yield Frame.damaged(seq, 0.0, 0.01, "a frame")

        def interrupt(self):
            pass

    ring = RingBuffer(1)
    cap = _Capture(Driver(), ExposureRequest(n_frames=3), ring, threading.Event())
    cap.start()
    assert second.wait(10.0)
    time.sleep(0.3)  # frame 1 is waiting for room: the ring holds frame 0
    assert len(ring) == 1
    assert cap.stop(10.0)
    assert cap.error is None
    assert ring.get(timeout_s=0).seq == 0
    assert [f.seq for f in cap.leftover] == [1, 2]


def test_the_cameras_own_long_exposure_is_no_stall(tmp_path):
    """A DSLR at 15" set on the camera (or by `config set`), `sssi expose --frames 3` without
    --exposure-s: the stall limit took two frame intervals or the request's exposure, and a DSLR
    says no interval, so a frame every 15 s ended the exposure as 'stall' (frame_timeout_s 10).
    Here: 0.6 s exposures, frame_timeout_s 0.25, a camera that says no interval, as gphoto's."""

    class NoInterval(SyntheticCamera):
        def settings(self):
            return {k: v for k, v in super().settings().items() if k != "interval_s"}

    with NoInterval(SimConfig(width=160, height=120, n_frames=2, exposure_s=0.6, interval_s=0.6), realtime=True) as cam:
        out = Exposure(cam, ExposureRequest(n_frames=2, name="long", blur_fill="off"), tmp_path,
                       PipelineConfig(frame_timeout_s=0.25)).run()
    assert out.stop_reason == StopReason.COMPLETE and not out.partial, out.summary["errors"]
    assert out.summary["frames_seen"] == 2


def test_a_kept_burst_does_not_read_the_settings_a_driver_records_at_its_first_frame(tmp_path):
    """keep_raw on a driver that records the settings its burst is shot at (gphoto's burst_settings,
    taken into burst.json at the first frame kept) also read the camera's whole configuration as the
    exposure began, only to replace it at that first frame: on a DSLR, a slow read for nothing."""
    from sssi_capture.capture import _RawKeeper
    from sssi_capture.frames import Encoding, Frame, Layout, PixelFormat

    class Camera:
        name = "dslr"
        burst_settings = None  # the latest burst's; this exposure's burst sets it before its first frame
        reads = 0

        def settings(self):
            Camera.reads += 1
            return {}

    cam = Camera()
    keeper = _RawKeeper(tmp_path / "k.burst", lambda *a: None, cam)
    cam.burst_settings = {"exposure_s": 0.02}
    keeper.keep(Frame(pixels=np.full((8, 8), 100, np.uint8), seq=0, t_start_s=0.0, exposure_s=0.02,
                      pixel_format=PixelFormat(Layout.MONO, 8), encoding=Encoding.LINEAR))
    keeper.close(cam)
    meta = json.loads((tmp_path / "k.burst" / "burst.json").read_text())
    assert meta["camera"] == "dslr" and meta["camera_settings"] == {"exposure_s": 0.02}
    assert Camera.reads == 0


def test_a_kept_burst_records_the_exposure_and_interval_it_was_shot_at(tmp_path):
    # burst.json's camera_settings were the camera's own from before the burst, so a burst taken at
    # its own 20 ms said 10 ms (its per-frame exposures were right).
    with SyntheticCamera(SimConfig(width=160, height=120, exposure_s=0.01, interval_s=0.02), realtime=False) as cam:
        out = Exposure(cam, ExposureRequest(n_frames=3, name="k", exposure_s=0.02, interval_s=0.04, keep_raw=True,
                                            blur_fill="off"), tmp_path).run()
        assert cam.settings()["exposure_s"].value == 0.01  # the camera's own stayed
    assert out.summary["frames_accepted"] == 3
    meta = json.loads((tmp_path / "k.burst" / "burst.json").read_text())
    assert meta["camera_settings"]["exposure_s"] == 0.02 and meta["camera_settings"]["interval_s"] == 0.04, meta
    assert meta["exposures_s"] == [0.02] * 3


def test_kept_frames_whose_result_was_lost_are_named_and_can_be_stacked_under_their_name(tmp_path, capsys):
    # A result's write that did not finish (a full disk, a kill) leaves NAME.burst, which took the
    # name: "a result named 'k' exists" for a result that does not, and `sssi stack NAME.burst -o
    # NAME.tiff` refused too, so the frames could not get their result back under their own name.
    from sssi_capture.output import OutputError

    with SyntheticCamera(SimConfig(width=160, height=120), realtime=False) as cam:
        Exposure(cam, ExposureRequest(n_frames=3, name="k", keep_raw=True, blur_fill="off"), tmp_path).run()
        for suffix in (".tiff", ".json", ".jpg"):
            (tmp_path / f"k{suffix}").unlink()
        with pytest.raises(OutputError, match=r"kept in .*k\.burst but there is no result.*sssi stack"):
            Exposure(cam, ExposureRequest(n_frames=3, name="k"), tmp_path)
    assert cli.main(["stack", str(tmp_path / "k.burst"), "-o", str(tmp_path / "k.tiff"), "-q"]) == 0
    assert (tmp_path / "k.tiff").exists() and json.loads((tmp_path / "k.json").read_text())["frames_accepted"] == 3
    capsys.readouterr()
    with pytest.raises(SystemExit):  # now the result exists: refused as before
        cli.main(["stack", str(tmp_path / "k.burst"), "-o", str(tmp_path / "k.tiff"), "-q"])
    assert "a result named 'k' exists" in capsys.readouterr().err


def test_a_kept_burst_stacked_again_keeps_its_cameras_make_and_model(tmp_path):
    # A machine-vision or simulated camera's frames are kept as TIFF buffers without EXIF: stacked
    # again from NAME.burst, the result had no make or model, where the live result had the camera's.
    import tifffile

    with SyntheticCamera(SimConfig(width=160, height=120), realtime=False) as cam:
        Exposure(cam, ExposureRequest(n_frames=3, name="k", keep_raw=True, blur_fill="off"), tmp_path).run()
    assert cli.main(["stack", str(tmp_path / "k.burst"), "-o", str(tmp_path / "again.tiff"), "-q"]) == 0
    for name in ("k.tiff", "again.tiff"):
        with tifffile.TiffFile(tmp_path / name) as t:
            tags = t.pages[0].tags
            assert (tags["Make"].value, tags["Model"].value) == ("sssi-capture", "simulated camera"), name


def test_an_overwrite_that_keeps_raw_moves_the_earlier_kept_frames_aside_and_says_where(tmp_path):
    """``keep_raw`` with ``overwrite``: the earlier run's NAME.burst/ was reused, so its frames were
    overwritten by this run's of the same name (lost: a DSLR's originals are deleted from its card
    once kept) and the rest stayed beside the new ones, with burst.json naming only the new (a
    stack of the folder whose list no longer matches took them all). The earlier burst is moved
    aside whole, said in an event and in the sidecar, and each folder stacks as its own burst."""
    events = []
    with SyntheticCamera(SimConfig(width=160, height=120, seed=1), realtime=False) as cam:
        Exposure(cam, ExposureRequest(n_frames=5, name="k", keep_raw=True, blur_fill="off"), tmp_path).run()
    first = {p.name: p.read_bytes() for p in (tmp_path / "k.burst").iterdir()}
    assert len([n for n in first if n.endswith(".tiff")]) == 5
    with SyntheticCamera(SimConfig(width=160, height=120, seed=2), realtime=False) as cam:
        out = Exposure(cam, ExposureRequest(n_frames=3, name="k", keep_raw=True, overwrite=True, blur_fill="off"),
                       tmp_path, emit=lambda k, d: events.append((k, d))).run()
    new = sorted(p.name for p in (tmp_path / "k.burst").iterdir())
    assert new == ["burst.json", "frame_00000.tiff", "frame_00001.tiff", "frame_00002.tiff"]
    aside = [p for p in tmp_path.iterdir() if p.is_dir() and p.name != "k.burst"]
    assert len(aside) == 1 and {p.name: p.read_bytes() for p in aside[0].iterdir()} == first  # nothing lost
    said = [d for k, d in events if k == "error" and d.get("code") == "raw_burst_moved"]
    assert said and str(aside[0]) in said[0]["message"]
    assert out.summary.get("raw_burst_replaced") == str(aside[0])
    assert json.loads((tmp_path / "k.json").read_text())["raw_burst_replaced"] == str(aside[0])
    assert (aside[0] / "frame_00000.tiff").read_bytes() != (tmp_path / "k.burst" / "frame_00000.tiff").read_bytes()
    assert cli.main(["stack", str(tmp_path / "k.burst"), "-o", str(tmp_path / "again.tiff"), "-q"]) == 0
    assert json.loads((tmp_path / "again.json").read_text())["frames_accepted"] == 3


@pytest.mark.parametrize("fmt", ["tiff", "fits"])
def test_a_full_disk_names_the_path_and_the_space_needed_leaves_no_file_and_keeps_the_result(small_disk, tmp_path,
                                                                                              fmt):
    """The result (0.9 MB of float32 RGB) cannot fit on 256 kB: the error names the file and the
    space it needs, nothing is left under any name on the full disk, and the stacked result is not
    lost: the failure carries it, and it can be written elsewhere whole."""
    suffix = ".tiff" if fmt == "tiff" else ".fits"
    with SyntheticCamera(SimConfig(width=320, height=240, color=True), realtime=False) as cam:
        with pytest.raises(ExposureFailed) as e:
            Exposure(cam, ExposureRequest(n_frames=3, name="big", blur_fill="off"), small_disk,
                     PipelineConfig(output_format=fmt, output_suffix=suffix)).run()
    said = str(e.value)
    assert e.value.reason == "disk_full" and str(small_disk / f"big{suffix}") in said, said
    need = float(said.split("needs about ")[1].split(" MB")[0])
    assert 0.92 <= need <= 1.1 and "MB are free" in said, said  # the TIFF/FITS alone is 0.92 MB
    assert list(small_disk.iterdir()) == []  # no half-written file, under its name or a hidden one
    kept = e.value.unwritten
    assert kept is not None
    paths = kept.write(tmp_path / "elsewhere")
    side = json.loads((tmp_path / "elsewhere" / "big.json").read_text())
    assert side["frames_accepted"] == 3 and set(paths) == {fmt, "preview", "sidecar"}
    if fmt == "tiff":
        import tifffile

        assert tifffile.imread(paths["tiff"]).shape == (240, 320, 3)
    else:
        from astropy.io import fits

        assert fits.getdata(paths["fits"]).shape == (3, 240, 320)
