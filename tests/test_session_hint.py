"""A session folder (Ekos, NINA: Light/, Dark/, Flat/) given to `sssi stack`: with no lights among
its subfolders the error says so and names the `sssi master` command for each, instead of
proposing a dark folder "e.g." as the burst (drivers/cardfolder.no_frames_hint)."""
from __future__ import annotations

import datetime

import numpy as np
import pytest

from sssi_capture.cli import main as cli_main

import camera_files as cf

T0 = datetime.datetime(2026, 12, 12, 21, 30, 5)


def _session(root, subs):
    rng = np.random.default_rng(1)
    for sub in subs:
        (root / sub).mkdir(parents=True)
        for k in range(3):
            cf.indi_fits(root / sub / f"{sub}_{k:03d}.fits", rng.integers(0, 65535, (40, 60), dtype=np.uint16),
                         T0 + datetime.timedelta(seconds=k * 2.5), 2.0)
    return root


@pytest.mark.parametrize("subs", [("Dark", "Flat"), ("Dark",), ("Bias", "Dark", "Flat")])
def test_a_session_folder_without_lights_says_so_and_names_the_master_commands(tmp_path, capsys, subs):
    s = _session(tmp_path / "session", subs)
    with pytest.raises(SystemExit) as e:
        cli_main(["stack", str(s), "-o", str(tmp_path / "r.fits")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "no light" in err and "e.g." not in err and "give that folder" not in err, err
    for sub in subs:
        assert f"sssi master {sub.lower()} {s / sub}" in err, err
    assert not (tmp_path / "r.fits").exists()
