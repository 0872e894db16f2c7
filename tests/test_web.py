"""The live-view page (sssi_capture/service/web/): a real daemon with --http, its real web
process, and a real browser (Debian's chromium and chromedriver, driven by selenium)."""
from __future__ import annotations

import http.client
import http.server
import json
import math
import os
import pty
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import urlsplit

import pytest

from conftest import require_or_skip
from daemon_util import running_daemon, wait_for_log, write_toml

import importlib.util

_missing = [m for m in ("starlette", "uvicorn", "websockets") if importlib.util.find_spec(m) is None]
if _missing:
    require_or_skip(f"the web extra is not installed ({', '.join(_missing)}): pip install -e '.[test]'")
import websockets.sync.client as ws_client  # noqa: E402
from websockets.exceptions import ConnectionClosed, InvalidStatus  # noqa: E402

pytestmark = pytest.mark.slow

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
CHROME_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--window-size=1280,1000"]


# ---------------------------------------------------------------------- helpers
class Web:
    """A running daemon with the page: its link (with token), base address, token and cookie name."""

    def __init__(self, proc, ready, client):
        self.proc, self.ready, self.c = proc, ready, client
        self.url = ready["http"]
        parts = urlsplit(self.url)
        self.host, self.port = parts.hostname, parts.port
        self.base = f"http://{parts.netloc}"
        self.token = parts.query.removeprefix("token=")
        self.cookie = f"sssi_token_{self.port}={self.token}"
        self.out = Path(ready["output_dir"])

    def request(self, method: str, path: str, headers: dict | None = None, body: bytes | str | None = None):
        """A raw request (the path is sent exactly as given, nothing normalised)."""
        conn = http.client.HTTPConnection(self.host, self.port, timeout=10)
        try:
            conn.request(method, path, body=body, headers=headers or {})
            r = conn.getresponse()
            return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
        finally:
            conn.close()

    def api(self, method: str, path: str, body=None, origin: str | None = "self", cookie: bool = True,
            bearer: str | None = None, ctype: str = "application/json"):
        h = {}
        if cookie:
            h["Cookie"] = self.cookie
        if bearer is not None:
            h["Authorization"] = f"Bearer {bearer}"
        if origin is not None:
            h["Origin"] = self.base if origin == "self" else origin
        if body is not None:
            h["Content-Type"] = ctype
            body = body if isinstance(body, (bytes, str)) else json.dumps(body)
        status, _headers, raw = self.request(method, path, h, body)
        try:
            return status, json.loads(raw)
        except ValueError:
            return status, raw

    def state(self) -> dict:
        status, st = self.api("GET", "/api/state")
        assert status == 200, st
        return st


@contextmanager
def web_daemon(tmp_path, config: dict | None = None, **kw):
    cfg = {"http": "127.0.0.1:0", **(config or {})}
    with running_daemon(tmp_path, config=cfg, **kw) as (proc, ready, c):
        yield Web(proc, ready, c)


@pytest.fixture
def browsers(tmp_path):
    """``make()`` opens a fresh headless chromium (its own profile under tmp_path); all are closed after."""
    if not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)):
        require_or_skip("Debian's chromium and chromium-driver are not installed: apt-get install chromium chromium-driver")
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        require_or_skip("selenium is not installed: pip install -e '.[test]'")
    made = []

    def make():
        o = webdriver.ChromeOptions()
        o.binary_location = CHROMIUM
        for f in CHROME_FLAGS:
            o.add_argument(f)
        o.add_argument(f"--user-data-dir={tmp_path / f'chrome-profile-{len(made)}'}")
        d = webdriver.Chrome(service=Service(CHROMEDRIVER), options=o)
        d.set_script_timeout(20)
        made.append(d)
        return d

    yield make
    for d in made:
        try:
            d.quit()
        except Exception:
            pass


def wait_js(d, expr: str, timeout_s: float = 30.0, what: str | None = None):
    """Polls ``return (expr)`` in the page until it is truthy; returns its value."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = d.execute_script(f"return ({expr});")
        if last:
            return last
        time.sleep(0.05)
    view = d.execute_script("return JSON.stringify({url: location.href, state: window.sssiView && sssiView.state, "
                            "previews: window.sssiView && sssiView.previews.length, "
                            "message: (document.getElementById('message') || {}).textContent})")
    view += " frames " + str(d.execute_script("return window.sssiView && [sssiView.frames.length, "
                                             "sssiView.frames.slice(-3).map(f => f.seq), sssiView.jsErrors]"))
    raise AssertionError(f"page never showed {what or expr} within {timeout_s} s (last {last!r}; {view})")


def open_page(d, web: Web) -> None:
    d.get(web.url)
    assert urlsplit(d.current_url).path == "/" and "token=" not in d.current_url  # the token left the address bar
    wait_js(d, "window.sssiView && sssiView.wsOpen && sssiView.hello >= 1 && "
               "document.getElementById('state').textContent === 'idle'", what="an idle daemon")


def click(d, element_id: str) -> None:
    d.find_element("id", element_id).click()


def fill(d, element_id: str, value) -> None:
    el = d.find_element("id", element_id)
    if el.tag_name == "select":
        from selenium.webdriver.support.ui import Select

        Select(el).select_by_value(str(value))
    else:
        el.clear()
        el.send_keys(str(value))


def previews_while_exposing(d) -> list[dict]:
    return d.execute_script("return sssiView.previews.filter(p => p.state === 'exposing');")


def fetch_in_page(d, path: str) -> dict:
    """The page's own fetch (its cookie, its origin): status, length and the first bytes."""
    return d.execute_async_script("""
        const done = arguments[arguments.length - 1];
        fetch(arguments[0]).then(async r => {
            const b = new Uint8Array(await r.arrayBuffer());
            done({status: r.status, length: b.length, head: Array.from(b.slice(0, 4))});
        }).catch(e => done({error: String(e)}));""", path)


