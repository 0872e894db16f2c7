"""A photographer with a DSLR on USB, behind a real ``sssi serve --camera gphoto``: libgphoto2's virtual
PTP camera (its ``vusb`` iolib, VCAMERADIR) in the daemon process, spoken to over ZeroMQ."""
import os

import pytest

from conftest import require_or_skip
from sssi_capture.install import extra_install

try:
    import gphoto2  # noqa: F401
except ImportError:
    require_or_skip(f"python-gphoto2 is not installed: {extra_install('test')}")

from sssi_capture.service.client import DaemonError
from sssi_capture.sim.scene import Scene, SimConfig

import vcam
from daemon_util import running_daemon

pytestmark = pytest.mark.gphoto


def _virtual_dslr(tmp_path, monkeypatch):
    """libgphoto2's virtual camera serving one JPEG on every capture, for the daemons started after (they
    inherit VCAMERADIR, and their driver switches to vusb); its folder."""
    sc = Scene(SimConfig(width=320, height=240, color=True, n_frames=1, seed=5))
    d = tmp_path / "vcam"
    vcam.VirtualCamFeeder(d, [vcam.jpeg_bytes(sc.frame(0).pixels)])
    monkeypatch.setenv("VCAMERADIR", str(d))
    return d


def _long_burst_from_cli(monkeypatch, ready, c, name):
    """`sssi expose --frames 2000 --name NAME` against the daemon ``ready`` names, once it has 3 frames."""
    monkeypatch.setenv("SSSI_BIND", ready["command"])
    monkeypatch.setenv("SSSI_EVENTS", ready["events"])
    p = _cli("expose", "--frames", "2000", "--name", name, "--blur-fill", "off")
    _wait_frames(c, 3)
    return p


@pytest.fixture
def dslr(tmp_path, monkeypatch):
    """A daemon on the virtual camera, serving one JPEG on every capture."""
    _virtual_dslr(tmp_path, monkeypatch)
    with running_daemon(tmp_path, camera="gphoto") as (proc, ready, c):
        yield c


def _native(c, *names):
    got = c.call("get_config")["native"]
    return {n: got[n]["value"] for n in names}


@pytest.mark.parametrize("values, native", [
    ({}, {"f-number": "11", "shutterspeed": "1/3"}),            # two widgets, the second not offered
    ({"aperture": 11}, {"shutterspeed": "1/3"}),                # ours and a widget
    ({"aperture": 11, "exposure_s": 300.0}, {}),                # two of ours, the second not near any speed
    ({"aperture": 11}, {"capturetarget": "the moon"}),
])
def test_a_refused_config_set_changes_nothing(dslr, values, native):
    # `sssi config set f-number=11 shutterspeed=1/3`: refused, naming the choices, and f-number stays.
    c = dslr
    c.call("set_config", native={"f-number": "8", "shutterspeed": "1/100", "capturetarget": "Memory card"})
    before = _native(c, "f-number", "shutterspeed", "capturetarget")
    with pytest.raises(DaemonError) as e:
        c.call("set_config", values=values, native=native)
    assert e.value.code in ("unsupported", "bad_args")
    assert _native(c, "f-number", "shutterspeed", "capturetarget") == before


def test_expose_seconds_on_a_dslr_lasts_those_seconds(dslr, tmp_path):
    # `sssi expose --seconds 3` on a camera faster than 5 frames a second: the burst spans the 3 s asked,
    # not the 15 frames a 0.2 s guess at its frame period makes of them (it ended after ~0.8 s, "complete").
    import json

    res = dslr.expose(total_s=3.0, exposure_s=0.01, name="timed", blur_fill="off")
    assert res["stop_reason"] == "complete"
    starts = [f["t_start_s"] for f in json.loads((tmp_path / "out" / "timed.json").read_text())["frames"]]
    period = max(b - a for a, b in zip(starts, starts[1:]))
    assert starts[-1] + 2 * period >= 3.0, (len(starts), starts[-1], period)


