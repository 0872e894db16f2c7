"""The command line as users meet it: progress without a terminal, -q, --json, config in
photographers' notation on the simulated camera, exit codes, and what the client commands import."""
import io
import json
import re
import subprocess
import sys

import pytest

from sssi_capture import progress as progress_mod
from sssi_capture.cli import main as cli_main
from sssi_capture.progress import Progress

from daemon_util import running_daemon


def endpoints(ready):
    return ["--connect", ready["command"], "--events", ready["events"]]


# --------------------------------------------------------------------------- progress
def test_without_a_terminal_a_long_burst_gives_a_line_per_10_percent_not_per_frame():
    out = io.StringIO()
    with Progress(3000, stream=out, tty=False) as p:
        for k in range(1, 3001):
            p.update(k, extra=f"{k} accepted")
        p.stage(progress_mod.BLUR_FILL)
        p.stage(progress_mod.WRITING)
    lines = out.getvalue().splitlines()
    frames = [ln for ln in lines if ln.startswith("sssi: capturing and stacking:")]
    assert len(frames) == 10, lines
    assert frames[0].startswith("sssi: capturing and stacking: 300/3000 frames (10 %)")
    assert frames[-1].startswith("sssi: capturing and stacking: 3000/3000 frames (100 %), 3000 accepted")
    assert [ln.split(" (")[0] for ln in lines[-2:]] == ["sssi: blur fill", "sssi: writing"]


def test_without_a_terminal_and_without_a_total_a_line_every_5_s(monkeypatch):
    now = [0.0]
    monkeypatch.setattr(progress_mod.time, "monotonic", lambda: now[0])
    out = io.StringIO()
    p = Progress(None, stream=out, tty=False)
    for k in range(1, 241):  # 240 frames over 30 s
        now[0] += 0.125
        p.update(k)
    assert len(out.getvalue().splitlines()) == 6  # at 5, 10, ... 30 s


def test_quiet_shows_nothing_and_a_terminal_gets_a_bar():
    out = io.StringIO()
    with Progress(100, stream=out, tty=False, quiet=True) as p:
        for k in range(1, 101):
            p.update(k)
        p.stage(progress_mod.WRITING)
        p.note("a rejected frame")
    assert out.getvalue() == ""
    out = io.StringIO()
    with Progress(100, stream=out, tty=True) as p:  # tqdm's bar, redrawn in place
        for k in range(1, 101):
            p.update(k)
        p.stage(progress_mod.BLUR_FILL)
    text = out.getvalue()
    assert "\r" in text and "100/100" in text and "blur fill" in text


@pytest.mark.parametrize("quiet", [False, True])
def test_frames_dropped_by_a_camera_faster_than_the_stacker_are_one_line_and_a_count(quiet):
    # A line per dropped frame (hundreds of them, with -q too) buried everything else; the first
    # is said as it happens, the rest counted at the end, the sidecar naming them all.
    out = io.StringIO()
    with Progress(200, stream=out, tty=False, quiet=quiet) as p:
        for seq in range(40, 151):
            p.on_event("error", {"code": "frame_dropped", "seq": seq, "message": "the stacker fell behind"})
        p.on_event("error", {"code": "raw_not_kept", "message": "keeping raw frames stopped: disk full"})
    lines = out.getvalue().splitlines()
    drops = [ln for ln in lines if "dropped" in ln]
    assert len(drops) == 2, lines
    assert drops[0].startswith("sssi: frame 40 dropped: the stacker fell behind")
    assert drops[1].startswith("sssi: 111 frames dropped in all") and "ring_seqs" in drops[1]
    assert any("disk full" in ln for ln in lines)  # other reports still said as they come


def test_stack_progress_without_a_terminal_and_quiet(tmp_path, capsys):
    from sssi_capture.sim.burst import write_burst
    from sssi_capture.sim.scene import SimConfig

    src = tmp_path / "burst"
    write_burst(SimConfig(width=160, height=120, n_frames=40, seed=3), src, truths=False)
    assert cli_main(["stack", str(src), "-o", str(tmp_path / "r.tiff")]) == 0
    err = capsys.readouterr().err.splitlines()
    frames = [ln for ln in err if ln.startswith("sssi: capturing and stacking:")]
    assert len(frames) == 10 and frames[-1].startswith("sssi: capturing and stacking: 40/40 frames")
    assert any(ln.startswith("sssi: blur fill (") for ln in err) and any(ln.startswith("sssi: writing (") for ln in err)
    assert cli_main(["stack", str(src), "-o", str(tmp_path / "q.tiff"), "-q"]) == 0
    assert not [ln for ln in capsys.readouterr().err.splitlines() if "capturing" in ln or "writing" in ln]


