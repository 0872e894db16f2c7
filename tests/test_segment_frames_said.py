"""After a star-field slew the command said "5 of 13 frames stacked": the last stack's only, so a user read
8 frames rejected where 6 were stacked in NAME_part1. The segments' frames are said beside it."""
from __future__ import annotations

from pathlib import Path


def test_sssi_stack_says_the_frames_stacked_in_the_segments_a_slew_ended(tmp_path, capsys):
    from sssi_capture.cli import main as cli_main

    burst = tmp_path / "burst"
    assert cli_main(["simulate", str(burst), "--stars", "bright", "--slew-frame", "6", "--frames", "13",
                     "--width", "480", "--height", "360", "--bit-depth", "16", "--exposure-s", "2",
                     "--interval-s", "10", "--star-drift", "0.5", "0.2", "--no-truth", "-q"]) == 0
    capsys.readouterr()
    assert cli_main(["stack", str(burst), "-o", str(tmp_path / "night.tiff"), "--blur-fill", "off"]) == 0
    err = capsys.readouterr().err
    assert (tmp_path / "night_part1.tiff").is_file()
    said = [ln for ln in err.splitlines() if "frames stacked" in ln]
    assert said and said[0].startswith("sssi: 5 of 13 frames stacked (6 more in night_part1)"), err


def test_sssi_expose_says_the_frames_stacked_in_the_segments_a_slew_ended(tmp_path, capsys):
    from daemon_util import running_daemon

    from sssi_capture.cli import main as cli_main

    sim = dict(width=480, height=360, stars="bright", bit_depth=16, exposure_s=2.0, interval_s=10.0,
               star_drift_px_s=[0.5, 0.2], star_slew_frame=6)
    cfg = {"fake": {"sim": sim, "realtime": False}, "stack": {"slew_frames": 3}}
    with running_daemon(tmp_path / "d", cfg) as (proc, ready, c):
        ep = ["--connect", ready["command"], "--events", ready["events"]]
        assert cli_main(["expose", "--frames", "13", "--name", "night", "--blur-fill", "off", "-q", *ep]) == 0
        err = capsys.readouterr().err
        got = c.call("result", name="night")
    assert Path(tmp_path / "d" / "out" / "night_part1.tiff").is_file()
    assert "sssi: 5 of 13 frames stacked (6 more in night_part1)" in err, err
    assert got["summary"]["frames_in_segments"] == {"night_part1": 6}, got["summary"]
