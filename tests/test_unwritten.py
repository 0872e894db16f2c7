"""A finished result whose write failed (``ExposureFailed.unwritten``) is written again as its
exposure would have written it: beside that exposure's own kept frames, over the earlier result
it was asked to replace."""
from __future__ import annotations

import errno
import json

import pytest

from sssi_capture import capture
from sssi_capture.capture import Exposure, ExposureFailed, ExposureRequest
from sssi_capture.output import OutputError
from sssi_capture.sim.camera import SyntheticCamera
from sssi_capture.sim.scene import SimConfig


def _full_disk_once(monkeypatch):
    """The exposure's own result write meets a full disk; later writes (the save) go through."""
    real, calls = capture.write_result, []

    def write_result(base, *a, **k):
        calls.append(base)
        if len(calls) == 1:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(base, *a, **k)

    monkeypatch.setattr(capture, "write_result", write_result)


def _refused(tmp_path, req: ExposureRequest) -> ExposureFailed:
    with SyntheticCamera(SimConfig(width=96, height=72, seed=3), realtime=False) as cam:
        with pytest.raises(ExposureFailed) as e:
            Exposure(cam, req, tmp_path).run()
    assert e.value.reason == "disk_full" and e.value.unwritten is not None
    return e.value


def test_a_result_whose_write_failed_is_saved_beside_its_own_kept_frames(tmp_path, monkeypatch):
    """``keep_raw``: NAME.burst/ holds this exposure's frames, which the exposure's own write
    allowed (``safe_output_base(source=...)``); the save took them for a stranger's and refused
    ("its write did not finish: make it with `sssi stack`"), so `sssi save` and the write at
    shutdown could never write a kept-raw result."""
    _full_disk_once(monkeypatch)
    failed = _refused(tmp_path, ExposureRequest(n_frames=3, name="k", keep_raw=True, blur_fill="off"))
    assert (tmp_path / "k.burst" / "burst.json").exists()
    paths = failed.unwritten.write(tmp_path)
    assert paths["tiff"] == str(tmp_path / "k.tiff")
    assert json.loads((tmp_path / "k.json").read_text())["frames_accepted"] == 3


def test_a_result_asked_to_overwrite_overwrites_when_saved_and_another_name_does_not(tmp_path, monkeypatch):
    """``overwrite``: the request replaced an earlier result of its name; the save refused it as
    taken, with a fix (`--overwrite`) that `sssi save` does not have. Under another name (``--as``)
    an existing result is still kept."""
    with SyntheticCamera(SimConfig(width=96, height=72, seed=1), realtime=False) as cam:
        Exposure(cam, ExposureRequest(n_frames=2, name="n", blur_fill="off"), tmp_path).run()
        Exposure(cam, ExposureRequest(n_frames=2, name="other", blur_fill="off"), tmp_path).run()
    other = (tmp_path / "other.tiff").read_bytes()
    _full_disk_once(monkeypatch)
    failed = _refused(tmp_path, ExposureRequest(n_frames=3, name="n", overwrite=True, blur_fill="off"))
    assert json.loads((tmp_path / "n.json").read_text())["frames_accepted"] == 2  # the earlier one, as it was
    with pytest.raises(OutputError, match="exists"):
        failed.unwritten.write(tmp_path, "other")
    assert (tmp_path / "other.tiff").read_bytes() == other and failed.unwritten.name == "n"
    failed.unwritten.write(tmp_path)
    assert json.loads((tmp_path / "n.json").read_text())["frames_accepted"] == 3