def _cli(*args, **kw):
    import subprocess
    import sys

    return subprocess.Popen([sys.executable, "-m", "sssi_capture.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ}, **kw)


def _wait_frames(c, n):
    """Until the running exposure has ``n`` frames (a hang guard, not a timing)."""
    import time

    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        ex = c.call("status").get("exposure") or {}
        if ex.get("frames", 0) >= n:
            return
        time.sleep(0.05)
    raise AssertionError("the exposure took no frames")


@pytest.fixture
def unplugged(tmp_path, monkeypatch):
    """A daemon whose camera is unplugged mid-burst (`sssi expose --frames 2000 --name pulled`): the
    client, the vcam folder, and the expose command's exit code, stdout and stderr."""

    d = _virtual_dslr(tmp_path, monkeypatch)
    with running_daemon(tmp_path, camera="gphoto") as (proc, ready, c):
        p = _long_burst_from_cli(monkeypatch, ready, c, "pulled")
        os.rename(d / vcam.SLOT, d / "away")  # the virtual camera's picture gone: its reads fail
        out, err = p.communicate(timeout=120)
        yield c, d, (p.returncode, out, err)


def test_a_camera_unplugged_mid_burst_is_said_and_opened_again(unplugged):
    # The cable pulled mid-burst: `sssi expose` prints the partial result's path and what the camera
    # said (with what to check), not only "partial: camera_error"; the next exposure opens it again.

    c, d, (rc, out, err) = unplugged
    assert rc == 1, err
    assert out.strip().splitlines()[-1].endswith("pulled.tiff")
    assert "(partial: camera_error)" in err
    assert err.count("cable in") == 1, err  # the camera's own account, naming what to check; once
    os.rename(d / "away", d / vcam.SLOT)  # plugged in again
    res = c.expose(n_frames=3, name="again", blur_fill="off")
    assert res["stop_reason"] == "complete" and res["summary"]["frames_accepted"] == 3


def test_status_after_a_camera_lost_mid_burst_says_why_it_is_not_open(unplugged):
    import subprocess
    import sys

    c, d, _ = unplugged
    st = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "status"], capture_output=True, text=True,
                        timeout=60)
    assert "camera gphoto (not open)" in st.stdout, st.stdout
    assert "last error (exposure pulled" in st.stdout and "cable in" in st.stdout, st.stdout


def test_status_of_a_timed_dslr_burst_says_when_it_ends(dslr):
    # `sssi expose --seconds 4` on a DSLR (no --interval-s: no frame count to go by): status and the page
    # say how long is left, from the seconds asked, not "10/? frames" with no end in sight.
    import time

    c = dslr
    c.wait_subscribed()
    rep, _ = c.call_raw("expose", {"total_s": 4.0, "name": "eta", "blur_fill": "off"})
    assert rep["ok"], rep
    etas = []
    deadline = time.monotonic() + 120  # a hang guard
    while time.monotonic() < deadline:
        st = c.call("status")
        if st["state"] != "exposing" and etas:
            break
        ex = st.get("exposure") or {}
        if ex.get("frames"):
            etas.append(ex.get("eta_s"))
        time.sleep(0.1)
    assert etas and all(e is not None and 0 <= e <= 4.0 for e in etas), etas
    assert etas[-1] < etas[0]


def test_a_second_daemon_on_the_same_camera_is_refused_naming_the_first(tmp_path, monkeypatch):
    # Two `sssi serve --camera gphoto` (other sockets, same camera): the second's exposure is refused,
    # naming the daemon that has the camera, instead of both triggering it; the first goes on.
    _virtual_dslr(tmp_path, monkeypatch)
    with running_daemon(tmp_path / "a", camera="gphoto") as (proc_a, ready_a, a):
        assert a.call("status")["camera_open"]
        with running_daemon(tmp_path / "b", camera="gphoto") as (proc_b, ready_b, b):
            with pytest.raises(DaemonError) as e:
                b.expose(n_frames=2, name="second", blur_fill="off")
            assert e.value.code == "camera_unavailable"
            assert f"another sssi daemon (pid {ready_a['pid']})" in e.value.message, e.value.message
            assert not list((tmp_path / "b" / "out").glob("second*"))
            res = a.expose(n_frames=2, name="first", blur_fill="off")
            assert res["stop_reason"] == "complete"
        # The first one closed (its camera with it): a new daemon opens the camera.
    with running_daemon(tmp_path / "c", camera="gphoto") as (proc_c, ready_c, c):
        assert c.expose(n_frames=2, name="third", blur_fill="off")["stop_reason"] == "complete"


def test_a_usb_claim_refused_while_a_daemon_has_a_camera_names_that_daemon(tmp_path, monkeypatch):
    # A real camera's second user fails libgphoto2's USB claim (the virtual camera has none: that error is
    # raised here, the one thing mocked): with an sssi daemon holding a camera, the message names it
    # rather than only the desktop's auto-mounter.
    import gphoto2 as gp

    from sssi_capture.drivers.base import CameraError
    from sssi_capture.drivers.gphoto import GPhotoCamera

    _virtual_dslr(tmp_path, monkeypatch)

    class Claimed(GPhotoCamera):
        def _connect(self):
            def init():
                raise gp.GPhoto2Error(gp.GP_ERROR_IO_USB_CLAIM)
            return self._retry(init, "open the camera")

    with running_daemon(tmp_path / "a", camera="gphoto") as (proc, ready, a):
        assert a.call("status")["camera_open"]
        with pytest.raises(CameraError) as e:
            Claimed().open()
        assert f"another sssi daemon (pid {ready['pid']})" in str(e.value), str(e.value)
    with pytest.raises(CameraError) as e:  # none: the usual suspects
        Claimed().open()
    assert "gvfs-gphoto2" in str(e.value)