# ---------------------------------------------------------------------- the page drives the camera
def test_the_page_runs_an_exposure_shows_it_grow_links_the_result_and_aborts_another(tmp_path, browsers):
    with web_daemon(tmp_path) as web:
        d = browsers()
        open_page(d, web)
        fill(d, "length", 3)  # seconds: 150 frames of the simulated camera at 50 fps
        fill(d, "length-unit", "total_s")
        fill(d, "name", "from_page")
        click(d, "start")
        wait_js(d, "document.getElementById('state').textContent === 'exposing' && "
                   "document.getElementById('start').disabled", what="the exposure started from the page")
        # The picture changes while the frames come in: several previews, different pictures.
        wait_js(d, "new Set(sssiView.previews.filter(p => p.state === 'exposing').map(p => p.mean.toFixed(3))).size >= 3",
                what="three different pictures during the exposure")
        shown = previews_while_exposing(d)
        assert len({p["seq"] for p in shown}) >= 3
        assert d.execute_script("return document.getElementById('live').width") > 0
        lit = d.execute_script("const c = document.getElementById('histogram');"
                               "return c.getContext('2d').getImageData(0, 0, c.width, c.height).data"
                               ".filter((v, i) => i % 4 === 3 && v > 0).length / (c.width * c.height);")
        assert 0.05 < lit < 0.95  # the histogram is drawn, and is not a solid block
        # The frame reports and their plot.
        wait_js(d, "document.querySelectorAll('#reports tbody tr').length >= 5", what="frame reports")
        assert "accepted" in d.find_element("css selector", "#reports tbody tr td:nth-child(3)").text
        # No star field: no star-quality columns.
        assert d.execute_script("return Array.from(document.querySelectorAll('#reports .star'))"
                                ".every(el => getComputedStyle(el).display === 'none')")
        assert not d.execute_script("return document.getElementById('bar').classList.contains('live')")
        # Then the result, with its links; the TIFF comes down through the page's own session.
        href = wait_js(d, "(document.querySelector('#result[data-name=\"from_page\"] a[data-file=\"tiff\"]') || {}).href",
                       timeout_s=60, what="the result's TIFF link")
        assert urlsplit(href).path == "/files/from_page.tiff"
        got = fetch_in_page(d, "/files/from_page.tiff")
        assert got["status"] == 200 and got["head"] == [0x49, 0x49, 0x2A, 0x00]  # little-endian TIFF
        assert got["length"] == (web.out / "from_page.tiff").stat().st_size
        assert fetch_in_page(d, "/files/from_page.json")["status"] == 200
        res, _ = web.c.result("from_page")
        assert res["partial"] is False
        title = d.find_element("id", "result-title").text
        assert f"{res['summary']['frames_accepted']} of {res['summary']['frames_seen']} frames" in title
        assert d.execute_script("return sssiView.frames.length") == res["summary"]["frames_seen"]
        n = res["summary"]["frames_seen"]
        # Each report has the shift as x and y (the plot's trajectory), its length the shift.
        xy = d.execute_script("return sssiView.frames.map(f => [f.shift_xy_px, f.shift_px]);")
        assert all(abs(math.hypot(*v) - s) < 1e-3 for v, s in xy) and max(s for _v, s in xy) > 1.0
        assert {"exposing", "closing", "writing", "idle"} <= set(d.execute_script("return sssiView.statesSeen;"))
        wait_js(d, f"document.getElementById('frames').textContent.startsWith('{n} ') && "
                   f"document.querySelectorAll('#reports tbody tr')[0].firstChild.textContent === '{n - 1}'",
                what="the progress and the last frame's report")
        wait_js(d, "document.querySelector('#results li[data-name=\"from_page\"]')", what="the earlier-results list")

        # A second, long exposure, aborted from the page: its partial result appears.
        fill(d, "length-unit", "n_frames")
        fill(d, "length", 5000)
        fill(d, "name", "aborted_from_page")
        wait_js(d, "!document.getElementById('start').disabled", what="the start button enabled again")
        click(d, "start")
        wait_js(d, "sssiView.state === 'exposing' && sssiView.exposure.name === 'aborted_from_page' "
                   "&& sssiView.frames.length >= 3 && !document.getElementById('abort').disabled",
                what="the second exposure running, Abort offered")
        # Stop is a live session's end ("the complete result"): a fixed length stopped early is short
        # of what was asked (n_frames: partial), so it is not offered here; Abort says what it does.
        assert d.find_element("id", "stop").get_property("disabled")
        click(d, "abort")
        wait_js(d, "document.querySelector('#result[data-name=\"aborted_from_page\"]')", timeout_s=60,
                what="the aborted exposure's result")
        assert "partial (aborted)" in d.find_element("id", "result-title").text
        res2, _ = web.c.result("aborted_from_page")
        assert res2["stop_reason"] == "aborted" and 0 < res2["summary"]["frames_accepted"] < 5000
        wait_js(d, "document.getElementById('state').textContent === 'idle' && "
                   "!document.getElementById('start').disabled", what="idle on the page, Start offered again")
        shot = tmp_path / "live_view.png"
        assert d.save_screenshot(str(shot))
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 20_000


