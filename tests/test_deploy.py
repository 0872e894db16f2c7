"""Deployment as README.md ("Running it beside a camera") installs it: the systemd unit, sd_notify,
and the real daemon as an unprivileged user whose sockets members of its group may use and
nobody else may."""
from __future__ import annotations

import errno
import json
import os
import pwd
import re
import secrets
import shutil
import signal
import socket
import stat
import struct
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

from conftest import ROOT, require_or_skip
from daemon_util import SMALL_FAKE, write_toml

from sssi_capture.service import client as client_mod
from sssi_capture.service import systemd

UNIT = ROOT / "sssi_capture" / "service" / "sssi-capture.service"
EXAMPLE = ROOT / "sssi_capture" / "service" / "example.toml"
README = ROOT / "README.md"
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")


# ---------------------------------------------------------------------- what the README and the unit say
def _readme_install_commands() -> list[str]:
    text = README.read_text()
    start = text.index("## Running it beside a camera")
    section = text[start:text.index("\n###", start)]
    block = re.search(r"```sh\n(.*?)```", section, re.S)
    assert block, "README's 'Running it beside a camera' has no ```sh block of install steps"
    lines = block.group(1).replace("\\\n", " ").splitlines()
    return [c for c in (re.sub(r"\s+#.*$", "", ln).strip() for ln in lines) if c]


def _readme_step(pattern: str) -> re.Match:
    for cmd in _readme_install_commands():
        m = re.fullmatch(pattern, cmd)
        if m:
            return m
    raise AssertionError(f"README's install steps have no command like {pattern!r}")


def _unit(section: str = "Service") -> dict[str, str]:
    out, current = {}, None
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = line.strip("[]")
        elif current == section:
            k, _, v = line.partition("=")
            out[k.strip()] = v.strip()
    return out


def test_unit_and_readme_install_steps_agree():
    svc = _unit()
    venv = _readme_step(r"sudo python3 -m venv (\S+)").group(1)
    pip = _readme_step(r"sudo (\S+)/bin/pip install '\.\[([a-z0-9,]+)\]'")
    user = _readme_step(r"sudo useradd --system --user-group (.*) (\S+)").group(2)
    config = _readme_step(r"sudo install -m 0644 sssi_capture/service/example\.toml (\S+)").group(1)
    unit_dir = _readme_step(r"sudo install -m 0644 sssi_capture/service/sssi-capture\.service (\S+)").group(1)
    joined = _readme_step(r"sudo usermod -aG (\S+) \"\$USER\"").group(1)
    exec_start = svc["ExecStart"].split()
    assert pip.group(1) == venv and "gphoto" in pip.group(2).split(",")
    assert exec_start[:2] == [f"{venv}/bin/sssi", "serve"]  # what pip makes from [project.scripts]
    assert "sssi" in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert exec_start[exec_start.index("--config") + 1] == config
    assert unit_dir.rstrip("/") == "/etc/systemd/system"
    assert svc["User"] == user and svc["Group"] == user == joined  # --user-group: the group is named after it
    assert svc["Type"] == "notify" and svc["NotifyAccess"] == "main"
    assert {"plugdev", "video"} <= set(svc["SupplementaryGroups"].split())
    # Clients look where systemd puts RuntimeDirectory=, and the group may traverse it.
    assert Path("/run") / svc["RuntimeDirectory"] == client_mod.SYSTEM_RUNTIME_DIR
    assert svc["RuntimeDirectoryMode"] == "0750"
    # Results go where ProtectSystem=strict lets the service write: its StateDirectory=.
    assert svc["ProtectSystem"] == "strict"
    state = Path("/var/lib") / svc["StateDirectory"]
    assert Path(tomllib.loads(EXAMPLE.read_text())["output_dir"]) == state
    assert "Environment" not in svc  # the daemon learns its directory from $RUNTIME_DIRECTORY


