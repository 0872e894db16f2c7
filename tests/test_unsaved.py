"""The daemon's ``save`` (service/unsaved.py) on a name that is taken or not allowed: refused with a
fix that `sssi save` has, the result still kept; nothing written outside the output folder."""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from sssi_capture.service.protocol import ProtocolError, SaveArgs
from sssi_capture.service.unsaved import save_unwritten
from sssi_capture.unwritten import UnwrittenResult


def _daemon(out_dir, name="n"):
    img = np.full((12, 16), 0.25, np.float32)
    kept = UnwrittenResult(name, img, {"frames_accepted": 3, "partial": False}, {"bits": 32, "fmt": "tiff"})
    return SimpleNamespace(unsaved={name: kept}, s=SimpleNamespace(output_dir=out_dir), results={}, last_result=None)


def test_save_over_a_result_of_its_name_made_since_is_refused_with_a_fix_save_has_and_overwrite_does_it(tmp_path):
    """A result of the same name written since the failure (a `sssi stack -o`): kept, and the
    refusal's fix was "--overwrite, or overwrite=true", which `save` did not take."""
    (tmp_path / "n.tiff").write_bytes(b"earlier")
    (tmp_path / "n.json").write_text("{}")
    d = _daemon(tmp_path)
    with pytest.raises(ProtocolError) as e:
        save_unwritten(d, "m1", SaveArgs(name="n"))
    assert e.value.code == "bad_name" and "sssi save n --overwrite" in e.value.message, e.value.message
    assert (tmp_path / "n.tiff").read_bytes() == b"earlier" and list(d.unsaved) == ["n"]
    res = save_unwritten(d, "m2", SaveArgs(name="n", overwrite=True))
    assert res["paths"]["tiff"] == str(tmp_path / "n.tiff") and d.unsaved == {}
    assert json.loads((tmp_path / "n.json").read_text())["frames_accepted"] == 3


@pytest.mark.parametrize("other", ["../n", "sub/n", "/tmp/n"])
def test_save_as_a_path_is_refused_and_keeps_the_result(tmp_path, other):
    out = tmp_path / "out"
    out.mkdir()
    d = _daemon(out)
    with pytest.raises(ProtocolError) as e:
        save_unwritten(d, "m1", SaveArgs(name="n", as_name=other))
    assert e.value.code == "bad_name" and "still kept" in e.value.message
    assert list(d.unsaved) == ["n"] and sorted(p.name for p in tmp_path.rglob("*")) == ["out"]


def test_result_of_a_name_held_unsaved_says_so_and_how_to_save_it(tmp_path):
    """`sssi result NAME` of the result the daemon holds unsaved answered "no result named NAME in
    OUT", as if there were none, while `status` listed it."""
    from sssi_capture.service.daemon import Daemon
    from sssi_capture.service.protocol import ResultArgs

    d = Daemon.__new__(Daemon)  # only what ``_result`` reads
    vars(d).update(vars(_daemon(tmp_path)), current_name=None, state="idle")
    with pytest.raises(ProtocolError) as e:
        d._result("m1", ResultArgs(name="n"))
    assert e.value.code == "no_result" and "sssi save n" in e.value.message, e.value.message
