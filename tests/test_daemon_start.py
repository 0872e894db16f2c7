"""Starting the daemon (sssi_capture/service/daemon.py, config.py, claim.py): what is wrong is
said at once, before the ready line, and a second daemon never takes a running one's endpoint."""
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from daemon_util import running_daemon, write_toml

SERVE = [sys.executable, "-m", "sssi_capture.cli", "serve"]


def serve(*args, env=None, timeout=60):
    return subprocess.run([*SERVE, *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


def _before(shadow: Path) -> str:
    """PYTHONPATH with ``shadow`` first, keeping the tree under test (a worktree's) on it."""
    return os.pathsep.join(p for p in (str(shadow), os.environ.get("PYTHONPATH", "")) if p)


def endpoints(rt: Path) -> list[str]:
    return ["--bind", f"ipc://{rt}/cmd.sock", "--events", f"ipc://{rt}/events.sock"]


def test_a_second_daemon_is_refused_and_names_the_first(tmp_path):
    """On main before this fix the second bound over the first's socket; the first ran on, unreachable."""
    with running_daemon(tmp_path) as (proc, ready, c):
        rt = Path(ready["command"][len("ipc://"):]).parent
        second = serve("--camera", "fake", *endpoints(rt), "--output-dir", str(tmp_path / "o2"))
        assert second.returncode == 1
        assert f"another sssi daemon (pid {proc.pid}) is serving ipc://{rt}/cmd.sock" in second.stderr
        assert second.stdout == ""  # no ready line
        assert c.call("ping")["pong"] is True and c.call("status")["pid"] == proc.pid


def test_a_daemon_can_start_where_one_was_killed(tmp_path):
    rt = Path(tempfile.mkdtemp(prefix="sssi-k-", dir="/tmp"))
    p = subprocess.Popen([*SERVE, "--camera", "fake", *endpoints(rt), "--output-dir", str(tmp_path)],
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert json.loads(p.stdout.readline())["event"] == "ready"
    p.kill()  # no clean-up at all: the lock goes with the process
    p.wait()
    p.stdout.close()
    q = subprocess.Popen([*SERVE, "--camera", "fake", *endpoints(rt), "--output-dir", str(tmp_path)],
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert json.loads(q.stdout.readline())["pid"] == q.pid
    finally:
        q.terminate()
        q.wait(timeout=30)
        q.stdout.close()


def test_an_unknown_camera_fails_before_the_ready_line(tmp_path):
    """On main before this fix: ready line printed, failure only at the first expose."""
    rt = Path(tempfile.mkdtemp(prefix="sssi-b-", dir="/tmp"))
    out = serve("--camera", "bogus", *endpoints(rt), "--output-dir", str(tmp_path))
    assert out.returncode == 2 and out.stdout == ""
    assert "--camera bogus: unknown camera kind 'bogus'; use fake, replay:DIR, gphoto" in out.stderr


@pytest.mark.parametrize("module, camera, said", [
    ("gphoto2", "gphoto", "--camera gphoto: the gphoto driver needs python-gphoto2: {pip} -e '{root}[gphoto]'"),
    ("linuxpy", "v4l2:/dev/video0", "the v4l2 driver needs linuxpy: {pip} -e '{root}[v4l2]'"),
])
def test_a_missing_optional_package_fails_before_the_ready_line(tmp_path, module, camera, said):
    """A driver's package absent (an import shadowed to fail as a missing module does)."""
    shadow = tmp_path / "shadow"
    (shadow / module).mkdir(parents=True)
    (shadow / module / "__init__.py").write_text(f"raise ModuleNotFoundError(\"No module named '{module}'\")\n")
    rt = Path(tempfile.mkdtemp(prefix="sssi-g-", dir="/tmp"))
    out = serve("--camera", camera, *endpoints(rt), "--output-dir", str(tmp_path),
                env={"PYTHONPATH": _before(shadow)})
    assert out.returncode == 2 and out.stdout == ""
    # The pip of the interpreter serving (./sssi's .venv), and from a clone the clone, not a name PyPI lacks.
    root = Path(__file__).resolve().parents[1]
    assert said.format(pip=f"{sys.executable} -m pip install", root=root) in out.stderr, out.stderr
    assert "sssi-capture[" not in out.stderr, out.stderr


def test_config_file_reads_without_tomllib(tmp_path):
    """Python 3.10 has no tomllib; pyproject allows 3.10. On main before this fix --config crashed there."""
    conf = tmp_path / "sssi.toml"
    write_toml(conf, {"ring_capacity": 7, "stack": {"min_correlation": 0.5}})
    code = ("import sys; sys.modules['tomllib'] = None\n"  # as on 3.10: import tomllib fails
            "from sssi_capture.service.config import load_settings\n"
            f"s = load_settings({str(conf)!r})\n"
            "print(s.ring_capacity, s.stack.min_correlation)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["7", "0.5"]


def test_bad_settings_are_named_without_pydantic_wording(tmp_path):
    conf = tmp_path / "sssi.toml"
    write_toml(conf, {"ring_capacity": 0, "frame_timeout_s": -1})
    out = serve("--config", str(conf))
    assert out.returncode == 2
    assert "ring_capacity: Input should be greater than or equal to 1" in out.stderr
    assert "frame_timeout_s: Input should be greater than 0" in out.stderr
    assert "Value error" not in out.stderr


@pytest.mark.parametrize("argv, message", [
    (["expose", "--seconds", "0.5", "--exposure-s", "2", "--interval-s", "1"],
     "--exposure-s must not exceed --interval-s"),
    (["expose", "--seconds", "-1"], "argument --seconds: must be more than 0, got -1"),
    (["expose", "--frames", "0"], "argument --frames: must be at least 1, got 0"),
    (["expose", "--seconds", "1", "--frames", "3"], "give exactly one of --frames or --seconds"),
])
def test_expose_errors_name_the_flags(argv, message, tmp_path):
    """On main before this fix: pydantic's 'Value error, ...' and protocol names such as total_s."""
    out = subprocess.run([sys.executable, "-m", "sssi_capture.cli", *argv, "--connect", f"ipc://{tmp_path}/none"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert message in out.stderr
    assert "Value error" not in out.stderr and "total_s" not in out.stderr and "n_frames" not in out.stderr


def test_version():
    from sssi_capture import __version__

    out = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == f"sssi-capture {__version__}"


def test_seconds_written_in_words_in_the_config_are_refused_with_their_number(tmp_path):
    """`preview_interval_s = "500ms"` was refused with "write a plain number, e.g.
    preview_interval_s = 10, not '500ms'": the example, taken as told, is 20 times too long. The
    hint gives the number the words meant."""
    conf = tmp_path / "sssi.toml"
    conf.write_text('preview_interval_s = "500ms"\n[fake.sim]\nexposure_s = "1/100"\nwidth = "wide"\n')
    out = serve("--config", str(conf))
    assert out.returncode == 2
    assert "preview_interval_s = 0.5" in out.stderr and "preview_interval_s = 10" not in out.stderr, out.stderr
    assert "exposure_s = 0.01" in out.stderr, out.stderr
    assert "width:" in out.stderr
