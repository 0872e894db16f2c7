"""``keep_raw`` with ``overwrite``: the earlier NAME.burst/ is moved aside for this run's frames;
a run that keeps none of its own (the camera failed at once, the disk full from the start) puts it
back, so the earlier result's kept frames are where its sidecar says."""
from __future__ import annotations

import pytest

from sssi_capture import faults
from sssi_capture.capture import Exposure, ExposureFailed, ExposureRequest
from sssi_capture.sim.camera import SyntheticCamera
from sssi_capture.sim.scene import SimConfig


def test_an_overwrite_that_keeps_no_frame_of_its_own_puts_the_earlier_burst_back(tmp_path):
    with SyntheticCamera(SimConfig(width=96, height=72, seed=1), realtime=False) as cam:
        Exposure(cam, ExposureRequest(n_frames=3, name="k", keep_raw=True, blur_fill="off"), tmp_path).run()
    first = {p.name: p.read_bytes() for p in (tmp_path / "k.burst").iterdir()}
    events = []
    faults.configure("driver_frames:raise@0")  # the camera fails before its first frame
    try:
        with SyntheticCamera(SimConfig(width=96, height=72, seed=2), realtime=False) as cam:
            with pytest.raises(ExposureFailed):
                Exposure(cam, ExposureRequest(n_frames=3, name="k", keep_raw=True, overwrite=True, blur_fill="off"),
                         tmp_path, emit=lambda k, d: events.append((k, d))).run()
    finally:
        faults.configure("")
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == ["k.burst"]
    assert {p.name: p.read_bytes() for p in (tmp_path / "k.burst").iterdir()} == first
    said = [d["message"] for k, d in events if k == "error" and d.get("code") == "raw_burst_moved"]
    assert len(said) == 2 and "back in" in said[1] and str(tmp_path / "k.burst") in said[1], said