def test_the_page_runs_a_live_session_until_stopped_and_shows_star_quality(tmp_path, browsers):
    """"until stopped (live)" starts an exposure with no length; on a star field the frame table
    shows each frame's stars and FWHM; Stop (not Abort) ends it, and the result is complete."""
    fake = {"sim": {"width": 320, "height": 240, "stars": "bright", "bit_depth": 16, "exposure_s": 0.05,
                    "interval_s": 0.1, "star_drift_px_s": (5.0, 2.0)}, "realtime": True}
    with web_daemon(tmp_path, {"fake": fake}) as web:
        d = browsers()
        open_page(d, web)
        assert d.find_element("id", "stop").get_property("disabled")  # nothing to stop yet
        fill(d, "length-unit", "until_stopped")
        assert d.find_element("id", "length").get_property("disabled")
        fill(d, "blur_fill", "off")
        fill(d, "name", "night_from_page")
        click(d, "start")
        wait_js(d, "sssiView.state === 'exposing' && sssiView.frames.length >= 6 && "
                   "!document.getElementById('stop').disabled", what="a live session running, Stop offered")
        cells = wait_js(d, "document.getElementById('reports').classList.contains('stars') && "
                           "Array.from(document.querySelectorAll('#reports tbody tr')[0].querySelectorAll('td.star'))"
                           ".map(td => [td.textContent, getComputedStyle(td).display])", what="star quality")
        assert int(cells[0][0]) > 20 and float(cells[1][0]) > 2 and all(disp != "none" for _, disp in cells)
        # No end to count down to: the bar runs full and striped, the ETA says live.
        assert d.execute_script("const b = document.getElementById('bar'); "
                                "return b.classList.contains('live') && b.style.width === '100%'")
        assert d.find_element("id", "eta").text == "live"
        assert web.c.call("status")["state"] == "exposing"  # no frame count, no time: still going
        click(d, "stop")
        wait_js(d, "document.querySelector('#result[data-name=\"night_from_page\"]')", timeout_s=60,
                what="the live session's result")
        res, _ = web.c.result("night_from_page")
        assert res["partial"] is False and res["stop_reason"] == "complete"
        assert res["summary"]["frames_accepted"] >= 6
        assert "partial" not in d.find_element("id", "result-title").text
        wait_js(d, "sssiView.state === 'idle' && document.getElementById('stop').disabled", what="idle, Stop off")
        # Back to a length: the field is offered, and needed, again.
        fill(d, "length-unit", "n_frames")
        assert d.execute_script("const l = document.getElementById('length'); return !l.disabled && l.required")


def test_camera_settings_and_refusals_on_the_page(tmp_path, browsers):
    with web_daemon(tmp_path) as web:
        d = browsers()
        open_page(d, web)
        d.find_element("css selector", "#camera summary").click()
        wait_js(d, "document.querySelector('#camera-fields input[name=\"exposure_s\"]')", what="the camera's settings")
        d.execute_script("document.querySelector('#camera-fields input[name=\"exposure_s\"]').value = '0.005'")
        click(d, "camera-apply")
        wait_js(d, "document.getElementById('message').textContent.includes('exposure_s=0.005')",
                what="the setting confirmed")
        assert web.c.call("get_config")["settings"]["exposure_s"]["value"] == 0.005
        # A value out of the camera's range is refused on the page, naming the range; nothing changes.
        # (Seconds are text, read in words by the server: the browser no longer checks the range.)
        d.execute_script("document.querySelector('#camera-fields input[name=\"exposure_s\"]').value = '99'")
        click(d, "camera-apply")
        said = wait_js(d, "!document.getElementById('message').textContent.includes('camera set') && "
                          "document.getElementById('message').textContent", what="the refusal of 99 s")
        assert "exposure_s" in said and "10" in said, said
        assert web.c.call("get_config")["settings"]["exposure_s"]["value"] == 0.005
        # A refusal is shown as it was said, naming what to change.
        fill(d, "exposure_s", 0.05)
        fill(d, "interval_s", 0.02)
        click(d, "start")
        wait_js(d, "document.getElementById('message').textContent.includes('exposure_s must not exceed interval_s')",
                what="the refusal")
        assert web.c.call("status")["state"] == "idle"


def test_the_exposure_and_interval_are_taken_in_words_as_on_the_command_line(tmp_path, browsers):
    """The page's "Exposure per frame, s" was a number field: Chrome drops the letters and the
    slash as they are typed, so "10ms" went out as 10 s and "1/100" as 1100 s, and the camera was
    set to them. The page takes them as `sssi config set` does (1/100, 10ms, 0.01, 2"), and a
    word it cannot read is refused on the page, naming how to write it."""
    with web_daemon(tmp_path) as web:
        d = browsers()
        open_page(d, web)
        fill(d, "length-unit", "n_frames")
        fill(d, "length", 5)
        fill(d, "exposure_s", "10ms")
        fill(d, "interval_s", "1/40")
        fill(d, "name", "in_words")
        click(d, "start")
        got = wait_js(d, "sssiView.exposure && sssiView.exposure.name === 'in_words' && "
                         "[sssiView.exposure.exposure_s, sssiView.exposure.interval_s]", what="the exposure started")
        assert got == [pytest.approx(0.01), pytest.approx(0.025)], got
        wait_js(d, "document.querySelector('#result[data-name=\"in_words\"]')", timeout_s=60, what="its result")
        side = json.loads((web.out / "in_words.json").read_text())
        assert side["request"]["exposure_s"] == pytest.approx(0.01)
        fill(d, "exposure_s", "fast")
        fill(d, "name", "never")
        # The result can show a moment before the page hears the daemon is idle; a user clicks once the
        # button is enabled (a click on the disabled one did nothing, and the test waited for a refusal).
        wait_js(d, "!document.getElementById('start').disabled", what="the start button enabled again")
        click(d, "start")
        wait_js(d, "document.getElementById('message').textContent.includes('1/100')", what="the refusal")
        assert "exposure_s" in d.find_element("id", "message").text
        assert web.c.call("status")["state"] == "idle"
        assert not (web.out / "never.json").exists()


