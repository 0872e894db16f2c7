"""Fuzzing the command socket of a real daemon: every reply is a structured error (or a
valid answer), the daemon stays alive, and its memory stays bounded."""
import json
from types import SimpleNamespace

import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from daemon_util import running_daemon

pytestmark = pytest.mark.slow

COMMANDS = ["ping", "status", "list_cameras", "get_config", "set_config", "expose", "abort", "result", "frobnicate"]
FIELDS = ["n_frames", "total_s", "exposure_s", "interval_s", "blur_fill", "name", "keep_raw", "values", "preview"]

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-2**70, max_value=2**70) | st.floats(allow_nan=False)
    | st.text(max_size=40),
    lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=10), c, max_size=5), max_leaves=25)


@st.composite
def request_like(draw):
    cmd = draw(st.sampled_from(COMMANDS))
    args = draw(st.dictionaries(st.sampled_from(FIELDS) | st.text(max_size=8), json_values, max_size=4))
    if cmd == "expose":
        args["zz_fuzz"] = 1  # never a valid exposure: the fuzz must not start real work
    msg = {"v": draw(st.sampled_from([1, 1, 1, 2, "1", None])), "id": draw(st.text(max_size=70) | st.integers()),
           "cmd": cmd, "args": args}
    if draw(st.booleans()):
        msg[draw(st.text(max_size=6))] = draw(json_values)  # an unknown top-level field
    return json.dumps(msg).encode()


messages = st.one_of(
    st.binary(max_size=3000),
    json_values.map(lambda v: json.dumps(v).encode()),
    request_like(),
    st.integers(min_value=1, max_value=60).map(lambda n: b"[" * n * 10 + b"]" * n * 10),
)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    with running_daemon(tmp_path_factory.mktemp("fuzz")) as (proc, ready, c):
        sock = c.ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(ready["command"])
        yield proc, ready, c, sock
        sock.close()


def rss_kb(pid):
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])


def roundtrip(sock, frames):
    sock.send_multipart(frames)
    assert sock.poll(5000), "no reply: the daemon stopped answering"
    parts = sock.recv_multipart()
    if len(parts) > 1 and parts[0] == b"":  # [b"", x, ...] was taken as a REQ envelope, and mirrored
        parts = parts[1:]
    rep = json.loads(parts[0])
    assert rep["v"] == 1 and isinstance(rep["ok"], bool)
    if not rep["ok"]:
        assert rep["error"]["code"] and rep["error"]["message"]
    return rep


@pytest.fixture(scope="module")
def fuzz_run(daemon):
    """The fuzz, run once for this module whichever of its tests asks first: how many messages
    were sent and answered, and the failure (with Hypothesis's falsifying example), if any."""
    proc, ready, c, sock = daemon
    run = SimpleNamespace(sent=0, error=None)

    @settings(max_examples=5000, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
    @given(msg=messages, extra=st.lists(st.binary(max_size=50), max_size=2))
    def fuzz(msg, extra):
        rep = roundtrip(sock, [msg] + extra)
        run.sent += 1  # sent and answered
        if extra and msg != b"":
            assert rep["ok"] is False and rep["error"]["code"] == "bad_frames"

    try:
        fuzz()
    except Exception as e:  # re-raised by the test that checks the replies
        run.error = e
    return run


def test_fuzzed_messages_get_structured_replies(fuzz_run):
    if fuzz_run.error is not None:
        raise fuzz_run.error


def test_hand_made_nasties_and_bounded_memory(daemon):
    proc, ready, c, sock = daemon
    before = rss_kb(proc.pid)
    cases = [
        ([b"{" * 100000], "too_large"),
        ([b"[" * 20000 + b"]" * 20000], "too_deep"),
        ([json.dumps({"v": 1, "id": "x" * 65, "cmd": "ping"}).encode()], "bad_request"),
        ([json.dumps({"v": 1, "id": "a", "cmd": "ping", "args": {"a": 1}}).encode()], "bad_args"),
        ([json.dumps({"v": 1, "id": "a", "cmd": "set_config", "args": {"values": {"exposure_s": "fast"}}}).encode()],
         "bad_args"),
        ([json.dumps({"v": 1, "id": "a", "cmd": "result", "args": {"name": "nothing-here"}}).encode()], "no_result"),
        ([b'{"v": 1, "id": "a", "cmd": "ping"}', b"extra"], "bad_frames"),
        ([b"\x00" * 10], "bad_json"),
        ([json.dumps({"v": 1, "id": "a", "cmd": "ping", "args": {"x": [[[[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]]]]}}).encode()],
         "too_deep"),
    ]
    for _ in range(20):
        for frames, code in cases:
            rep = roundtrip(sock, frames)
            assert rep["ok"] is False and rep["error"]["code"] == code, (frames[0][:40], rep)
    # A frame beyond the socket's size limit: ZeroMQ drops that peer; the daemon is unharmed.
    big = c.ctx.socket(zmq.DEALER)
    big.setsockopt(zmq.LINGER, 0)
    big.connect(ready["command"])
    big.send(b"x" * (4 * 1024 * 1024))
    assert not big.poll(500)
    big.close()
    assert roundtrip(sock, [json.dumps({"v": 1, "id": "p", "cmd": "ping"}).encode()])["ok"]
    st_ = c.call("status")
    assert st_["state"] == "idle" and proc.poll() is None
    assert rss_kb(proc.pid) - before < 30_000, "daemon memory grew by more than 30 MB"


def test_fuzz_volume(fuzz_run):
    """The fuzz sends at least 5,000 malformed or random messages (runs it if no test has yet)."""
    assert fuzz_run.sent >= 5000, f"only {fuzz_run.sent} fuzzed messages were sent and answered"
