"""A lab user's and an astronomer's session with a real daemon over ZeroMQ: what went wrong
when the programs were driven by hand, each pinned by a test (tests/test_daemon_user.py)."""
import json
import time

import pytest

from daemon_util import collect_until, running_daemon, start_exposure

# The paper's fill on a fast sprite: S in-betweens per gap, capped by max_inbetweens, each a
# full-frame splat; at 640x480 this fill takes tens of seconds, long past the shutdown grace.
SLOW_PAPER = {"fake": {"sim": {"width": 640, "height": 480, "sprite": True, "sprite_speed_px_s": 1500.0,
                               "exposure_s": 0.01, "interval_s": 0.02}, "realtime": True},
              "blur": {"max_inbetweens": 512}, "shutdown_grace_s": 4.0}


def _until_closing(c, mid, timeout_s=30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for ev, _ in c.events(timeout_s=0.3):
            if ev.get("id") == mid and ev["type"] == "closing":
                return
    raise TimeoutError("the exposure never reached its blur fill")


def test_sigterm_during_the_paper_fill_saves_the_plain_sum(tmp_path):
    """SIGTERM while the paper fill runs: the daemon saved nothing (the fill ignored the stop, the
    shutdown grace ran out, and the 12 stacked frames were lost)."""
    with running_daemon(tmp_path, SLOW_PAPER) as (proc, ready, c):
        mid = start_exposure(c, n_frames=12, blur_fill="paper", name="term")
        _until_closing(c, mid)
        time.sleep(0.3)  # well inside the fill
        proc.terminate()
        assert proc.wait(timeout=30) == 0
        side = json.loads((tmp_path / "out" / "term.json").read_text())
        assert (tmp_path / "out" / "term.tiff").exists()
        assert side["frames_accepted"] == 12
        assert side["blur_fill"]["applied"] is False and "stop" in side["blur_fill"]["why"]


def test_abort_during_the_paper_fill_ends_it(tmp_path):
    """``abort`` while the paper fill runs is answered "aborting" but the fill ran on to its end."""
    with running_daemon(tmp_path, {**SLOW_PAPER, "shutdown_grace_s": 30.0}) as (proc, ready, c):
        mid = start_exposure(c, n_frames=12, blur_fill="paper", name="ab")
        _until_closing(c, mid)
        time.sleep(0.3)
        assert c.call("abort")["aborting"] is True
        end = collect_until(c, mid, timeout_s=5.0)[-1][0]  # the fill alone takes tens of seconds
        assert end["type"] == "result_ready", end
        res, _ = c.result("ab")
        assert res["summary"]["blur_fill"]["applied"] is False
        assert res["summary"]["frames_accepted"] == 12
        assert c.call("status")["state"] == "idle"


def test_a_16_bit_fits_result_is_16_bit(tmp_path):
    """``format = "fits"`` with ``bits: 16`` wrote float32 (BITPIX -32) while the sidecar and the
    ``writing`` event said 16 bits."""
    from astropy.io import fits

    with running_daemon(tmp_path, {"format": "fits"}) as (proc, ready, c):
        mid = start_exposure(c, n_frames=6, bits=16, blur_fill="off", name="b16")
        end = collect_until(c, mid)[-1][0]
        assert end["type"] == "result_ready", end
        with fits.open(end["data"]["paths"]["fits"]) as hd:
            h = hd[0].header
            assert h["BITPIX"] == 16 and h["BZERO"] == 32768 and h["BSCALE"] == 1
            data = hd[0].data
            assert data.dtype.kind == "u" and data.dtype.itemsize == 2
        side = json.loads((tmp_path / "out" / "b16.json").read_text())
        assert side["output"]["bits"] == 16
        with fits.open(tmp_path / "out" / "b16.fits", do_not_scale_image_data=True) as hd:
            raw = hd[0].data  # the stored int16, read by tools that do not apply BZERO
            assert raw.dtype.kind == "i" and (raw.astype(int) + 32768 == data).all()
        # the same picture as the float result, in 1/65535 steps
        mid = start_exposure(c, n_frames=6, bits=32, blur_fill="off", name="b32")
        collect_until(c, mid)
        f32 = fits.getdata(tmp_path / "out" / "b32.fits")
        assert abs(float(data.mean()) / 65535 - float(f32.mean())) < 0.02


def test_results_written_before_a_restart_are_still_found(tmp_path):
    """After the daemon was restarted (killed, or a reboot) ``result NAME`` said "no result named
    ..." for results complete on disk; one whose sidecar was never written (killed while writing)
    must be named as unfinished, with what is there."""
    from sssi_capture.service.client import DaemonError

    with running_daemon(tmp_path) as (proc, ready, c):
        for name in ("before", "cut"):
            mid = start_exposure(c, n_frames=4, blur_fill="off", name=name, keep_raw=name == "before")
            assert collect_until(c, mid)[-1][0]["type"] == "result_ready"
        first, _ = c.result("before")
    (tmp_path / "out" / "cut.json").unlink()  # as a SIGKILL between the TIFF and the sidecar leaves it
    (tmp_path / "out" / "cut.jpg").unlink()
    with running_daemon(tmp_path) as (proc, ready, c):
        res, jpeg = c.result("before", preview=True)
        assert res["paths"] == first["paths"] and res["partial"] is False and res["stop_reason"] == "complete"
        assert res["summary"]["frames_accepted"] == 4 and jpeg[:2] == b"\xff\xd8"
        assert set(res["summary"]) == set(first["summary"])  # the summary, not the sidecar's record (raw_burst)
        with pytest.raises(DaemonError) as e:
            c.result("cut")
        assert e.value.code == "no_result" and "cut.tiff" in str(e.value) and "not finished" in str(e.value)
        with pytest.raises(DaemonError) as e:
            c.result("never")
        assert e.value.code == "no_result"


def test_result_asked_during_its_own_exposure_is_not_called_unfinished(tmp_path):
    """``result NAME`` while NAME is still being exposed (its kept burst being written) read the
    output folder as a result left unfinished: "the daemon stopped while writing it", with a hint
    to stack the burst again, in the middle of the exposure."""
    from sssi_capture.service.client import DaemonError

    with running_daemon(tmp_path) as (proc, ready, c):
        mid = start_exposure(c, total_s=20.0, keep_raw=True, name="now")
        deadline = time.monotonic() + 20
        while not (tmp_path / "out" / "now.burst").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        with pytest.raises(DaemonError) as e:
            c.result("now")
        assert e.value.code == "no_result" and "still being exposed" in str(e.value), e.value
        assert "stopped while writing" not in str(e.value)
        # A frame first: aborted before the camera's first frame, there is nothing to write (the
        # folder is made before it, so this test failed now and then, on main too).
        while time.monotonic() < deadline and not any(
                ev.get("id") == mid and ev["type"] == "frame_captured" for ev, _ in c.events(timeout_s=0.2)):
            pass
        c.call("abort")
        assert collect_until(c, mid)[-1][0]["type"] == "result_ready"
        res, _ = c.result("now")  # and once written, it is the result
        assert res["name"] == "now" and res["partial"] is True


@pytest.fixture
def read_only_dir(tmp_path):
    """A folder nobody may write to: a read-only tmpfs as root (root ignores modes), else mode 0500."""
    import os
    import subprocess

    d = tmp_path / "ro"
    d.mkdir()
    if os.geteuid() == 0:
        if subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(d)],
                          capture_output=True).returncode != 0:
            pytest.skip("root, but cannot mount a read-only tmpfs here")
        yield d
        subprocess.run(["umount", str(d)], capture_output=True)
    else:
        d.chmod(0o500)
        yield d
        d.chmod(0o700)