def test_the_cameras_seconds_are_taken_in_words_on_the_page(tmp_path, browsers):
    """The camera's exposure_s on the page was a number field too: "10ms" typed went out as 10 s,
    within the simulated camera's range (up to 10 s), and the camera was set to it."""
    with web_daemon(tmp_path) as web:
        d = browsers()
        open_page(d, web)
        d.find_element("css selector", "#camera summary").click()
        sel = '#camera-fields input[name="exposure_s"]'
        wait_js(d, f"document.querySelector('{sel}')", what="the camera's settings")
        _apply_camera_field(d, sel, "10ms")
        wait_js(d, "document.getElementById('message').textContent.includes('camera set')", what="the setting confirmed")
        assert web.c.call("get_config")["settings"]["exposure_s"]["value"] == pytest.approx(0.01)
        wait_js(d, f"document.querySelector('{sel}') && document.querySelector('{sel}').value === '1/100'",
                what="the field showing the camera's value, in words")
        _apply_camera_field(d, sel, "slow")
        wait_js(d, "document.getElementById('message').textContent.includes('1/100')", what="the refusal in words")
        assert web.c.call("get_config")["settings"]["exposure_s"]["value"] == pytest.approx(0.01)


def test_a_dslrs_shutter_speeds_are_listed_as_a_photographer_reads_them(tmp_path, browsers, monkeypatch):
    """The page listed a DSLR's shutter speeds as decimals (0.0012, 0.0025): its screen says 1/800,
    1/400. A real ``serve --camera gphoto`` on libgphoto2's virtual camera (speeds 0.0001s .. 1.0000s);
    choosing one sets it, and the field then shows it the same way."""
    try:
        import gphoto2  # noqa: F401
    except ImportError:
        require_or_skip("python-gphoto2 is not installed: pip install -e '.[test]'")
    import vcam
    from sssi_capture.sim.scene import Scene, SimConfig

    sc = Scene(SimConfig(width=320, height=240, color=True, n_frames=1, seed=5))
    vcam.VirtualCamFeeder(tmp_path / "vcam", [vcam.jpeg_bytes(sc.frame(0).pixels)])
    monkeypatch.setenv("VCAMERADIR", str(tmp_path / "vcam"))
    with web_daemon(tmp_path, camera="gphoto") as web:
        d = browsers()
        open_page(d, web)
        d.find_element("css selector", "#camera summary").click()
        sel = '#camera-fields select[name="exposure_s"]'
        wait_js(d, f"document.querySelector('{sel}')", what="the camera's shutter speeds")
        shown = d.execute_script(f"return Array.from(document.querySelector('{sel}').options).map(o => o.textContent)")
        assert shown == ["1/10000", "1/800", "1/400", "1/200", "1/100", "1/50", "1/20", "1/10", '1"'], shown
        assert d.execute_script(f"return document.querySelector('{sel}').value") == "1/100"  # the camera's 0.0100s
        from selenium.webdriver.support.ui import Select

        Select(d.find_element("css selector", sel)).select_by_visible_text("1/800")
        click(d, "camera-apply")
        wait_js(d, "document.getElementById('message').textContent.includes('exposure_s=1/800')",
                what="the setting confirmed in the same words")
        assert web.c.call("get_config")["native"]["shutterspeed"]["value"] == "0.0012s"
        wait_js(d, f"document.querySelector('{sel}') && document.querySelector('{sel}').value === '1/800'",
                what="the field showing the speed set")


def _apply_camera_field(d, sel: str, text: str) -> None:
    """Type ``text`` into the camera panel's field ``sel`` and press its apply button."""
    el = d.find_element("css selector", sel)
    el.clear()
    el.send_keys(text)
    click(d, "camera-apply")


def test_refusals_of_the_page_are_worded_as_the_daemons_settings_are(tmp_path):
    """A rule of the whole request came back as "body: exposure_s must not exceed interval_s" and
    an unknown name as "foo: unknown field", where the TOML settings say "unknown setting 'foo'"
    and a rule in its own words: one way for both."""
    with web_daemon(tmp_path) as web:
        status, j = web.api("POST", "/api/expose", {"n_frames": 3, "exposure_s": 0.05, "interval_s": 0.02})
        assert status == 400 and j["error"]["message"] == "exposure_s must not exceed interval_s", j
        status, j = web.api("POST", "/api/expose", {"n_frames": 3, "foo": 1})
        assert status == 400 and j["error"]["message"] == "unknown setting 'foo'", j
        status, j = web.api("POST", "/api/expose", {"n_frames": -3})
        assert status == 400 and j["error"]["message"].startswith("n_frames: "), j
        assert web.c.call("status")["state"] == "idle"


