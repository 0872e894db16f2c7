"""The simulator (sssi_capture/sim/): a burst written to disk with its truths, and its settings."""
import json

import pytest
from pydantic import ValidationError

from sssi_capture.sim.burst import write_burst
from sssi_capture.sim.scene import SimConfig


def test_write_burst_writes_the_frames_their_timing_and_the_truths(tmp_path):
    cfg = SimConfig(width=160, height=120, n_frames=8, sprite=True, color=True, seed=21)
    write_burst(cfg, tmp_path)
    meta = json.loads((tmp_path / "burst.json").read_text())
    assert len(meta["files"]) == 8 and (tmp_path / "truth_tripod.tiff").exists()
    assert all((tmp_path / f).stat().st_size > 0 for f in meta["files"])
    assert meta["t_start_s"] == pytest.approx([k * cfg.interval_s for k in range(8)])
    with pytest.raises(FileExistsError):  # never mixes two bursts in one folder
        write_burst(cfg, tmp_path)


def test_an_exposure_longer_than_the_frame_period_is_refused():
    with pytest.raises(ValidationError, match="exposure_s must not exceed interval_s"):
        SimConfig(exposure_s=0.5, interval_s=0.1)