# ---------------------------------------------------------------------- systemd-analyze verify
def _systemd_root(root: Path) -> Path:
    """A root holding what the README's steps put in /etc/systemd/system, and the system's own units
    (verify loads sysinit.target and the rest from under --root)."""
    if not SYSTEMD_ANALYZE:
        require_or_skip("systemd-analyze is not installed (Debian: package systemd)")
    system_units = Path("/usr/lib/systemd/system")
    if not (system_units / "sysinit.target").is_file():
        require_or_skip(f"{system_units} has no sysinit.target for systemd-analyze verify to load")
    (root / "usr/lib/systemd").mkdir(parents=True, exist_ok=True)
    shutil.copytree(system_units, root / "usr/lib/systemd/system", symlinks=True)
    (root / "etc/systemd/system").mkdir(parents=True, exist_ok=True)
    shutil.copy(UNIT, root / "etc/systemd/system" / UNIT.name)
    return root


def _verify(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([SYSTEMD_ANALYZE, "verify", "--man=no", "--recursive-errors=yes", f"--root={root}",
                           UNIT.name], capture_output=True, text=True, timeout=120)


def test_unit_passes_systemd_analyze_verify_without_a_warning(tmp_path):
    root = _systemd_root(tmp_path / "root")
    # verify checks that ExecStart's program exists and is executable: put one where the README's venv
    # step makes it (the next test makes it for real, with pip).
    venv = _readme_step(r"sudo python3 -m venv (\S+)").group(1)
    exe = root / venv.lstrip("/") / "bin" / "sssi"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    out = _verify(root)
    assert out.returncode == 0 and out.stdout + out.stderr == "", out.stdout + out.stderr
    exe.unlink()  # and verify does look: without it, it says so
    out = _verify(root)
    assert out.returncode != 0 and f"{venv}/bin/sssi" in out.stderr, out.stderr


@pytest.mark.slow
def test_readme_venv_and_pip_steps_make_the_program_execstart_runs(tmp_path):
    """The README's `python3 -m venv` and `pip install '.[gphoto,v4l2]'`, run for real under a temporary
    root (--no-deps: only the project itself; pip's build isolation fetches setuptools from the index)."""
    root = _systemd_root(tmp_path / "root")
    venv = _readme_step(r"sudo python3 -m venv (\S+)").group(1)
    spec = _readme_step(r"sudo \S+/bin/pip install '(\.\[[a-z0-9,]+\])'").group(1)
    src = tmp_path / "clone"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "sssi_capture", src / "sssi_capture", ignore=shutil.ignore_patterns("__pycache__"))
    target = root / venv.lstrip("/")
    subprocess.run([sys.executable, "-m", "venv", str(target)], check=True, capture_output=True, timeout=300)
    pip = subprocess.run([str(target / "bin" / "pip"), "install", "--disable-pip-version-check", "--no-deps", spec],
                         cwd=src, capture_output=True, text=True, timeout=600)
    if pip.returncode != 0 and re.search(r"NewConnectionError|Could not find a version that satisfies the "
                                         r"requirement setuptools|No matching distribution found for setuptools",
                                         pip.stdout + pip.stderr):
        pytest.skip("pip could not reach the package index for its build backend (setuptools): "
                    + (pip.stderr.strip().splitlines() or ["?"])[-1])
    assert pip.returncode == 0, pip.stdout + pip.stderr
    exe = target / "bin" / "sssi"
    assert os.access(exe, os.X_OK), sorted(p.name for p in (target / "bin").iterdir())
    assert "from sssi_capture.cli import main" in exe.read_text()
    out = _verify(root)
    assert out.returncode == 0 and out.stdout + out.stderr == "", out.stdout + out.stderr


# ---------------------------------------------------------------------- sd_notify
def _listen(address: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)  # who sent it: NotifyAccess=main takes the main pid only
    s.bind("\0" + address[1:] if address.startswith("@") else address)
    return s


def _recv_notify(s: socket.socket, timeout_s: float) -> tuple[dict[str, str], int, int] | None:
    """One notification: (fields, sender pid, sender uid), or None within timeout_s."""
    s.settimeout(timeout_s)
    try:
        data, anc, _flags, _addr = s.recvmsg(4096, socket.CMSG_SPACE(struct.calcsize("iII")))
    except TimeoutError:
        return None
    pid = uid = -1
    for level, kind, payload in anc:
        if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
            pid, uid, _gid = struct.unpack("iII", payload[:struct.calcsize("iII")])
    fields = dict(ln.split("=", 1) for ln in data.decode().splitlines() if "=" in ln)
    return fields, pid, uid


