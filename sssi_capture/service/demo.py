"""``sssi demo``: the whole product once, on the simulated camera.

Starts a real daemon process, waits for its ready line, takes one exposure through the
client (with a progress bar), prints where the result went, and shuts the daemon down.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from .client import Client, DaemonError


def run_demo(a) -> int:
    out = Path(a.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    rt = Path(tempfile.mkdtemp(prefix="sssi-demo-"))
    cmd_ep, ev_ep = f"ipc://{rt}/cmd.sock", f"ipc://{rt}/events.sock"
    env = {**os.environ, "SSSI_LOG_LEVEL": os.environ.get("SSSI_LOG_LEVEL", "warning")}  # keep the demo's screen calm
    proc = subprocess.Popen([sys.executable, "-m", "sssi_capture.cli", "serve", "--camera", "fake", "--bind", cmd_ep,
                             "--events", ev_ep, "--output-dir", str(out)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        if not line:
            print("sssi demo: error: the daemon did not start (see its log above)", file=sys.stderr)
            return 1
        ready = json.loads(line)
        print(f"sssi demo: daemon pid {ready['pid']} ready on {ready['command']}", file=sys.stderr)
        import argparse

        from .client import _expose, add_client_parsers

        # The request as `sssi expose --seconds N` would make it: through the client's own parser,
        # so that every flag it has (and any added later) takes its default here too.
        parser = argparse.ArgumentParser(prog="sssi")
        add_client_parsers(parser.add_subparsers(), func=None)
        args = parser.parse_args(["expose", "--seconds", str(a.seconds)])
        args.quiet = getattr(a, "quiet", False)
        with Client(cmd_ep, ev_ep, timeout_s=10) as c:
            rc = _expose(c, args)
            c.call("shutdown")
        proc.wait(timeout=30)
        return rc
    except DaemonError as e:
        print(f"sssi demo: error: {e.message}", file=sys.stderr)
        return 1
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=30)
        shutil.rmtree(rt, ignore_errors=True)  # the demo daemon's sockets