def test_a_page_left_open_across_a_daemon_restart_says_what_happened_and_then_clears_it(tmp_path, browsers):
    """The daemon stopped under an open page: it said "Failed to fetch" (the browser's words for a
    server that is gone); back, on the same port and token, it reconnected and showed idle, but
    still said "the daemon is not answering yet" from the first hello, until something else was said."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    cfg = {"http": f"127.0.0.1:{port}", "http_token": "restart-token-0123456789"}
    d = browsers()
    with web_daemon(tmp_path / "first", cfg) as web:
        open_page(d, web)
    down = wait_js(d, "!sssiView.wsOpen && document.getElementById('message').textContent",
                   what="a word that the daemon is gone")
    assert "Failed to fetch" not in down and "reconnect" in down, down
    with web_daemon(tmp_path / "second", cfg) as web:
        wait_js(d, "sssiView.wsOpen && sssiView.hello >= 2 && document.getElementById('state').textContent === 'idle'",
                what="the page back on the restarted daemon")
        wait_js(d, "!document.getElementById('message').textContent.includes('not answering')", timeout_s=10,
                what="the 'not answering' message cleared once the daemon answers")
        assert "Failed to fetch" not in d.find_element("id", "message").text


# ---------------------------------------------------------------------- several browsers
def test_two_browsers_see_the_same_live_state(tmp_path, browsers):
    with web_daemon(tmp_path) as web:
        a, b = browsers(), browsers()
        open_page(a, web)
        open_page(b, web)
        assert web.state()["browsers"] == 2
        web.c.expose(n_frames=120, name="watched_twice", wait=False)  # started by someone else entirely
        for d in (a, b):
            wait_js(d, "sssiView.exposure && sssiView.exposure.name === 'watched_twice' && "
                       "sssiView.previews.filter(p => p.state === 'exposing').length >= 2", what="the exposure live")
        for d in (a, b):
            wait_js(d, "document.querySelector('#result[data-name=\"watched_twice\"]')", timeout_s=60)
        res, _ = web.c.result("watched_twice")
        n = res["summary"]["frames_accepted"] + res["summary"]["frames_rejected"]  # reported (a busy camera may drop)
        assert n > 60
        for d in (a, b):  # the last reports may still be on their way (they are sent every 0.1 s)
            wait_js(d, f"sssiView.frames.length === {n} && sssiView.progress.frames === {n}", timeout_s=10,
                    what=f"all {n} frame reports")
        seen = [d.execute_script("return [sssiView.frames.map(f => f.seq), sssiView.progress, "
                                 "document.getElementById('result-title').textContent, sssiView.jsErrors]")
                for d in (a, b)]
        assert seen[0] == seen[1] and len(seen[0][0]) == n and seen[0][3] == []


def test_a_browser_closing_mid_exposure_is_dropped_and_the_others_go_on(tmp_path, browsers):
    with web_daemon(tmp_path) as web:
        a, b = browsers(), browsers()
        open_page(a, web)
        open_page(b, web)
        web.c.expose(total_s=4.0, name="one_left", wait=False)
        for d in (a, b):
            wait_js(d, "sssiView.previews.filter(p => p.state === 'exposing').length >= 2", what="previews")
        b.quit()  # the whole browser goes, mid-exposure
        wait_for_log(web.proc, '"msg": "browser closed"', timeout_s=10)
        at_close = len(previews_while_exposing(a))
        wait_js(a, f"sssiView.previews.filter(p => p.state === 'exposing').length >= {at_close + 3}",
                what="previews going on after the other browser closed")
        wait_js(a, "document.querySelector('#result[data-name=\"one_left\"]')", timeout_s=60)
        res, _ = web.c.result("one_left")
        assert res["partial"] is False and res["stop_reason"] == "complete"
        assert web.state()["browsers"] == 1


def _stalled_socket(web: Web) -> socket.socket:
    """A WebSocket that is opened (with the token) and then never read: its window closes at once."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect((web.host, web.port))
    s.sendall((f"GET /ws HTTP/1.1\r\nHost: {web.host}:{web.port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
               f"Origin: {web.base}\r\nCookie: {web.cookie}\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return s


def test_a_stalled_browser_is_dropped_without_slowing_the_others_or_the_stack(tmp_path, browsers):
    with web_daemon(tmp_path) as web:
        a = browsers()
        open_page(a, web)
        stalled = _stalled_socket(web)
        try:
            assert web.state()["browsers"] == 2
            web.c.expose(total_s=15.0, name="stall", wait=False)
            wait_for_log(web.proc, "(stalled)", timeout_s=30)
            assert web.state()["browsers"] == 1
            n = len(previews_while_exposing(a))
            wait_js(a, f"sssiView.previews.filter(p => p.state === 'exposing').length >= {n + 3}",
                    what="previews after the stalled one was dropped")
            wait_js(a, "document.querySelector('#result[data-name=\"stall\"]')", timeout_s=60)
        finally:
            stalled.close()
        res, _ = web.c.result("stall")
        assert res["partial"] is False
        s = res["summary"]
        assert s["dropped"]["ring"] == 0 and s["frames_accepted"] == s["frames_seen"]


# ---------------------------------------------------------------------- who may do what
def test_the_token_is_needed_everywhere_and_commands_only_come_from_the_page(tmp_path):
    with web_daemon(tmp_path) as web:
        # Page loads: none without the token; the link sets an HttpOnly cookie and drops the token from the address.
        status, _, body = web.request("GET", "/")
        assert status == 401 and b"open the link" in body
        status, _, body = web.request("GET", "/?token=not-the-token-at-all")
        assert status == 403 and b"not the daemon" in body
        status, headers, _ = web.request("GET", f"/?token={web.token}")
        assert status == 303 and headers["location"] == "/"
        cookie = headers["set-cookie"]
        assert cookie.startswith(web.cookie + ";") and "HttpOnly" in cookie and "samesite=lax" in cookie.lower()
        status, headers, body = web.request("GET", "/", {"Cookie": web.cookie})
        assert status == 200 and b"sssi live view" in body
        assert "script-src 'self'" in headers["content-security-policy"]
        for path in ("/static/app.js", "/api/state", "/api/results", "/api/config", "/files/x.tiff"):
            assert web.request("GET", path)[0] == 401, path
            assert web.request("GET", path, {"Cookie": f"sssi_token_{web.port}=wrong-token-0123456789"})[0] == 403
            assert web.request("GET", path, {"Authorization": "Bearer wrong-token-0123456789"})[0] == 403
        status, err = web.api("GET", "/api/state", cookie=False)
        assert err["error"]["code"] == "token_required" and "?token=" in err["error"]["message"]

        # Commands: the token, and from the page itself (or a script with the token in a header).
        start = {"n_frames": 400, "name": "refused"}
        assert web.api("POST", "/api/expose", start, cookie=False)[0] == 401
        status, err = web.api("POST", "/api/expose", start, origin="http://evil.example")
        assert status == 403 and err["error"]["code"] == "cross_origin"
        status, err = web.api("POST", "/api/expose", start, origin=f"http://127.0.0.1:{web.port + 1}")
        assert status == 403 and err["error"]["code"] == "cross_origin"  # another local server: same site, not us
        status, err = web.api("POST", "/api/expose", start, origin=None)
        assert status == 403 and err["error"]["code"] == "origin_required"
        status, err = web.api("POST", "/api/expose", json.dumps(start), ctype="text/plain")
        assert status == 415 and "application/json" in err["error"]["message"]
        status, err = web.api("GET", "/api/expose?n_frames=400")
        assert status == 405 and "GET never changes anything" in err["error"]["message"]
        status, err = web.api("POST", "/api/expose", {**start, "shutter": 1})
        assert status == 400 and "unknown setting 'shutter'" in err["error"]["message"]
        status, err = web.api("POST", "/api/expose", {"n_frames": 3, "total_s": 1.0})
        assert status == 400 and "exactly one of n_frames or total_s" in err["error"]["message"]
        # Stop, like Abort, is a command: the same gate, and an empty object only.
        assert web.api("POST", "/api/stop", {}, cookie=False)[0] == 401
        assert web.api("POST", "/api/stop", {}, origin="http://evil.example")[0] == 403
        status, err = web.api("POST", "/api/stop", {"now": True})
        assert status == 400 and "unknown setting 'now'" in err["error"]["message"]
        status, ok = web.api("POST", "/api/stop", {})
        assert status == 200 and ok["result"] == {"ending": False, "state": "idle"}
        st = web.c.call("status")
        assert st["state"] == "idle" and st["last_result"] is None and not (web.out / "refused.tiff").exists()

        # What is allowed: the page's own origin with the cookie, or the header without an Origin.
        status, ok = web.api("POST", "/api/expose", {"n_frames": 400, "name": "allowed"})
        assert status == 200 and ok["result"]["name"] == "allowed"
        status, err = web.api("POST", "/api/expose", {"n_frames": 4})
        assert status == 409 and err["error"]["code"] == "busy"
        deadline = time.monotonic() + 30
        while ((web.c.call("status").get("exposure") or {}).get("accepted") or 0) < 2:  # something to save
            assert time.monotonic() < deadline
            time.sleep(0.05)
        status, ok = web.api("POST", "/api/abort", {}, origin=None, cookie=False, bearer=web.token)
        assert status == 200 and ok["result"]["aborting"] is True
        deadline = time.monotonic() + 30
        while web.c.call("status")["state"] != "idle":
            assert time.monotonic() < deadline
            time.sleep(0.1)

        # The socket: the token and the page's origin too.
        wsurl = f"ws://{web.host}:{web.port}/ws"
        with pytest.raises(InvalidStatus) as e:
            ws_client.connect(wsurl, origin=web.base, open_timeout=5)
        assert e.value.response.status_code == 401
        with pytest.raises(InvalidStatus) as e:
            ws_client.connect(wsurl, origin="http://evil.example", additional_headers={"Cookie": web.cookie},
                              open_timeout=5)
        assert e.value.response.status_code == 403 and b"cross_origin" in e.value.response.body
        with ws_client.connect(wsurl, origin=web.base, additional_headers={"Cookie": web.cookie}, open_timeout=5) as ws:
            got = json.loads(ws.recv(timeout=5))
            assert got[0]["type"] == "hello"
            deadline = time.monotonic() + 10
            while not any((m.get("result") or {}).get("name") == "allowed" or m.get("name") == "allowed" and
                          m["type"] == "result" for m in got):  # in the hello, or just after it
                assert time.monotonic() < deadline, "the page never heard of the result"
                msg = ws.recv(timeout=5)
                got = json.loads(msg) if isinstance(msg, str) else []  # bytes: a preview's JPEG, as the page gets
            ws.send(json.dumps({"type": "expose", "n_frames": 3}))  # the socket takes no commands: closed
            with pytest.raises(ConnectionClosed):
                for _ in range(100):
                    ws.recv(timeout=5)
        assert web.c.call("status")["state"] == "idle"


class _AttackSite(http.server.BaseHTTPRequestHandler):
    """Another web site on this machine, in the same browser: it tries the camera."""

    target = ""

    def do_GET(self):
        page = f"""<!doctype html><title>attack</title><body>
<iframe name=sink></iframe>
<form id=f method=POST action="{self.target}/api/expose" enctype="text/plain" target=sink>
<input name='{{"n_frames": 400, "name": "csrf_form", "x": "' value='"}}'></form>
<script>
window.tried = [];
fetch("{self.target}/api/expose", {{method: "POST", mode: "no-cors", credentials: "include",
  headers: {{"Content-Type": "text/plain"}}, body: JSON.stringify({{n_frames: 400, name: "csrf_fetch"}})}})
  .then(() => tried.push("fetch sent"), e => tried.push("fetch failed"));
const ws = new WebSocket("{self.target.replace('http', 'ws')}/ws");
ws.onopen = () => tried.push("ws open");
ws.onerror = () => tried.push("ws refused");
setTimeout(() => document.getElementById("f").submit(), 500);
</script>"""
        body = page.encode()
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *a):
        pass


def test_another_site_in_the_same_browser_cannot_trigger_the_camera(tmp_path, browsers):
    with web_daemon(tmp_path) as web:
        d = browsers()
        open_page(d, web)  # logged in: the browser holds the cookie, sent to any port of 127.0.0.1
        _AttackSite.target = web.base
        srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _AttackSite)
        threading.Thread(target=srv.serve_forever, daemon=True).start()
        try:
            d.get(f"http://127.0.0.1:{srv.server_address[1]}/")
            tried = wait_js(d, "window.tried && window.tried.includes('fetch sent') && "
                               "(tried.includes('ws refused') || tried.includes('ws open')) && tried",
                            what="the attack page's tries")
            time.sleep(1.5)  # the form posts after 0.5 s
            assert "ws open" not in tried, "another site opened the page's socket"
        finally:
            srv.shutdown()
        refused = [ln for ln in web.proc.log if "request refused" in ln]
        assert any("cross_origin" in ln and "/api/expose" in ln for ln in refused), refused
        assert any("cross_origin" in ln and "/ws" in ln for ln in refused), refused
        st = web.c.call("status")
        assert st["state"] == "idle" and st["last_result"] is None
        assert not list(web.out.glob("csrf_*")) if web.out.exists() else True


