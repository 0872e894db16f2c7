"""A put-back that failed is said where the user looks: the exposure's summary and sidecar, `sssi expose`'s
output and `status`, with the command that sets the camera's own settings again (it was only in the
daemon's log)."""
import json

import pytest

from sssi_capture.drivers.base import SettingInfo
from test_daemon_shutdown import BlockedRead, _serve


class RefusesPutBack(BlockedRead):
    """Takes the burst's exposure, then refuses every exposure (its mode dial turned mid-burst)."""

    def __init__(self):
        super().__init__(block_at=-1)
        self.refusing = False

    def configure(self, **values):
        from sssi_capture.drivers.base import CameraError

        if self.refusing:
            raise CameraError("exposure is not writable in this mode")
        super().configure(**values)
        self.refusing = True


def test_a_failed_put_back_is_in_the_summary_and_sidecar(tmp_path):
    from sssi_capture.capture import ExposureRequest, run_exposure

    drv = RefusesPutBack()
    with drv:
        out = run_exposure(drv, ExposureRequest(n_frames=4, exposure_s=0.002, name="left", blur_fill="off"), tmp_path)
        assert out.summary["settings_not_put_back"] == {"exposure_s": 0.01}
        side = json.loads(open(out.paths["sidecar"]).read())
        assert side["settings_not_put_back"] == {"exposure_s": 0.01}
        drv.refusing = False
        drv.configure(exposure_s=0.01)  # the user sets it again: no longer said
        out = run_exposure(drv, ExposureRequest(n_frames=4, name="fine", blur_fill="off"), tmp_path)
        assert "settings_not_put_back" not in out.summary


def test_a_put_back_missed_is_said_by_expose_and_status_with_the_command_to_fix_it(tmp_path, capsys):
    from sssi_capture.cli import main as cli_main

    drv = RefusesPutBack()
    said = {}

    def until(c):
        conn = ["--connect", c.endpoint, "--events", c.events_endpoint]
        said["expose"] = cli_main(["expose", "--frames", "4", "--exposure-s", "0.002", "--name", "left",
                                   "--blur-fill", "off", "-q", *conn])
        said["expose_out"] = capsys.readouterr()
        cli_main(["status", "--json", *conn])
        said["status_json"] = json.loads(capsys.readouterr().out)
        cli_main(["status", *conn])
        said["status"] = capsys.readouterr().out

    _serve(tmp_path, drv, 10.0, until)
    assert said["expose"] == 0, said["expose_out"]
    err = said["expose_out"].err
    assert "exposure_s" in err and "sssi config set exposure_s=0.01" in err, err
    assert said["status_json"]["settings_not_put_back"] == {"exposure_s": 0.01}
    assert "sssi config set exposure_s=0.01" in said["status"], said["status"]


class SlowCamera(BlockedRead):
    """A frame every 20 ms at best, whatever interval it is set to."""

    def __init__(self):
        super().__init__(block_at=-1)
        self.interval_s = 0.02

    def settings(self):
        return {**super().settings(), "interval_s": SettingInfo("interval_s", "float", self.interval_s, 1e-3, 10.0)}

    def configure(self, **values):
        self.interval_s = values.pop("interval_s", self.interval_s)
        self._note_set(["interval_s"])
        super().configure(**values)


def test_expose_says_the_camera_did_not_keep_the_interval(tmp_path, capsys):
    from sssi_capture.cli import main as cli_main

    said = {}

    def until(c):
        conn = ["--connect", c.endpoint, "--events", c.events_endpoint]
        said["rc"] = cli_main(["expose", "--frames", "5", "--exposure-s", "0.001", "--interval-s", "0.002",
                               "--name", "fast", "--blur-fill", "off", "-q", *conn])
        said["out"] = capsys.readouterr()

    _serve(tmp_path, SlowCamera(), 10.0, until)
    assert said["rc"] == 0, said["out"]
    assert "not every 0.002 s as asked" in said["out"].err, said["out"].err