@pytest.mark.parametrize("how", ["SIGTERM", "shutdown"])
def test_expose_says_the_daemon_stopped_its_exposure(tmp_path, monkeypatch, how):
    # The daemon stopped mid-burst (systemctl stop, `sssi shutdown` from another terminal): `sssi expose`
    # says so, not only "partial: aborted" as if someone had aborted it; the partial result is named.
    import signal

    _virtual_dslr(tmp_path, monkeypatch)
    with running_daemon(tmp_path, camera="gphoto") as (proc, ready, c):
        p = _long_burst_from_cli(monkeypatch, ready, c, "stopped")
        if how == "SIGTERM":
            proc.send_signal(signal.SIGTERM)
        else:
            c.call("shutdown")
        out, err = p.communicate(timeout=120)
        proc.wait(timeout=60)
    assert p.returncode == 1, err
    assert out.strip().endswith("stopped.tiff"), (out, err)
    said = {"SIGTERM": "the daemon is stopping (SIGTERM)", "shutdown": "the daemon is stopping (`sssi shutdown`)"}
    assert said[how] in err, err


def test_a_result_written_as_the_daemon_goes_away_is_still_named(tmp_path, monkeypatch):
    # A daemon stopped mid-burst (SIGTERM, `sssi shutdown`) writes the partial result, says result_ready,
    # and closes: the client's `result` request then found no one ("no reply to 'result' ... is `sssi
    # serve` running?"), and `expose` named no path, for a result on disk. Here the daemon is gone at
    # result_ready, always: the result is named from what result_ready and the sidecar say.
    _virtual_dslr(tmp_path, monkeypatch)
    with running_daemon(tmp_path, camera="gphoto") as (proc, ready, c):
        def gone_at_result(ev):
            if ev["type"] == "result_ready":
                proc.kill()
                proc.wait(timeout=30)

        res = c.expose(n_frames=3, name="last", blur_fill="off", on_event=gone_at_result)
    assert proc.returncode is not None  # it was gone before the result was asked for
    assert res["paths"]["tiff"] == str(tmp_path / "out" / "last.tiff")
    assert res["stop_reason"] == "complete" and res["summary"]["frames_accepted"] == 3


def test_a_timed_burst_paced_faster_than_the_camera_says_it_took_fewer_frames(tmp_path, monkeypatch):
    # `sssi expose --seconds 1 --interval-s 0.01` on a camera that takes a frame every ~0.05 s: the burst
    # still ends at 1 s, so it is not "that much longer", as a counted burst (--frames) is: it holds fewer.
    import subprocess
    import sys

    _virtual_dslr(tmp_path, monkeypatch)
    with running_daemon(tmp_path, camera="gphoto") as (proc, ready, c):
        env = {**os.environ, "SSSI_BIND": ready["command"], "SSSI_EVENTS": ready["events"]}
        run = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "expose", "--seconds", "1", "--interval-s",
                              "0.01", "--exposure-s", "1/200", "--name", "paced", "--blur-fill", "off"],
                             capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "not every 0.01 s as asked (--interval-s)" in run.stderr, run.stderr
    assert "spans that much longer" not in run.stderr
    assert "the 1 s held fewer frames than the 100 asked" in run.stderr, run.stderr


def test_a_shutter_speed_the_camera_lacks_is_refused_in_the_flags_words(tmp_path, monkeypatch):
    # `sssi expose --exposure-s 1/3` where the camera has 1/10 and 1 s: refused before anything is taken,
    # naming the flag the user typed and the speeds offered, not our setting's name.
    import subprocess
    import sys

    _virtual_dslr(tmp_path, monkeypatch)
    with running_daemon(tmp_path, camera="gphoto") as (proc, ready, c):
        env = {**os.environ, "SSSI_BIND": ready["command"], "SSSI_EVENTS": ready["events"]}
        run = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "expose", "--frames", "3", "--exposure-s",
                              "1/3", "--name", "slow"], capture_output=True, text=True, env=env, timeout=120)
        assert c.call("status")["last_result"] is None
    assert run.returncode == 2, run.stderr
    assert "--exposure-s" in run.stderr and "exposure_s" not in run.stderr, run.stderr
    assert "0.1000s" in run.stderr and "1.0000s" in run.stderr  # the speeds it offers, in its words