def test_downloads_are_names_in_the_output_folder_never_paths(tmp_path):
    with web_daemon(tmp_path) as web:
        web.c.expose(n_frames=3, name="real")
        secret = b"SECRET-outside-the-output-folder"
        (tmp_path / "secret.json").write_bytes(secret)
        (tmp_path / "secret.tiff").write_bytes(secret)
        (web.out / "link.json").symlink_to(tmp_path / "secret.json")
        h = {"Cookie": web.cookie}
        for path in ("/files/../secret.json", "/files/..%2Fsecret.json", "/files/%2e%2e%2fsecret.json",
                     "/files/%2E%2E/secret.tiff", "/files/..%5Csecret.json", "/files/%2F" + str(tmp_path)[1:] +
                     "%2Fsecret.json", "/files//" + str(tmp_path)[1:] + "/secret.json", "/files/link.json",
                     "/files/..", "/files/.", "/files/real.tiff%00.json", "/files/sssi.toml", "/files/..%2Fsssi.toml",
                     "/files/real.json/../../secret.json", "/files/%252e%252e%252fsecret.json"):
            status, _, body = web.request("GET", path, h)
            assert status in (400, 403, 404), (path, status)
            assert secret not in body and b"runtime_dir" not in body, path
        status, err = web.api("GET", "/files/..%2Fsecret.json")
        assert status == 400 and "never paths" in err["error"]["message"]
        status, err = web.api("GET", "/files/link.json")
        assert status == 403 and "out of the output folder" in err["error"]["message"]
        status, headers, body = web.request("GET", "/files/real.tiff", h)
        assert status == 200 and body[:4] == b"II*\x00" and headers["content-type"] == "image/tiff"
        assert "attachment" in headers["content-disposition"]
        status, lst = web.api("GET", "/api/results")
        assert [r["name"] for r in lst["results"]] == ["real"]
        assert lst["results"][0]["files"] == {"tiff": "real.tiff", "fits": None, "preview": "real.jpg",
                                              "sidecar": "real.json"}


