"""``keep_raw`` with ``overwrite``: the earlier NAME.burst/ is moved aside only when this run's first
frame is about to be kept there, so a start the camera refuses or fails never touches it. A camera
that writes its own files (gphoto: ``keep_originals``) writes this run's into NAME.burst.new/, which
takes NAME.burst's place at the end, once it holds a frame."""
from __future__ import annotations

import json

import cv2
import pytest

from sssi_capture import faults
from sssi_capture.capture import Exposure, ExposureFailed, ExposureRequest
from sssi_capture.drivers.base import CameraDisconnected, UnsupportedSetting
from sssi_capture.sim.camera import SyntheticCamera
from sssi_capture.sim.scene import SimConfig


class _Originals(SyntheticCamera):
    """A camera that writes its own file of every frame into the keep folder, as gphoto does."""

    def keep_originals(self, folder):
        self.keep_dir = folder

    def frames(self, **kw):
        inner = super().frames(**kw)
        try:
            for fr in inner:
                if self.keep_dir is not None:
                    name = f"{fr.seq:05d}_IMG.tiff"
                    (self.keep_dir / name).write_bytes(cv2.imencode(".tiff", fr.pixels)[1].tobytes())
                    fr.metadata["kept_file"] = name
                yield fr
        finally:
            inner.close()


def _state(tmp_path):
    return {p.name: sorted(q.name for q in p.iterdir()) for p in tmp_path.iterdir() if p.is_dir()}


def _first_run(tmp_path, cls):
    with cls(SimConfig(width=96, height=72, seed=1), realtime=False) as cam:
        Exposure(cam, ExposureRequest(n_frames=3, name="k", keep_raw=True, blur_fill="off"), tmp_path).run()
    return {p.name: p.read_bytes() for p in (tmp_path / "k.burst").iterdir()}


@pytest.mark.parametrize("cls, start", [(SyntheticCamera, "refused"), (_Originals, "refused"),
                                        (SyntheticCamera, "lost"), (_Originals, "lost"),
                                        # the first frame comes, its hand-over fails (a camera writing its own
                                        # file has kept that frame by then: that run's NAME.burst is the one)
                                        (SyntheticCamera, "fault")])
def test_a_start_that_keeps_no_frame_never_touches_the_earlier_burst(tmp_path, cls, start):
    first = _first_run(tmp_path, cls)
    before = _state(tmp_path)
    seen, events = [], []

    class Cam(cls):
        def frames(self, **kw):
            # what is on disk when the camera is asked for frames (a camera writing its own files has an
            # empty k.burst.new/ to write them into by then)
            seen.append({k: v for k, v in _state(tmp_path).items() if not (k == "k.burst.new" and not v)})
            if start == "refused":
                raise UnsupportedSetting("iso=12 not offered; choose one of [100, 200]")
            if start == "lost":
                raise CameraDisconnected("the camera is gone (USB unplugged?)")
            return super().frames(**kw)

    faults.configure("driver_frames:raise@0" if start == "fault" else "")
    try:
        with Cam(SimConfig(width=96, height=72, seed=2), realtime=False) as cam:
            with pytest.raises(ExposureFailed):
                Exposure(cam, ExposureRequest(n_frames=3, name="k", keep_raw=True, overwrite=True, blur_fill="off"),
                         tmp_path, emit=lambda k, d: events.append((k, d))).run()
    finally:
        faults.configure("")
    assert seen == [before] and _state(tmp_path) == before, (seen, before)
    assert {p.name: p.read_bytes() for p in (tmp_path / "k.burst").iterdir()} == first
    assert not [d for k, d in events if d.get("code") == "raw_burst_moved"], events


@pytest.mark.parametrize("cls", [SyntheticCamera, _Originals])
def test_an_overwrite_that_keeps_frames_moves_the_earlier_burst_aside_and_says_where(tmp_path, cls):
    first = _first_run(tmp_path, cls)
    events = []
    with cls(SimConfig(width=96, height=72, seed=2), realtime=False) as cam:
        out = Exposure(cam, ExposureRequest(n_frames=2, name="k", keep_raw=True, overwrite=True, blur_fill="off"),
                       tmp_path, emit=lambda k, d: events.append((k, d))).run()
    aside = [p for p in tmp_path.iterdir() if p.is_dir() and p.name != "k.burst"]
    assert len(aside) == 1 and aside[0].name.startswith("k.burst.replaced-")
    assert {p.name: p.read_bytes() for p in aside[0].iterdir()} == first  # nothing lost
    kept = json.loads((tmp_path / "k.burst" / "burst.json").read_text())["files"]
    assert len(kept) == 2 and sorted(p.name for p in (tmp_path / "k.burst").iterdir()) == sorted(kept + ["burst.json"])
    said = [d for k, d in events if k == "error" and d.get("code") == "raw_burst_moved"]
    assert len(said) == 1 and str(aside[0]) in said[0]["message"], said
    assert out.summary["raw_burst_replaced"] == str(aside[0])
    assert json.loads((tmp_path / "k.json").read_text())["raw_burst"] == str(tmp_path / "k.burst")


def test_a_full_disk_at_the_first_frame_leaves_the_earlier_burst_as_it_was(small_disk):
    first = _first_run(small_disk, SyntheticCamera)
    before = _state(small_disk)
    free = __import__("shutil").disk_usage(small_disk).free
    (small_disk / "filler").write_bytes(b"\0" * max(0, free - 4096))
    events = []
    with SyntheticCamera(SimConfig(width=96, height=72, seed=2), realtime=False) as cam:
        with pytest.raises(ExposureFailed):
            Exposure(cam, ExposureRequest(n_frames=3, name="k", keep_raw=True, overwrite=True, blur_fill="off"),
                     small_disk, emit=lambda k, d: events.append((k, d))).run()
    assert _state(small_disk) == before
    assert {p.name: p.read_bytes() for p in (small_disk / "k.burst").iterdir()} == first
    assert [d for k, d in events if d.get("code") == "raw_not_kept"]
    assert not [d for k, d in events if d.get("code") == "raw_burst_moved"], events


def test_a_cameras_own_file_written_before_a_failed_hand_over_is_this_runs_kept_burst(tmp_path):
    """A camera writing its own files (gphoto: the original is gone from the camera by then) has
    kept that frame even when its hand-over fails: NAME.burst is then this run's, the earlier moved aside."""
    first = _first_run(tmp_path, _Originals)
    faults.configure("driver_frames:raise@0")
    try:
        with _Originals(SimConfig(width=96, height=72, seed=2), realtime=False) as cam:
            with pytest.raises(ExposureFailed):
                Exposure(cam, ExposureRequest(n_frames=3, name="k", keep_raw=True, overwrite=True, blur_fill="off"),
                         tmp_path).run()
    finally:
        faults.configure("")
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("k.burst.replaced-")]
    assert len(aside) == 1 and {p.name: p.read_bytes() for p in aside[0].iterdir()} == first
    assert [p.name for p in (tmp_path / "k.burst").iterdir()] == ["00000_IMG.tiff"]
    assert not (tmp_path / "k.burst.new").exists()
