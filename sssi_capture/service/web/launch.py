"""The daemon's half of the live-view page: bind, token, start and watch the web process.

Nothing here imports the web stack, so the daemon starts as fast as before and says which
package is missing when the ``web`` extra is not installed.
"""
from __future__ import annotations

import importlib.util
import ipaddress
import json
import logging
import os
import secrets
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

from ...install import extra_install
from .models import WebConfig

log = logging.getLogger("sssi.web")

_NEEDS = ("starlette", "uvicorn", "websockets")
_START_TIMEOUT_S = 30.0
_RESTART_EVERY_S = 5.0
_SNDBUF_BYTES = 128 * 1024


class WebUnavailable(ValueError):
    """The page cannot be served (missing package, busy port); the message says what to do."""


def lan_addresses() -> list[str]:
    """This machine's IPv4 addresses other than loopback (Linux; read from the interfaces, no traffic)."""
    found: list[str] = []
    try:
        import fcntl
        import struct

        names = [name for _i, name in socket.if_nameindex()]
    except (ImportError, OSError):
        return found
    for name in names:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            packed = fcntl.ioctl(s.fileno(), 0x8915, struct.pack("256s", name[:15].encode()))  # SIOCGIFADDR
            addr = socket.inet_ntoa(packed[20:24])
            if not ipaddress.ip_address(addr).is_loopback:
                found.append(addr)
        except OSError:
            pass
        finally:
            s.close()
    return found


def _url_host(host: str) -> str:
    ip = ipaddress.ip_address(host)
    if ip.is_unspecified:  # all interfaces: the address a phone on the same network would use
        lan = lan_addresses()
        host = lan[0] if lan else socket.gethostname()
        return host
    return f"[{host}]" if ip.version == 6 else host


class WebSide:
    """Binds ``settings.http``, then runs ``python -m sssi_capture.service.web`` on that socket.

    ``url`` is the page's address with the token (``/?token=...``: opening it sets the cookie);
    ``page_url`` is the same without it, for logs.
    """

    def __init__(self, settings):
        from ..config import http_is_loopback, parse_http_address

        missing = [m for m in _NEEDS if importlib.util.find_spec(m) is None]
        if missing:
            raise WebUnavailable(f"--http needs {', '.join(missing)}: {extra_install('web')}")
        self.s = settings
        host, port = parse_http_address(settings.http)
        self.loopback = http_is_loopback(host)
        configured = settings.http_token.get_secret_value() if settings.http_token is not None else None
        self.token = configured or secrets.token_urlsafe(24)
        self.token_generated = configured is None
        family = socket.AF_INET6 if ipaddress.ip_address(host).version == 6 else socket.AF_INET
        try:
            self.sock = socket.create_server((host, port), family=family, backlog=128)
        except OSError as e:
            raise WebUnavailable(f"http {settings.http}: cannot listen there: {e.strerror or e}; choose another port "
                                 "(e.g. --http 127.0.0.1:8081) or stop what uses it") from None
        self.sock.set_inheritable(True)
        # Connections inherit this: a few previews' worth in the kernel, so a page that stops reading
        # is noticed (its sends block, then it is dropped) within seconds, not after megabytes.
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SNDBUF_BYTES)
        self.port = self.sock.getsockname()[1]
        self.page_url = f"http://{_url_host(host)}:{self.port}/"
        self.url = f"{self.page_url}?token={self.token}"
        self.proc: subprocess.Popen | None = None
        self._started_at = 0.0
        self._stopping = False

    def _config(self) -> WebConfig:
        return WebConfig(command=self.s.bind, events=self.s.events, output_dir=str(Path(self.s.output_dir).resolve()),
                         token=self.token, fd=self.sock.fileno(), page_url=self.page_url,
                         cookie_name=f"sssi_token_{self.port}",
                         # a made-up token dies with this daemon; a configured one may be remembered
                         cookie_max_age_s=None if self.token_generated else 30 * 24 * 3600,
                         log_level=self.s.log_level, version=_version())

    def start(self) -> None:
        """Start the web process and wait until it serves (its one line on stdout)."""
        self._started_at = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-m", "sssi_capture.service.web"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, pass_fds=(self.sock.fileno(),), close_fds=True)
        self.proc.stdin.write(self._config().model_dump_json().encode() + b"\n")
        self.proc.stdin.flush()
        deadline = time.monotonic() + _START_TIMEOUT_S
        line = b""
        while time.monotonic() < deadline:
            ready, _, _ = select.select([self.proc.stdout], [], [], 0.1)
            if ready:
                line = self.proc.stdout.readline()
                break
            if self.proc.poll() is not None:
                break
        self.proc.stdout.close()
        try:
            ok = json.loads(line).get("event") == "web_ready"
        except ValueError:
            ok = False
        if not ok:
            self._kill()
            raise WebUnavailable(f"the live-view page's process did not start (exit {self.proc.returncode}); its "
                                 "error is in the log above")
        log.info("live view started", extra={"fields": {"http": self.page_url, "pid": self.proc.pid}})

    def announce(self) -> None:
        """The link as a QR code on stderr, when stderr is a terminal (for a phone's camera)."""
        if not sys.stderr.isatty():
            return
        try:
            import qrcode
        except ImportError:
            print(f"live view: {self.url}", file=sys.stderr)
            return
        qr = qrcode.QRCode(border=2, error_correction=qrcode.constants.ERROR_CORRECT_L)
        qr.add_data(self.url)
        qr.print_ascii(out=sys.stderr, invert=True)
        print(f"live view: {self.url}" + ("  (this machine only)" if self.loopback else ""), file=sys.stderr)
        sys.stderr.flush()

    def check(self) -> None:
        """Called now and then by the daemon: a web process that died is started again."""
        if self._stopping or self.proc is None or self.proc.poll() is None:
            return
        if time.monotonic() - self._started_at < _RESTART_EVERY_S:
            return
        log.warning("the live-view page's process ended; starting it again",
                    extra={"fields": {"returncode": self.proc.returncode}})
        self._close_stdin()
        try:
            self.start()
        except WebUnavailable as e:
            log.error(str(e))

    def _close_stdin(self) -> None:
        if self.proc is not None and self.proc.stdin is not None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass

    def _kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)

    def stop(self, timeout_s: float = 5.0) -> None:
        """End of stdin tells the web process to finish (browsers get the last events), then it is ended."""
        self._stopping = True
        self._close_stdin()
        if self.proc is not None:
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=2)
                except subprocess.TimeoutExpired:
                    self._kill()
        self.sock.close()


def _version() -> str:
    from ... import __version__

    return __version__


if os.name != "posix":  # pass_fds and the stdin-as-lifeline design are POSIX
    raise ImportError("the live-view page needs a POSIX system")
