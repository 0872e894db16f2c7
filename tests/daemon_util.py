"""Start a real ``sssi serve`` process on private ipc:// endpoints, for tests and benchmarks."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from sssi_capture.service.client import Client


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return json.dumps(str(value))


def write_toml(path: Path, cfg: dict) -> None:
    lines = []

    def emit(table: str, d: dict) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if table:
            lines.append(f"[{table}]")
        lines.extend(f"{k} = {_toml(v)}" for k, v in scalars.items())
        for k, v in d.items():
            if isinstance(v, dict):
                emit(f"{table}.{k}" if table else k, v)

    emit("", cfg)
    path.write_text("\n".join(lines) + "\n")


SMALL_FAKE = {"sim": {"width": 320, "height": 240, "sprite": True, "exposure_s": 0.01, "interval_s": 0.02},
              "realtime": True}


@contextmanager
def running_daemon(tmp: Path, config: dict | None = None, camera: str = "fake", extra_args=()):
    tmp = Path(tmp)
    tmp.mkdir(parents=True, exist_ok=True)
    rt = Path(tempfile.mkdtemp(prefix="sssi-t-", dir="/tmp"))  # ipc paths must be short
    cfg = {"output_dir": str(tmp / "out"), "runtime_dir": str(rt), "heartbeat_s": 0.2, "preview_interval_s": 0.2,
           "fake": SMALL_FAKE, **(config or {})}
    conf = tmp / "sssi.toml"
    write_toml(conf, cfg)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "sssi_capture.cli", "serve", "--config", str(conf), "--camera",
                             camera, *extra_args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    # The daemon's log is read as it comes (a full pipe would block the daemon) and kept for tests.
    proc.log = []

    def read_log():
        for ln in proc.stderr:
            proc.log.append(ln)

    reader = threading.Thread(target=read_log, name="test-daemon-log", daemon=True)
    reader.start()
    try:
        line = proc.stdout.readline()
        if not line:
            proc.wait(timeout=30)
            reader.join(timeout=5)
            raise RuntimeError("daemon did not start: " + "".join(proc.log))
        ready = json.loads(line)
        client = Client(ready["command"], ready["events"], timeout_s=5)
        try:
            yield proc, ready, client
        finally:
            client.close()
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        reader.join(timeout=5)
        proc.stdout.close()
        proc.stderr.close()


def start_exposure(client: Client, **args) -> str:
    """Ask for an exposure once the event subscription is live (so no event is missed); its id."""
    client.wait_subscribed()
    rep, _ = client.call_raw("expose", args)
    assert rep["ok"], rep
    return rep["id"]


def wait_for_log(proc, text: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not any(text in ln for ln in proc.log):
        if time.monotonic() > deadline:
            raise TimeoutError(f"daemon never logged {text!r}; log: {''.join(proc.log)[-2000:]}")
        time.sleep(0.02)


def collect_until(client: Client, msg_id_or_name, kinds_end=("result_ready", "error"), timeout_s=30.0):
    """All events of one exposure until it ends (result_ready, or a fatal error)."""
    events = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for ev, blob in client.events(timeout_s=0.3):
            if ev.get("id") != msg_id_or_name:
                continue
            events.append((ev, blob))
            if ev["type"] in kinds_end and (ev["type"] != "error" or ev.get("final")):
                return events
    raise TimeoutError(f"exposure did not finish; got {[e['type'] for e, _ in events]}")
