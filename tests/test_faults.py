"""The fault-injection switch itself (sssi_capture/faults.py): off unless asked, refuses a plan
it cannot carry out, and fires exactly at the pass it was given."""
import threading

import pytest

from sssi_capture import faults


@pytest.fixture(autouse=True)
def off_after():
    yield
    faults.configure("")


def test_off_by_default_in_a_fresh_process():
    import subprocess
    import sys

    code = "from sssi_capture import faults; [faults.check(p) for p in faults.POINTS]; print(faults._plan)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env={k: v for k, v in __import__("os").environ.items() if k != "SSSI_INJECT_FAULT"})
    assert out.returncode == 0 and out.stdout.strip() == "{}"


@pytest.mark.parametrize("spec", ["nowhere:raise", "registration:explode", "registration:raise@x"])
def test_a_plan_it_cannot_carry_out_is_refused(spec):
    with pytest.raises(ValueError):
        faults.configure(spec)


def test_raise_fires_once_at_the_given_pass():
    faults.configure("warp_sum:raise@2")
    faults.check("warp_sum")
    faults.check("warp_sum")
    with pytest.raises(faults.InjectedFault, match="warp_sum"):
        faults.check("warp_sum")
    faults.check("warp_sum")  # only once
    faults.check("registration")  # other points untouched


def test_a_hang_holds_until_a_watched_abort_is_set():
    faults.configure("ring_get:hang")
    abort = threading.Event()
    faults.watch(abort)
    th = threading.Thread(target=faults.check, args=("ring_get",))
    th.start()
    assert faults.hung.wait(5)
    th.join(0.2)
    assert th.is_alive(), "the hang did not hold"
    abort.set()
    th.join(5)
    assert not th.is_alive()
    faults.unwatch(abort)