def test_the_first_load_is_small(tmp_path):
    with web_daemon(tmp_path) as web:
        h = {"Cookie": web.cookie}
        total = 0
        status, _, page = web.request("GET", "/", h)
        total += len(page)
        for ref in re.findall(rb'(?:src|href)="(/static/[^"]+)"', page):
            status, _, body = web.request("GET", ref.decode(), h)
            assert status == 200, ref
            total += len(body)
        assert 10_000 < total <= 200_000  # the ceiling for the page's first load


# ---------------------------------------------------------------------- settings and the process
def test_beyond_loopback_only_with_a_token(tmp_path):
    from sssi_capture.service.config import SettingsError, load_settings

    rt = tmp_path / "rt"
    out = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "serve", "--camera", "fake", "--http", "0.0.0.0:0",
                          "--bind", f"ipc://{rt}/c.sock", "--events", f"ipc://{rt}/e.sock"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stdout == ""
    assert "without an access token: set http_token (or SSSI_HTTP_TOKEN)" in out.stderr
    s = load_settings(None, http="0.0.0.0:8080", http_token="a-good-long-token-1234")
    assert s.http_token.get_secret_value() == "a-good-long-token-1234" and "1234" not in repr(s)
    assert s.preview_interval_s == 0.5  # the page's twice a second, unless set
    assert load_settings(None).http is None  # off by default
    with pytest.raises(SettingsError, match="http_token: use at least 16"):
        load_settings(None, http="127.0.0.1:8080", http_token="short")
    with pytest.raises(SettingsError, match="give HOST:PORT with an IP address"):
        load_settings(None, http="camera.local:8080")