def test_notify_writes_datagrams_to_path_and_abstract_sockets_and_nothing_when_unset(monkeypatch):
    d = Path(tempfile.mkdtemp(prefix="sssi-n-", dir="/tmp"))
    try:
        path_sock = _listen(str(d / "notify"))
        abstract = f"@sssi-test-notify-{secrets.token_hex(6)}"
        abstract_sock = _listen(abstract)
        monkeypatch.setenv("NOTIFY_SOCKET", str(d / "notify"))
        assert systemd.ready("camera fake open") is True
        fields, pid, uid = _recv_notify(path_sock, 5)
        assert fields == {"READY": "1", "STATUS": "camera fake open"} and pid == os.getpid() and uid == os.getuid()
        monkeypatch.setenv("NOTIFY_SOCKET", abstract)
        assert systemd.stopping() is True and systemd.status("two\nlines") is True
        assert _recv_notify(abstract_sock, 5)[0] == {"STOPPING": "1"}
        assert _recv_notify(abstract_sock, 5)[0] == {"STATUS": "two lines"}  # one field per line, always
        monkeypatch.delenv("NOTIFY_SOCKET")
        assert systemd.ready() is False and _recv_notify(path_sock, 0.2) is None
        monkeypatch.setenv("NOTIFY_SOCKET", str(d / "nobody-listens"))
        assert systemd.ready() is False  # said in the log; the daemon goes on
        path_sock.close()
        abstract_sock.close()
    finally:
        shutil.rmtree(d, ignore_errors=True)


# ---------------------------------------------------------------------- the daemon, for real
def _mode(p: Path) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def _base_env(**extra: str) -> dict[str, str]:
    """A small environment, as systemd gives a service: no XDG_RUNTIME_DIR, no SSSI_*."""
    env = {"PATH": "/usr/local/bin:/usr/bin:/bin", "LANG": "C.UTF-8", "PYTHONUNBUFFERED": "1",
           "PYTHONDONTWRITEBYTECODE": "1", "HOME": "/"}
    if "PYTHONPATH" in os.environ:
        env["PYTHONPATH"] = os.environ["PYTHONPATH"]
    env.update(extra)
    return env


@contextmanager
def _daemon(python: str, base: Path, env: dict[str, str], as_user: list[str] = (), camera: str = "fake"):
    """`python -m sssi_capture.cli serve --camera CAMERA` with the config in base, output to files there."""
    conf = base / "sssi.toml"
    write_toml(conf, {"output_dir": str(base / "out"), "heartbeat_s": 0.2, "fake": SMALL_FAKE})
    conf.chmod(0o644)
    log_out, log_err = open(base / "daemon.out", "w"), open(base / "daemon.err", "w")
    proc = subprocess.Popen([*as_user, python, "-m", "sssi_capture.cli", "serve", "--config", str(conf),
                             "--camera", camera], stdout=log_out, stderr=log_err, env=env, cwd=base,
                            umask=0o027)  # the unit's UMask=
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        log_out.close()
        log_err.close()


def _logs(base: Path) -> str:
    return "\n".join(f"--- {n}:\n" + (base / n).read_text(errors="replace")
                     for n in ("daemon.out", "daemon.err") if (base / n).exists())


