"""A star-field slew writes the stack so far as ``NAME_partN``: a write that fails (a full disk, a
name taken) keeps that segment as the final result is kept (``UnwrittenResult``), so that it can
be written again (the daemon's ``sssi save NAME_partN``) instead of being lost with its pixels."""
from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest

from sssi_capture.capture import Exposure, ExposureFailed, ExposureRequest, PipelineConfig
from sssi_capture.sim.camera import SyntheticCamera
from sssi_capture.stacker import StackConfig


def _live_slew(out_dir: Path, overwrite: bool = False):
    sim = dict(width=480, height=360, stars="bright", bit_depth=16, exposure_s=2.0, interval_s=10.0,
               star_drift_px_s=(0.5, 0.2), star_slew_frame=6)
    stop = threading.Event()
    events: list[tuple[str, dict]] = []

    def emit(kind, payload):
        events.append((kind, payload))
        if kind == "frame_aligned" and payload["seq"] >= 12:
            stop.set()

    with SyntheticCamera(sim) as cam:
        exp = Exposure(cam, ExposureRequest(until_stopped=True, blur_fill="off", name="live", overwrite=overwrite),
                       out_dir, PipelineConfig(stack=StackConfig(slew_frames=3)), emit=emit, stop=stop)
        try:
            return exp.run(), events
        except ExposureFailed as e:
            return e, events


def test_a_segment_a_full_disk_refused_is_kept_with_the_final_result_and_writes_whole_elsewhere(small_disk,
                                                                                                  tmp_path):
    failed, events = _live_slew(small_disk)
    assert isinstance(failed, ExposureFailed), failed
    assert failed.reason == "disk_full" and failed.unwritten is not None
    [seg] = failed.unwritten_segments
    assert seg.name == "live_part1" and seg.sidecar["ended_by"] == "slew" and seg.sidecar["frames_accepted"] == 6
    restarted = [p for k, p in events if k == "stack_restarted"]
    assert len(restarted) == 1 and restarted[0].get("unwritten") is True and "paths" not in restarted[0]
    assert "live_part1.tiff" in restarted[0]["error"] and "MB" in restarted[0]["error"], restarted[0]
    assert "not written" in restarted[0]["message"], restarted[0]
    assert [p.name for p in small_disk.iterdir() if p.name.startswith("live")] == []  # nothing half-written
    final = failed.unwritten.sidecar["segments"][0]
    assert final["unwritten"] is True and final["code"] == "disk_full"
    paths = seg.write(tmp_path / "else")
    side = json.loads(Path(paths["sidecar"]).read_text())
    assert Path(paths["tiff"]).name == "live_part1.tiff" and side["segment"] == 1 and side["frames_accepted"] == 6
    assert seg.image.shape == (360, 480)


def test_a_segment_whose_name_is_taken_is_kept_on_a_finished_exposure(tmp_path):
    (tmp_path / "live_part1.tiff").write_bytes(b"an earlier run's")
    out, events = _live_slew(tmp_path)
    assert not isinstance(out, ExposureFailed), out
    assert (tmp_path / "live_part1.tiff").read_bytes() == b"an earlier run's"
    [seg] = out.unwritten
    assert seg.name == "live_part1" and seg.sidecar["ended_by"] == "slew"
    side = json.loads(Path(out.paths["sidecar"]).read_text())
    assert side["segments"][0]["unwritten"] is True and "live_part1" in side["segments"][0]["error"]
    paths = seg.write(tmp_path, "live_first_field")
    assert Path(paths["tiff"]).name == "live_first_field.tiff"
    assert json.loads(Path(paths["sidecar"]).read_text())["frames_accepted"] == 6


def test_a_real_daemon_keeps_a_segment_it_could_not_write_for_sssi_save(tmp_path, capsys):
    """The daemon held only the final result for ``save``: a slew's ``NAME_part1`` that could not be
    written (its name taken) was said in the sidecar and lost with the daemon's memory."""
    from daemon_util import running_daemon

    sim = dict(width=480, height=360, stars="bright", bit_depth=16, exposure_s=2.0, interval_s=10.0,
               star_drift_px_s=[0.5, 0.2], star_slew_frame=6)
    cfg = {"fake": {"sim": sim, "realtime": False}, "stack": {"slew_frames": 3}}
    out = tmp_path / "d" / "out"
    out.mkdir(parents=True)
    (out / "night_part1.tiff").write_bytes(b"an earlier run's")
    with running_daemon(tmp_path / "d", cfg) as (proc, ready, c):
        from sssi_capture.cli import main as cli_main

        ep = ["--connect", ready["command"], "--events", ready["events"]]
        assert cli_main(["expose", "--frames", "13", "--name", "night", "--blur-fill", "off", "-q", *ep]) == 0
        err = capsys.readouterr().err
        assert "night_part1 could not be written and is kept by the daemon: `sssi save night_part1`" in err, err
        st = c.call("status")
        assert st["unsaved"] == ["night_part1"], st
        saved = c.call("save", name="night_part1", as_name="night_first_field", timeout_s=60)
        assert Path(saved["paths"]["tiff"]).name == "night_first_field.tiff", saved
        assert json.loads((out / "night_first_field.json").read_text())["frames_accepted"] == 6
        assert c.call("status")["unsaved"] == []
        got = c.call("result", name="night_first_field")  # read back from its sidecar, as any result
        assert got["partial"] is False and got["stop_reason"] == "complete", got
    assert (out / "night_part1.tiff").read_bytes() == b"an earlier run's"