def test_an_output_folder_that_cannot_be_written_is_refused_at_once(tmp_path, read_only_dir):
    """A read-only output folder: the exposure was accepted, captured and stacked in full, and only
    then failed to write (the frames lost; the error said "free space")."""
    from sssi_capture.service.client import DaemonError

    with running_daemon(tmp_path, {"output_dir": str(read_only_dir)}) as (proc, ready, c):
        c.wait_subscribed()
        with pytest.raises(DaemonError) as e:
            c.call("expose", n_frames=4, name="ro")
        assert e.value.code == "output_unavailable", e.value
        assert str(read_only_dir) in str(e.value) and "output_dir" in str(e.value)
        st = c.call("status")
        assert st["state"] == "idle" and st["last_result"] is None


def test_a_folder_made_read_only_during_the_exposure_is_named_so(tmp_path):
    """The folder turned read-only while the burst ran (a remount after a disk error): the error
    said "free space", which is not the fix."""
    import os
    import subprocess

    if os.geteuid() != 0:
        pytest.skip("needs root to remount a tmpfs read-only")
    d = tmp_path / "rw"
    d.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(d)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        with running_daemon(tmp_path, {"output_dir": str(d)}) as (proc, ready, c):
            mid = start_exposure(c, n_frames=40, name="late")
            subprocess.run(["mount", "-o", "remount,ro", str(d)], check=True)
            end = collect_until(c, mid)[-1][0]
            assert end["type"] == "error" and end["data"]["code"] == "write_failed", end
            assert "make it writable" in end["data"]["message"] and "free space" not in end["data"]["message"]
    finally:
        subprocess.run(["umount", str(d)], capture_output=True)