def _wait_ready(listener: socket.socket, proc: subprocess.Popen, base: Path, timeout_s: float = 90.0):
    """The READY=1 notification (systemd's default TimeoutStartSec is 90 s)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = _recv_notify(listener, 0.5)
        if got is not None and got[0].get("READY") == "1":
            return got
        assert proc.poll() is None, f"the daemon exited ({proc.returncode}) before READY=1\n{_logs(base)}"
    raise AssertionError(f"no READY=1 within {timeout_s} s\n{_logs(base)}")


def _stop(listener: socket.socket, proc: subprocess.Popen, base: Path) -> dict[str, str]:
    proc.send_signal(signal.SIGTERM)
    got = _recv_notify(listener, 30)
    assert proc.wait(timeout=30) == 0, _logs(base)
    assert got is not None, f"no notification after SIGTERM\n{_logs(base)}"
    return got[0]


@pytest.mark.slow
def test_service_mode_notifies_ready_after_binding_and_shares_sockets_with_the_group(tmp_path):
    """As the service (systemd set $RUNTIME_DIRECTORY): sockets 0660 and endpoints.json 0640 in it,
    READY=1 once the camera is open and the sockets are bound, STOPPING=1 on SIGTERM."""
    base = Path(tempfile.mkdtemp(prefix="sssi-s-", dir="/tmp"))  # ipc paths must be short
    try:
        rt = base / "rt"
        rt.mkdir(mode=0o750)
        listener = _listen(str(base / "notify"))
        env = _base_env(RUNTIME_DIRECTORY=str(rt), NOTIFY_SOCKET=str(base / "notify"))
        with _daemon(sys.executable, base, env) as proc:
            fields, pid, _uid = _wait_ready(listener, proc, base)
            assert pid == proc.pid  # from the main process, as NotifyAccess=main wants
            assert fields["STATUS"].startswith("camera fake open") and str(rt / "cmd.sock") in fields["STATUS"]
            ready = json.loads((rt / "endpoints.json").read_text())  # written before READY=1
            assert ready["command"] == f"ipc://{rt}/cmd.sock" and ready["events"] == f"ipc://{rt}/events.sock"
            assert _mode(rt / "cmd.sock") == 0o660 and _mode(rt / "events.sock") == 0o660
            assert _mode(rt / "endpoints.json") == 0o640
            assert _mode(rt) == 0o750  # systemd's, left alone
            with client_mod.Client(ready["command"], ready["events"], timeout_s=5) as c:
                assert c.call("status")["camera_open"] is True
            assert _stop(listener, proc, base).get("STOPPING") == "1"
            assert not (rt / "endpoints.json").exists()
        # A camera that is not there: READY=1 all the same (the daemon serves and says why), STATUS tells.
        with _daemon(sys.executable, base, env, camera="v4l2:/dev/sssi-no-such-video") as proc:
            fields, _pid, _uid = _wait_ready(listener, proc, base)
            assert fields["STATUS"].startswith("camera v4l2:/dev/sssi-no-such-video unavailable: "), fields
            _stop(listener, proc, base)
        listener.close()
    finally:
        shutil.rmtree(base, ignore_errors=True)


@pytest.mark.slow
def test_started_by_hand_stays_private_and_clients_prefer_it_to_the_service(tmp_path, monkeypatch):
    base = Path(tempfile.mkdtemp(prefix="sssi-h-", dir="/tmp"))
    try:
        xdg = base / "xdg"
        xdg.mkdir(mode=0o700)
        system = base / "system"  # stands for the service's /run/sssi-capture
        system.mkdir()
        service_ep = {"command": f"ipc://{system}/cmd.sock", "events": f"ipc://{system}/events.sock", "pid": 1}
        (system / "endpoints.json").write_text(json.dumps(service_ep))
        monkeypatch.setattr(client_mod, "SYSTEM_RUNTIME_DIR", system)
        for k in ("SSSI_BIND", "SSSI_EVENTS", "SSSI_RUNTIME_DIR", "RUNTIME_DIRECTORY"):
            monkeypatch.delenv(k, raising=False)
        monkeypatch.setenv("XDG_RUNTIME_DIR", str(xdg))
        mine = xdg / f"sssi-capture-{os.getuid()}"
        # No daemon of mine: the service's endpoints, without any variable saying where.
        assert client_mod.discover() == (service_ep["command"], service_ep["events"])
        with _daemon(sys.executable, base, _base_env(XDG_RUNTIME_DIR=str(xdg))) as proc:
            deadline = time.monotonic() + 90
            while not (mine / "endpoints.json").exists():
                assert proc.poll() is None and time.monotonic() < deadline, _logs(base)
                time.sleep(0.1)
            assert _mode(mine) == 0o700 and _mode(mine / "endpoints.json") == 0o600
            assert _mode(mine / "cmd.sock") == 0o600 and _mode(mine / "events.sock") == 0o600
            cmd, ev = client_mod.discover()
            assert (cmd, ev) == (f"ipc://{mine}/cmd.sock", f"ipc://{mine}/events.sock")  # mine first
            with client_mod.Client(timeout_s=5) as c:
                assert c.call("ping")["pong"] is True
            # A killed daemon leaves its endpoints.json behind: not taken for a running one.
            proc.kill()
            proc.wait(timeout=30)
            assert (mine / "endpoints.json").exists()
            assert client_mod.discover() == (service_ep["command"], service_ep["events"])
            # An explicit SSSI_RUNTIME_DIR is the only place looked at.
            monkeypatch.setenv("SSSI_RUNTIME_DIR", str(base / "elsewhere"))
            assert client_mod.discover() == (f"ipc://{base}/elsewhere/cmd.sock", f"ipc://{base}/elsewhere/events.sock")
    finally:
        shutil.rmtree(base, ignore_errors=True)


# ---------------------------------------------------------------------- as root: users and a group
def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, **kw)


def _as(user: str) -> list[str]:
    pw = pwd.getpwnam(user)
    return ["setpriv", f"--reuid={pw.pw_uid}", f"--regid={pw.pw_gid}", "--init-groups", "--no-new-privs", "--"]


@pytest.fixture
def accounts():
    """The service user (with its own group, as `useradd --user-group` in the README), a member of that
    group (`usermod -aG`) and a non-member; all removed afterwards, whatever happened."""
    if os.geteuid() != 0:
        require_or_skip("creating users and a group needs root")
    for tool in ("useradd", "usermod", "userdel", "groupdel", "setpriv"):
        if not shutil.which(tool):
            require_or_skip(f"{tool} is not installed")
    tag = secrets.token_hex(4)
    svc, member, other = f"sssit{tag}", f"sssit{tag}m", f"sssit{tag}n"
    made: list[str] = []
    try:
        for name, opts in ((svc, ["--user-group"]), (member, []), (other, [])):
            r = _run(["useradd", "--system", *opts, "--home-dir", "/nonexistent", "--no-create-home",
                      "--shell", "/usr/sbin/nologin", name])
            assert r.returncode == 0, r.stderr
            made.append(name)
        r = _run(["usermod", "-aG", svc, member])
        assert r.returncode == 0, r.stderr
        yield svc, member, other
    finally:
        for name in reversed(made):
            _run(["userdel", "--force", name])
        if _run(["getent", "group", svc]).returncode == 0:
            _run(["groupdel", svc])


_PROBE = "import sssi_capture.cli, sssi_capture.service.client, zmq"


def _python_for(user: str, base: Path) -> str:
    """A Python that `user` can run with this project importable: this one if it can (a venv made
    from a system Python), else a venv made from the system's Python of the same version whose
    site-packages chain to this project's (pyenv keeps its Python under /root, mode 0700)."""
    r = _run([*_as(user), sys.executable, "-c", _PROBE], cwd=base)
    if r.returncode == 0:
        return sys.executable
    import site
    import sysconfig

    ver = f"{sys.version_info.major}.{sys.version_info.minor}"
    tried = [f"{sys.executable}: {r.stderr.strip()[-200:]}"]
    for cand in (f"/usr/bin/python{ver}", f"/usr/local/bin/python{ver}"):
        if not os.access(cand, os.X_OK):
            continue
        bridge = base / f"py{ver}"
        r = _run([cand, "-m", "venv", "--without-pip", str(bridge)])
        if r.returncode != 0:
            tried.append(f"{cand} -m venv: {r.stderr.strip()[-200:]}")
            continue
        purelib = Path(_run([str(bridge / "bin/python"), "-c", "import sysconfig; print(sysconfig.get_paths()"
                             "['purelib'])"]).stdout.strip())
        dirs = [*site.getsitepackages(), sysconfig.get_paths()["purelib"]]
        (purelib / "sssi-project.pth").write_text(
            "import site; " + "; ".join(f"site.addsitedir({d!r})" for d in dict.fromkeys(dirs)) + "\n")
        py = str(bridge / "bin" / "python")
        r = _run([*_as(user), py, "-c", _PROBE], cwd=base)
        if r.returncode == 0:
            return py
        tried.append(f"{py}: {r.stderr.strip()[-300:]}")
    pytest.fail(f"no Python that user {user} may run with this project importable (is {ROOT} readable by "
                f"other users?): {tried}", pytrace=False)