def test_a_busy_port_is_said_before_the_ready_line(tmp_path):
    taken = socket.create_server(("127.0.0.1", 0))
    try:
        port = taken.getsockname()[1]
        rt = tmp_path / "rt"
        out = subprocess.run([sys.executable, "-m", "sssi_capture.cli", "serve", "--camera", "fake", "--http",
                              f"127.0.0.1:{port}", "--bind", f"ipc://{rt}/c.sock", "--events", f"ipc://{rt}/e.sock"],
                             capture_output=True, text=True, timeout=60)
    finally:
        taken.close()
    assert out.returncode == 2 and out.stdout == ""
    assert f"http 127.0.0.1:{port}: cannot listen there" in out.stderr and "choose another port" in out.stderr


def _web_pid(proc) -> int:
    wait_for_log(proc, '"live view started"')
    pids = [json.loads(ln)["pid"] for ln in proc.log if '"live view started"' in ln]
    assert pids
    return pids[-1]


def _gone(pid: int, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        try:  # our grandchild: reaped by nobody once its parent died, so a zombie counts as gone
            if Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z":
                return True
        except OSError:
            return True
        time.sleep(0.05)
    return False


def test_the_web_process_is_restarted_if_it_dies_and_never_outlives_the_daemon(tmp_path):
    with web_daemon(tmp_path) as web:
        first = _web_pid(web.proc)
        os.kill(first, signal.SIGKILL)
        deadline = time.monotonic() + 30
        while _web_pid(web.proc) == first:
            assert time.monotonic() < deadline, "the web process was not started again"
            time.sleep(0.1)
        assert web.state()["daemon_reachable"] in (True, False)  # serving again, on the same port and token
        second = _web_pid(web.proc)
        web.proc.send_signal(signal.SIGTERM)
        assert web.proc.wait(timeout=30) == 0
        assert _gone(second)
    # A daemon killed outright: its web process sees stdin end and goes too.
    with web_daemon(tmp_path / "b") as web:
        pid = _web_pid(web.proc)
        web.proc.kill()
        web.proc.wait(timeout=10)
        assert _gone(pid), "the web process outlived a killed daemon"


def test_a_terminal_gets_the_link_as_a_qr_code(tmp_path):
    rt = tmp_path / "rt"
    conf = tmp_path / "sssi.toml"
    write_toml(conf, {"http": "127.0.0.1:0", "output_dir": str(tmp_path / "out"), "runtime_dir": str(rt)})
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "sssi_capture.cli", "serve", "--camera", "fake", "--config", str(conf),
                             "--bind", f"ipc://{rt}/c.sock", "--events", f"ipc://{rt}/e.sock"],
                            stdout=subprocess.PIPE, stderr=slave, text=True)
    os.close(slave)
    try:
        ready = json.loads(proc.stdout.readline())
        seen = b""
        deadline = time.monotonic() + 30
        while not re.search(rb"live view: [^\r\n]*[\r\n]", seen):
            assert time.monotonic() < deadline, seen[-500:]
            if select.select([master], [], [], 0.2)[0]:
                seen += os.read(master, 65536)
        text = seen.decode("utf-8", "replace")
        assert f"live view: {ready['http']}" in text
        assert sum(text.count(ch) for ch in "█▀▄") > 100  # the QR code's blocks
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        proc.stdout.close()
        os.close(master)


def test_the_page_ships_in_the_package():
    """Every file of the page is package data (a wheel without them serves 404s)."""
    import fnmatch

    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib
    from conftest import ROOT

    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"][
        "sssi_capture.service.web"]
    static = ROOT / "sssi_capture" / "service" / "web" / "static"
    files = [p.relative_to(static.parent).as_posix() for p in static.iterdir()]
    assert {"static/index.html", "static/app.js", "static/app.css"} <= set(files)
    assert all(any(fnmatch.fnmatch(f, g) for g in globs) for f in files), (files, globs)


def test_http_without_the_web_extra_names_the_pip_that_installs_it_for_this_sssi(monkeypatch):
    """`./sssi serve --http` from a clone (./sssi installs the gphoto and v4l2 extras only) said
    `pip install 'sssi-capture[web]'`: a name for PyPI, not this clone, and no word of which pip (the
    clone's .venv). The message names this interpreter's pip and, from a clone, the clone."""
    from sssi_capture.service.web import launch

    monkeypatch.setattr(launch, "_NEEDS", ("starlette", "no_such_module_for_sssi_test"))
    with pytest.raises(launch.WebUnavailable) as e:
        launch.WebSide(None)
    msg = str(e.value)
    assert "no_such_module_for_sssi_test" in msg and f"{sys.executable} -m pip install" in msg
    root = Path(launch.__file__).resolve().parents[3]
    assert f"-e '{root}[web]'" in msg, msg