def _sssi(*args):
    import os
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "sssi_capture.cli", *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"}, timeout=120)


def test_stack_into_a_folder_that_cannot_be_written_is_refused_before_stacking(tmp_path, read_only_dir):
    """``sssi stack DIR -o RO/x.tiff`` read, registered and stacked the whole burst, then failed."""
    assert _sssi("simulate", tmp_path / "burst", "--frames", 4, "--width", 160, "--height", 120, "-q").returncode == 0
    p = _sssi("stack", tmp_path / "burst", "-o", read_only_dir / "x.tiff")
    assert p.returncode == 2, p.stderr
    assert "cannot be written" in p.stderr and str(read_only_dir) in p.stderr
    assert "timing from" not in p.stderr  # refused before the burst was read


def test_a_name_with_an_accent_or_a_space_is_refused_with_the_rule_as_it_is(tmp_path):
    """'é x' was refused with "use 1-128 letters, digits, ...": é is a letter to whoever typed it."""
    assert _sssi("simulate", tmp_path / "burst", "--frames", 2, "--width", 160, "--height", 120, "-q").returncode == 0
    for name in ("é.tiff", "a b.tiff"):
        p = _sssi("stack", tmp_path / "burst", "-o", tmp_path / name)
        assert p.returncode == 2, p.stderr
        assert "A-Z" in p.stderr and "no spaces" in p.stderr, p.stderr


def _raw(ready, payload: bytes):
    import zmq

    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(ready["command"])
    try:
        s.send(payload)
        assert s.poll(5000), "no reply"
        return json.loads(s.recv())
    finally:
        s.close()


def test_a_duplicate_key_is_refused_not_read_as_its_last_value(tmp_path):
    """``{"cmd": "status", "cmd": "shutdown"}`` shut the daemon down (json.loads keeps the last
    key; a proxy or log that reads the first saw a status request)."""
    with running_daemon(tmp_path) as (proc, ready, c):
        rep = _raw(ready, b'{"v": 1, "id": "d1", "cmd": "status", "cmd": "shutdown"}')
        assert rep["ok"] is False and rep["error"]["code"] == "bad_json" and "cmd" in rep["error"]["message"]
        rep = _raw(ready, b'{"v": 1, "id": "d2", "cmd": "expose", "args": {"n_frames": 2, "n_frames": 3}}')
        assert rep["ok"] is False and rep["error"]["code"] == "bad_json" and "n_frames" in rep["error"]["message"]
        time.sleep(0.3)
        assert proc.poll() is None and c.call("ping")["pong"] is True