# --------------------------------------------------------------------------- start-up
def test_client_commands_import_neither_numpy_nor_opencv_nor_pydantic(tmp_path):
    code = ("import sys\nfrom sssi_capture.cli import main\n"
            f"rc = main(['status', '--connect', 'ipc://{tmp_path}/none', '--timeout-s', '0.05'])\n"
            "print(rc, sorted(m for m in ('numpy', 'cv2', 'pydantic', 'tqdm') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.split(maxsplit=1) == ["1", "[]\n"], out  # exit 1: no daemon answered
    assert "no reply to 'status'" in out.stderr


# --------------------------------------------------------------------------- against the daemon
@pytest.mark.slow
def test_config_on_the_simulated_camera_in_photographers_notation(tmp_path, capsys):
    with running_daemon(tmp_path) as (proc, ready, c):
        ep = endpoints(ready)
        assert cli_main(["config", "set", "exposure_s=1/100", "iso=800", *ep]) == 0
        got = c.call("get_config")["settings"]
        assert got["exposure_s"]["value"] == pytest.approx(0.01) and got["iso"]["value"] == 800
        # Everyday names for ours (the simulated camera has no names of its own).
        assert cli_main(["config", "set", "shutterspeed=1/200", "ISO=1600", "gain=3", *ep]) == 0
        got = c.call("get_config")["settings"]
        assert got["exposure_s"]["value"] == pytest.approx(0.005) and got["iso"]["value"] == 1600
        assert got["gain_db"]["value"] == 3.0
        capsys.readouterr()
        # A value the camera does not offer: bad usage, and the valid choices named.
        assert cli_main(["config", "set", "iso=500", *ep]) == 2
        assert "iso=500 not offered; choose one of [100, 200, 400, 800, 1600, 3200, 6400]" in capsys.readouterr().err
        assert cli_main(["config", "set", "exposure_s=fast", *ep]) == 2
        assert "write seconds as 1/100" in capsys.readouterr().err
        assert cli_main(["config", "set", "shutter_angle=180", *ep]) == 2
        err = capsys.readouterr().err
        assert "no setting 'shutter_angle'" in err and "exposure_s, gain_db" in err
        assert cli_main(["config", "set", "shutterspeed=1/100", "exposure_s=1/50", *ep]) == 2
        assert "exposure_s is given twice" in capsys.readouterr().err
        assert c.call("get_config")["settings"]["iso"]["value"] == 1600  # nothing changed
        assert c.call("get_config")["settings"]["exposure_s"]["value"] == pytest.approx(0.005)
        # config list: every setting with value, type and choices; --json the same, machine-readable.
        assert cli_main(["config", "list", *ep]) == 0
        text = capsys.readouterr().out
        assert "iso           1600   choice  100, 200, 400, 800, 1600, 3200, 6400" in text
        assert 'exposure_s    1/200  float   1/100000 .. 10"' in text  # seconds as a camera's screen says them
        assert cli_main(["config", "list", "--json", *ep]) == 0
        js = json.loads(capsys.readouterr().out)
        assert js["settings"]["pixel_format"]["choices"] == ["mono8", "mono12", "mono16", "rgb8", "rgb16"]
        assert js["native"] == {}
        # cameras, from the daemon
        assert cli_main(["cameras", "--json", *ep]) == 0
        cams = json.loads(capsys.readouterr().out)["cameras"]
        assert cams[0] == {"id": "fake", "driver": "fake", "model": "sssi simulated camera", "available": True}


@pytest.mark.slow
def test_expose_json_status_json_exit_codes_and_a_long_burst_without_a_terminal(tmp_path):
    cfg = {"fake": {"sim": {"width": 160, "height": 120, "exposure_s": 0.005, "interval_s": 0.01},
                    "realtime": True}}
    with running_daemon(tmp_path, cfg) as (proc, ready, c):
        run = [sys.executable, "-m", "sssi_capture.cli"]
        out = subprocess.run(run + ["expose", "--frames", "200", "--name", "long", *endpoints(ready)],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        lines = out.stderr.splitlines()
        # A line per 10 % (and per 5 s), not 200. The progress line of the last frames may carry the next
        # stage's name: a real-time simulated camera that falls behind on a loaded machine drops a frame
        # (counted), and the 100 % line then comes with the fill (seen once in CI: 199 of 200 frames).
        frames = [ln for ln in lines if re.match(r"sssi: (capturing and stacking|blur fill): \d+/200 frames", ln)]
        assert 10 <= len(frames) <= 12, out.stderr
        assert sum(ln.startswith("sssi: capturing and stacking:") for ln in lines) >= 9, out.stderr
        assert any(ln.startswith("sssi: blur fill") for ln in lines)
        assert any(ln.startswith("sssi: writing") for ln in lines)
        assert out.stdout.strip().endswith("long.tiff")
        out = subprocess.run(run + ["expose", "--frames", "5", "--name", "js", "--json", "-q", *endpoints(ready)],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0
        res = json.loads(out.stdout)
        assert res["name"] == "js" and res["summary"]["frames_accepted"] == 5 and res["stop_reason"] == "complete"
        assert "capturing" not in out.stderr
        st = subprocess.run(run + ["status", "--json", *endpoints(ready)], capture_output=True, text=True, timeout=60)
        assert json.loads(st.stdout)["last_result"] == "js"
        st = subprocess.run(run + ["status", *endpoints(ready)], capture_output=True, text=True, timeout=60)
        assert st.stdout.startswith("idle; camera fake (open)") and "last result: js" in st.stdout
        # exit codes: 2 bad usage (a name the daemon refuses), 1 failed (an exposure that ends partial)
        out = subprocess.run(run + ["expose", "--frames", "2", "--name", "../up", *endpoints(ready)],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 2, out.stderr
        out = subprocess.run(run + ["expose", "--frames", "2", "--name", "js", *endpoints(ready)],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and "exists" in out.stderr  # no --overwrite


def test_expose_and_stack_take_exposure_times_in_photographers_notation(tmp_path, capsys):
    """`sssi expose --exposure-s 1/100` (as `config set exposure_s=1/100` takes it) was refused with
    "'1/100' is not a number", which does not say how to write it; so was `sssi stack --exposure-s 1/100`."""
    from sssi_capture.sim.burst import write_burst
    from sssi_capture.sim.scene import SimConfig

    with running_daemon(tmp_path) as (proc, ready, c):
        assert cli_main(["expose", "--frames", "2", "--exposure-s", "1/100", "--interval-s", "20ms", "--name", "n",
                         "-q", *endpoints(ready)]) == 0
        req = json.loads((tmp_path / "out" / "n.json").read_text())["request"]
        assert req["exposure_s"] == pytest.approx(0.01) and req["interval_s"] == pytest.approx(0.02)
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        cli_main(["expose", "--exposure-s", "1/0"])
    assert e.value.code == 2 and "denominator" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli_main(["expose", "--exposure-s", "abc"])
    assert e.value.code == 2 and "write seconds as 1/100, 0.01, 10ms or 2\"" in capsys.readouterr().err
    d = tmp_path / "burst"
    write_burst(SimConfig(width=96, height=64, n_frames=3, seed=3), d)
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "s.tiff"), "--exposure-s", "1/200", "--no-blur", "-q"]) == 0
    assert json.loads((tmp_path / "s.json").read_text())["frames"][0]["exposure_s"] == pytest.approx(0.005)


def test_verbose_raises_the_log_level(tmp_path):
    base = [sys.executable, "-m", "sssi_capture.cli"]
    where = ["--connect", f"ipc://{tmp_path}/none", "--timeout-s", "0.05"]
    quiet = subprocess.run(base + ["status", *where], capture_output=True, text=True, timeout=60)
    info = subprocess.run(base + ["status", "-v", *where], capture_output=True, text=True, timeout=60)
    debug = subprocess.run(base + ["-vv", "status", *where], capture_output=True, text=True, timeout=60)
    assert "daemon at" not in quiet.stderr
    assert f"INFO sssi.client: daemon at ipc://{tmp_path}/none" in info.stderr and "-> status" not in info.stderr
    assert "DEBUG sssi.client: -> status {}" in debug.stderr


def test_expose_without_a_daemon_fails_with_1(tmp_path):
    out = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "expose", "--frames", "2", "--timeout-s", "0.2",
                          "--connect", f"ipc://{tmp_path}/none", "--events", f"ipc://{tmp_path}/none-ev"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "is `sssi serve` running?" in out.stderr


@pytest.mark.slow
def test_ctrl_c_during_expose_aborts_it_names_the_partial_result_and_exits_130(tmp_path):
    import signal
    import time

    with running_daemon(tmp_path) as (proc, ready, c):
        p = subprocess.Popen([sys.executable, "-m", "sssi_capture.cli", "expose", "--frames", "400", "--name", "cc",
                              *endpoints(ready)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (c.call("status").get("exposure") or {}).get("frames", 0) < 5:
            time.sleep(0.05)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
        assert p.returncode == 130, err
        assert "interrupted: aborting the exposure" in err
        assert out.strip().splitlines()[-1].endswith("cc.tiff")
        res, _ = c.result("cc")
        assert res["partial"] and res["stop_reason"] == "aborted" and 0 < res["summary"]["frames_accepted"] < 400
        assert c.call("status")["state"] == "idle"


def test_sssi_demo_takes_one_exposure_and_prints_its_path(tmp_path):
    """README's first command: a real daemon on the simulated camera, one exposure through the
    client, the TIFF's path as the last line, exit 0, and the daemon gone."""
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "demo", "--out", str(out), "--seconds", "0.3"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    tiff = r.stdout.strip().splitlines()[-1]
    assert tiff.endswith(".tiff") and (out / tiff.rsplit("/", 1)[-1]).exists()
    side = json.loads((out / tiff.rsplit("/", 1)[-1]).with_suffix(".json").read_text())
    assert side["frames_accepted"] >= 1 and side["partial"] is False


def test_serve_with_two_cameras_named_refuses_instead_of_serving_the_last(capsys):
    # `sssi serve --camera aravis:Fake_1 --camera fake` started on the simulated camera without a word
    # (argparse keeps the last), so a lab user's exposures were synthetic. (Before the fix this test
    # starts that daemon, in process: its runtime folder is the user's, so run it with the fix.)
    with pytest.raises(SystemExit) as e:
        cli_main(["serve", "--camera", "aravis:Fake_1", "--camera", "fake"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--camera given twice (aravis:Fake_1 and fake)" in err and "one daemon serves one camera" in err, err
    assert "--bind" in err and "--events" in err, err  # how to serve the second one


def test_config_get_names_prints_those_settings_and_refuses_an_unknown_one(capsys):
    """`sssi config get exposure_s` said "takes no KEY=VALUE (that is `sssi config set`)", though no
    KEY=VALUE was given: `get NAME ...` prints each as `config set` does, by our names, everyday
    names or the camera's own; a name it does not have is bad usage naming what it has."""
    from types import SimpleNamespace

    from sssi_capture.service import client as cl

    class Fake:
        def call(self, cmd, **args):
            assert cmd == "get_config"
            return {"camera": "fake", "settings": {"exposure_s": {"name": "exposure_s", "value": 0.01},
                                                   "iso": {"name": "iso", "value": 800}},
                    "native": {"ExposureTimeAbs": {"name": "ExposureTimeAbs", "value": 10000.0}}}

    a = SimpleNamespace(action="get", pairs=["exposure_s", "ISO", "shutterspeed", "ExposureTime"], json=False)
    assert cl._config(Fake(), a) == 0
    assert capsys.readouterr().out.splitlines() == ["exposure_s = 1/100", "iso = 800", "exposure_s = 1/100",
                                                    "ExposureTimeAbs = 10000"]
    a = SimpleNamespace(action="get", pairs=["shutter_angle"], json=False)
    assert cl._config(Fake(), a) == 2
    err = capsys.readouterr().err
    assert "no setting 'shutter_angle'" in err and "exposure_s, iso" in err and "sssi config list" in err
    a = SimpleNamespace(action="get", pairs=["iso=800"], json=False)
    assert cl._config(Fake(), a) == 2 and "that is `sssi config set`" in capsys.readouterr().err
    a = SimpleNamespace(action="get", pairs=["iso"], json=True)  # --json: those settings as they came
    assert cl._config(Fake(), a) == 0
    assert json.loads(capsys.readouterr().out) == {"iso": {"name": "iso", "value": 800}}


def test_a_complete_result_says_the_frames_the_camera_lost_beside_the_count():
    """A live session (or a timed burst) ends complete with what came: "114 of 114 frames stacked"
    hid 36 frames the camera never delivered (host_behind), said only in the sidecar."""
    from sssi_capture.service.client import _stacked_line

    summary = {"frames_accepted": 114, "frames_seen": 114,
               "dropped": {"ring": 0, "camera": 36, "camera_reasons": {"host_behind": 36}}}
    line = _stacked_line({"summary": summary, "partial": False, "stop_reason": "complete"})
    assert line == "sssi: 114 of 114 frames stacked (36 lost by the camera or its link (host_behind: 36))", line
    quiet = _stacked_line({"summary": {**summary, "dropped": {}}, "partial": False, "stop_reason": "complete"})
    assert quiet == "sssi: 114 of 114 frames stacked"
    part = _stacked_line({"summary": summary, "partial": True, "stop_reason": "aborted"})
    assert part == "sssi: 114 of 114 frames stacked (partial: aborted)"