_CLIENT = r"""
import errno, json, socket, sys, time
from pathlib import Path
from sssi_capture.service import client
client.SYSTEM_RUNTIME_DIR = Path(sys.argv[1])
out = {}
cmd, ev = client.discover()
out["discovered"] = [cmd, ev]
if len(sys.argv) > 2:
    cmd, ev = sys.argv[2], sys.argv[3]
for name, ep in (("cmd", cmd), ("events", ev)):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.connect(ep[len("ipc://"):])
        out[name + "_connect"] = "ok"
    except OSError as e:
        out[name + "_connect"] = errno.errorcode.get(e.errno, str(e.errno))
    finally:
        s.close()
t0 = time.monotonic()
try:
    with client.Client(cmd, ev, timeout_s=1.0) as c:
        out["ping"] = c.call("ping")["pong"]
        out["state"] = c.call("status")["state"]
        out["heartbeat"] = c.wait_subscribed(3.0)
except client.DaemonError as e:
    out["error"] = e.code
out["elapsed_s"] = round(time.monotonic() - t0, 2)
print(json.dumps(out))
"""


@pytest.mark.slow
def test_daemon_as_unprivileged_service_user_reachable_by_group_members_only(accounts):
    svc, member, other = accounts
    pw = pwd.getpwnam(svc)
    base = Path(tempfile.mkdtemp(prefix="sssi-u-", dir="/tmp"))
    proc = None
    try:
        base.chmod(0o755)  # like / and /run: anyone may pass
        python = _python_for(svc, base)
        # As systemd makes RuntimeDirectory= and StateDirectory= for User=/Group= with mode 0750.
        rt, state = base / "rt", base / "out"
        for d in (rt, state):
            d.mkdir()
            os.chown(d, pw.pw_uid, pw.pw_gid)
            d.chmod(0o750)
        notify = f"@sssi-test-{secrets.token_hex(6)}"
        listener = _listen(notify)
        script = base / "client.py"
        script.write_text(_CLIENT)
        script.chmod(0o644)
        env = _base_env(RUNTIME_DIRECTORY=str(rt), NOTIFY_SOCKET=notify)
        with _daemon(python, base, env, as_user=_as(svc)) as proc:
            fields, pid, uid = _wait_ready(listener, proc, base)
            assert (pid, uid) == (proc.pid, pw.pw_uid) and fields["STATUS"].startswith("camera fake open")
            for sock in ("cmd.sock", "events.sock"):
                st = os.stat(rt / sock)
                assert (stat.S_IMODE(st.st_mode), st.st_uid, st.st_gid) == (0o660, pw.pw_uid, pw.pw_gid), sock
            ready = json.loads((rt / "endpoints.json").read_text())

            def client_as(user, *endpoints):
                r = _run([*_as(user), python, str(script), str(rt), *endpoints], cwd=base, env=_base_env())
                assert r.returncode == 0, f"client as {user}: {r.stderr}"
                return json.loads(r.stdout.splitlines()[-1])

            # A member finds the service with no variable set (endpoints.json readable by the group) and talks to it.
            got = client_as(member)
            assert got["discovered"] == [ready["command"], ready["events"]], got
            assert got["cmd_connect"] == got["events_connect"] == "ok", got
            assert got.get("ping") is True and got["state"] == "idle" and got["heartbeat"] is True, got
            # Anyone else is refused by the file system: cannot even look into the directory, and a client
            # told the endpoints gets no answer (ZeroMQ retries a refused ipc connect quietly) within its timeout.
            got = client_as(other, ready["command"], ready["events"])
            assert got["discovered"][0] != ready["command"], got
            assert got["cmd_connect"] == got["events_connect"] == errno.errorcode[errno.EACCES], got
            assert got.get("error") == "timeout" and "ping" not in got and got["elapsed_s"] < 5, got
            assert proc.poll() is None, _logs(base)
            assert _stop(listener, proc, base).get("STOPPING") == "1"
            assert not (rt / "endpoints.json").exists()
        listener.close()
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        shutil.rmtree(base, ignore_errors=True)