def test_numbers_that_are_not_json_are_named(tmp_path):
    """NaN was refused as "exposure_s: Input should be less than or equal to 60" and a 5000-digit
    number with "use sys.set_int_max_str_digits()": neither is what the client must change."""
    with running_daemon(tmp_path) as (proc, ready, c):
        for body, word in ((b'{"v": 1, "id": "n1", "cmd": "expose", "args": {"n_frames": 3, "exposure_s": NaN}}', "NaN"),
                           (b'{"v": 1, "id": "n2", "cmd": "expose", "args": {"total_s": -Infinity}}', "Infinity"),
                           (b'{"v": 1, "id": "n3", "cmd": "expose", "args": {"n_frames": 1' + b"0" * 5000 + b"}}",
                            "digits")):
            rep = _raw(ready, body)
            msg = rep["error"]["message"]
            assert rep["ok"] is False and rep["error"]["code"] == "bad_json" and word in msg, rep
            assert "sys.set_int_max_str_digits" not in msg
        assert c.call("status")["state"] == "idle"


def test_a_rule_across_fields_is_explained_without_pydantic_s_wording(tmp_path):
    """``n_frames`` and ``total_s`` together: "expose: message: Value error, give exactly one of ...";
    the made-up field name and pydantic's prefix read as a bug."""
    with running_daemon(tmp_path) as (proc, ready, c):
        rep = _raw(ready, b'{"v": 1, "id": "b1", "cmd": "expose", "args": {"n_frames": 3, "total_s": 1}}')
        msg = rep["error"]["message"]
        assert rep["error"]["code"] == "bad_args" and msg.startswith("expose: give exactly one of"), msg


def test_a_setting_with_a_unit_written_in_says_how_to_write_it(tmp_path):
    """``frame_timeout_s = "10s"`` gave "Input should be a valid number, unable to parse string as a
    number": true, but not what to write instead."""
    conf = tmp_path / "sssi.toml"
    conf.write_text('camera = "fake"\nframe_timeout_s = "10s"\n[blur]\nmin_gap_motion_px = "1px"\n')
    p = _sssi("serve", "--config", conf)
    assert p.returncode == 2, p.stderr
    assert "frame_timeout_s = 10" in p.stderr and "seconds" in p.stderr, p.stderr
    assert "blur.min_gap_motion_px" in p.stderr and "pixels" in p.stderr, p.stderr