def test_a_segment_of_fits_frames_keeps_their_row_order_as_the_final_result_does(tmp_path):
    """FITS input keeps its rows as stored (``row_order``): a slew's ``NAME_part1`` was written
    flipped and marked BOTTOM-UP while ``NAME`` of the same frames was not (its options were a near-copy
    of the final result's, without ``row_order``)."""
    from astropy.io import fits

    class FitsFramesCamera(SyntheticCamera):  # frames as a FITS folder's decode states them
        def _raw_frames(self, burst):
            for fr in super()._raw_frames(burst):
                fr.metadata["fits_row_order"] = "TOP-DOWN"
                yield fr

    sim = dict(width=480, height=360, stars="bright", bit_depth=16, exposure_s=2.0, interval_s=10.0,
               star_drift_px_s=(0.5, 0.2), star_slew_frame=6)
    with FitsFramesCamera(sim) as cam:
        out = Exposure(cam, ExposureRequest(n_frames=13, blur_fill="off", name="rows"), tmp_path,
                       PipelineConfig(stack=StackConfig(slew_frames=3), output_format="fits")).run()
    assert out.unwritten == [] and (tmp_path / "rows_part1.fits").exists(), out
    part = fits.getheader(tmp_path / "rows_part1.fits")
    final = fits.getheader(tmp_path / "rows.fits")
    assert final["ROWORDER"] == "TOP-DOWN", final
    assert part["ROWORDER"] == final["ROWORDER"], part


def test_a_failed_exposure_s_error_names_the_segments_the_daemon_keeps_too(small_disk, tmp_path):
    """A full disk refused both a slew's ``NAME_part1`` and the final ``NAME``: the daemon kept both
    for ``save``, but the exposure's final error named only ``NAME`` (``_hold_unwritten``'s answer was
    dropped on the failure path), so the segment was said nowhere but in ``status``."""
    from daemon_util import collect_until, running_daemon, start_exposure

    sim = dict(width=480, height=360, stars="bright", bit_depth=16, exposure_s=2.0, interval_s=10.0,
               star_drift_px_s=[0.5, 0.2], star_slew_frame=6)
    cfg = {"fake": {"sim": sim, "realtime": False}, "stack": {"slew_frames": 3}, "output_dir": str(small_disk)}
    with running_daemon(tmp_path / "d", cfg) as (proc, ready, c):
        mid = start_exposure(c, n_frames=13, name="night", blur_fill="off")
        last = collect_until(c, mid)[-1][0]
        assert last["type"] == "error" and last["data"]["code"] == "disk_full", last
        assert sorted(c.call("status")["unsaved"]) == ["night", "night_part1"]
        assert last["data"]["unsaved_segments"] == ["night_part1"], last
        assert "`sssi save night_part1`" in last["data"]["message"], last


def test_a_segment_saved_or_discarded_is_not_held_on_in_the_daemon_s_kept_results(tmp_path):
    """The outcome the daemon keeps (up to 100, for ``result``) carried its slew segments' images
    (``ExposureOutcome.unwritten``): one discarded or saved stayed in memory, 24 MP float32 RGB
    being ~290 MB each, for the next 100 results."""
    import gc
    import weakref
    from types import SimpleNamespace

    import numpy as np

    from sssi_capture.capture import ExposureOutcome
    from sssi_capture.frames import StopReason
    from sssi_capture.service.daemon import Daemon
    from sssi_capture.service.protocol import SaveArgs
    from sssi_capture.service.unsaved import save_unwritten
    from sssi_capture.unwritten import UnwrittenResult

    seg = UnwrittenResult("n_part1", np.zeros((12, 16), np.float32), {"partial": False, "stop_reason": "complete"})
    d = Daemon.__new__(Daemon)
    vars(d).update(unsaved={}, s=SimpleNamespace(output_dir=tmp_path), results={}, last_result=None)
    outcome = ExposureOutcome("n", {}, False, StopReason.COMPLETE, unwritten=[seg])
    d._keep_result(outcome)
    assert d._hold_unwritten(outcome.unwritten) == {"unsaved": ["n_part1"]}
    gone = weakref.ref(seg)
    del seg, outcome
    save_unwritten(d, "m1", SaveArgs(name="n_part1", discard=True))
    gc.collect()
    assert gone() is None and d.unsaved == {} and list(d.results) == ["n"]


def test_a_segment_whose_write_fails_otherwise_is_kept_too(tmp_path, monkeypatch):
    """Only OSError and a taken name kept the segment; any other failure of its write (a writer's
    bug, a codec's error) said "could not write" and dropped its pixels, where docs/protocol.md says a
    segment whose write failed is kept."""
    from sssi_capture.unwritten import UnwrittenResult

    real = UnwrittenResult.write

    def write(self, out_dir, *a, **k):
        if self.name.endswith("_part1"):
            raise RuntimeError("the encoder broke")
        return real(self, out_dir, *a, **k)

    monkeypatch.setattr(UnwrittenResult, "write", write)
    out, events = _live_slew(tmp_path)
    assert not isinstance(out, ExposureFailed), out
    [seg] = out.unwritten
    assert seg.name == "live_part1" and seg.image is not None
    [restarted] = [p for k, p in events if k == "stack_restarted"]
    assert restarted["unwritten"] is True and restarted["code"] == "write_failed" and "encoder broke" in restarted["error"]