def test_a_config_without_a_camera_says_it_serves_the_simulated_one(tmp_path):
    """A TOML that leaves out ``camera =`` started the simulated camera without a word: a night of
    "exposures" of a made-up scene for whoever forgot the line."""
    import os
    import subprocess
    import sys
    import tempfile

    rt = tempfile.mkdtemp(prefix="sssi-t-", dir="/tmp")
    conf = tmp_path / "sssi.toml"
    conf.write_text(f'output_dir = "{tmp_path / "out"}"\nruntime_dir = "{rt}"\n')
    proc = subprocess.Popen([sys.executable, "-m", "sssi_capture.cli", "serve", "--config", str(conf)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        ready = json.loads(proc.stdout.readline())
        assert ready["camera"] == "fake"
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    assert "no camera chosen" in err and "--camera" in err and "simulated" in err, err
    # chosen on purpose, it is not warned about
    conf.write_text(f'camera = "fake"\noutput_dir = "{tmp_path / "out"}"\nruntime_dir = "{rt}"\n')
    proc = subprocess.Popen([sys.executable, "-m", "sssi_capture.cli", "serve", "--config", str(conf)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        json.loads(proc.stdout.readline())
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    assert "no camera chosen" not in err


def test_a_kept_burst_keeps_its_timing_when_the_daemon_is_killed(tmp_path):
    """SIGKILL (power cut, OOM killer) during a ``keep_raw`` exposure: the frames were on disk but
    burst.json, written only at the end, was not, so ``sssi stack NAME.burst`` had to assume 30 fps
    with no gaps: the frame times were lost and the blur fill could not run."""
    import signal

    with running_daemon(tmp_path) as (proc, ready, c):
        mid = start_exposure(c, total_s=20.0, keep_raw=True, name="cut")
        deadline = time.monotonic() + 20
        frames = 0
        while frames < 40 and time.monotonic() < deadline:
            for ev, _ in c.events(timeout_s=0.2):
                if ev.get("id") == mid and ev["type"] == "progress":
                    frames = ev["data"]["frames"]
        time.sleep(1.2)  # past a checkpoint of the burst's record
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    burst = tmp_path / "out" / "cut.burst"
    meta = json.loads((burst / "burst.json").read_text())
    assert len(meta["files"]) >= 40 and len(meta["t_start_s"]) == len(meta["files"])
    assert all((burst / f).exists() for f in meta["files"])
    p = _sssi("stack", burst, "-o", tmp_path / "again.tiff")
    assert p.returncode == 0, p.stderr
    assert "timing from burst.json" in p.stderr, p.stderr


def test_an_overwrite_that_fails_half_way_keeps_the_old_result_whole(tmp_path, monkeypatch):
    """Overwriting a result on a disk that filled after the TIFF: the old TIFF had already been
    replaced by the new one, which was then removed, so the finished old result was lost (its TIFF
    gone, its sidecar removed first). Now the new files are written beside the old ones and put in
    place only once all are written: a failure leaves the old result as it was, and no temporary file."""
    import errno

    import numpy as np

    from sssi_capture import output

    img = np.full((16, 16), 0.25, np.float32)
    side = {"partial": False, "integrated_exposure_s": 0.1, "frames_accepted": 2}
    base = tmp_path / "r"
    output.write_result(base, img, side)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert set(before) == {"r.tiff", "r.jpg", "r.json"}
    img2 = img.copy()
    img2[:8] = 0.9  # another image, so that each new file differs from the old

    real = output.write_preview

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(output, "write_preview", full)
    with pytest.raises(OSError):
        output.write_result(base, img2, {**side, "frames_accepted": 3})
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # the old result, whole; nothing else
    # The sidecar write failing (the last file) leaves it whole too.
    monkeypatch.setattr(output, "write_preview", real)
    monkeypatch.setattr(output, "write_json", full)
    with pytest.raises(OSError):
        output.write_result(base, img2, {**side, "frames_accepted": 3})
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    # And an overwrite that succeeds replaces all three.
    monkeypatch.undo()
    output.write_result(base, img2, {**side, "frames_accepted": 3})
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert set(after) == set(before) and all(after[n] != before[n] for n in before)
    assert json.loads(after["r.json"])["frames_accepted"] == 3


def test_a_write_killed_mid_way_leaves_no_temporary_file_past_the_next_start(tmp_path):
    """A daemon killed while writing a result (SIGKILL, power) leaves the write's hidden ``.NAME.*.part``
    (288 MB at 24 MP) that nothing removed: the next daemon removes those over an hour old, and says
    so; a recent one may be another writer's and stays."""
    import os

    out = tmp_path / "out"
    out.mkdir()
    old, recent = out / ".night.tiff.k3j2.part", out / ".now.tiff.x9q1.part"
    old.write_bytes(b"\0" * 1024)
    recent.write_bytes(b"\0" * 1024)
    hours_ago = time.time() - 2 * 3600
    os.utime(old, (hours_ago, hours_ago))
    with running_daemon(tmp_path) as (proc, ready, c):
        assert c.call("status")["state"] == "idle"
    assert not old.exists() and recent.exists()
    assert any("killed mid-way" in ln and ".night.tiff.k3j2.part" in ln for ln in proc.log), proc.log


def test_status_names_the_exposure_its_last_error_came_from(tmp_path, capsys):
    # An exposure refused by the camera, then one that succeeds: status must not read as if the
    # later one had failed (it showed the bare error, with nothing saying whose it was).
    from sssi_capture.cli import main as cli_main

    with running_daemon(tmp_path) as (proc, ready, c):
        args = ["--connect", ready["command"], "--events", ready["events"]]
        assert cli_main(["expose", "--frames", "3", "--name", "first", "--exposure-s", "20", "-q", *args]) == 2
        assert cli_main(["expose", "--frames", "3", "--name", "second", "-q", *args]) == 0
        st = c.call("status")
        assert st["last_result"] == "second" and st["last_error"]["exposure"] == "first", st
        capsys.readouterr()
        assert cli_main(["status", "--connect", ready["command"]]) == 0
        out = capsys.readouterr().out
        assert "last result: second" in out and "last error (exposure first, " in out, out


def test_a_result_the_full_disk_refused_is_kept_by_the_daemon_and_saved_once_space_is_freed(small_disk, tmp_path,
                                                                                             capsys):
    """A live session's stack, finished, met a full disk and was gone: the daemon said "free space"
    but had nothing left to write. Now it keeps the result, says so with the command that saves
    it, refuses a new exposure (which would meet the same disk) until it is saved or discarded, and
    `sssi save` writes it once space is freed (here: the file system grown, as a user deleting files)."""
    import subprocess

    from sssi_capture.cli import main as cli_main

    with running_daemon(tmp_path / "d", {"output_dir": str(small_disk)}) as (proc, ready, c):
        args = ["--connect", ready["command"], "--events", ready["events"]]
        mid = start_exposure(c, n_frames=4, name="night", blur_fill="off")
        end = collect_until(c, mid)[-1][0]
        assert end["type"] == "error" and end["data"]["code"] == "disk_full", end
        said = end["data"]["message"]
        assert str(small_disk / "night.tiff") in said and "needs about" in said and "sssi save night" in said, said
        assert end["data"]["unsaved"] is True
        assert [p.name for p in small_disk.iterdir()] == []
        assert c.call("status")["unsaved"] == ["night"]
        rep, _ = c.call_raw("expose", {"n_frames": 2, "name": "next"})
        assert not rep["ok"] and rep["error"]["code"] == "unsaved_result" and "sssi save night" in \
            rep["error"]["message"], rep
        capsys.readouterr()
        assert cli_main(["save", *args]) == 1  # the disk is still full: said, and still kept
        assert "No space left on device" in capsys.readouterr().err
        assert c.call("status")["unsaved"] == ["night"] and [p.name for p in small_disk.iterdir()] == []
        subprocess.run(["mount", "-o", "remount,size=8m", str(small_disk)], check=True)
        assert cli_main(["save", "night", *args]) == 0
        path = capsys.readouterr().out.strip().splitlines()[-1]
        assert path == str(small_disk / "night.tiff")
        side = json.loads((small_disk / "night.json").read_text())
        assert side["frames_accepted"] >= 2 and side["paths"]["tiff"] == path
        assert c.call("result", name="night")["paths"]["tiff"] == path
        assert c.call("status")["unsaved"] == []
        rep, _ = c.call_raw("save", {"name": "night"})
        assert not rep["ok"] and rep["error"]["code"] == "no_result", rep
        assert start_exposure(c, n_frames=2, name="next", blur_fill="off")  # accepted again


def test_a_daemon_stopped_with_a_result_unsaved_writes_it_if_it_can_and_else_says_it_is_lost(small_disk, tmp_path):
    """``shutdown`` (or SIGTERM) while the daemon holds a result its disk refused: the result went
    with the process, silently. It is written once more on the way out (space may have been
    freed since), and when that fails too the log names it as lost."""
    import subprocess

    for freed in (True, False):
        name = "freed" if freed else "lost"
        with running_daemon(tmp_path / name, {"output_dir": str(small_disk)}) as (proc, ready, c):
            mid = start_exposure(c, n_frames=3, name=name, blur_fill="off")
            assert collect_until(c, mid)[-1][0]["data"]["code"] == "disk_full"
            if freed:
                subprocess.run(["mount", "-o", "remount,size=8m", str(small_disk)], check=True)
            c.call("shutdown")
            proc.wait(timeout=30)
        log = "".join(proc.log)
        if freed:
            assert (small_disk / "freed.tiff").exists() and (small_disk / "freed.json").exists(), log
            assert "freed" in log and "written at shutdown" in log, log
        else:
            assert "lost" in log and "not saved" in log and "'lost'" in log, log
        for f in small_disk.iterdir():
            f.unlink()
        subprocess.run(["mount", "-o", "remount,size=256k", str(small_disk)], check=True)
