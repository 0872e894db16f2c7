"""An idle daemon holds no finished exposure: its stacker's aligner pyramids (about 125 MB for a 24 MP
frame) and everything else it made are freed when its worker ends (``_release_freed_memory`` hands
them back to the OS), not kept until the next exposure. The daemon keeps only the capture thread,
which may outlive its exposure, to wait for its put-back."""
import gc
import threading
import time
import weakref

from daemon_util import collect_until, start_exposure
from test_daemon_shutdown import BlockedRead, _serve

import sssi_capture.service.daemon as daemon_mod


def test_a_finished_exposure_is_not_held_by_the_idle_daemon(tmp_path, monkeypatch):
    made: list[weakref.ref] = []

    class Watched(daemon_mod.Exposure):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            made.append(weakref.ref(self))

    monkeypatch.setattr(daemon_mod, "Exposure", Watched)
    drv = BlockedRead(block_at=10_000)  # never blocks: a plain camera
    seen = {}

    def until(c):
        mid = start_exposure(c, n_frames=4, exposure_s=0.002, name="freed", blur_fill="off")
        assert collect_until(c, mid)[-1][0]["type"] == "result_ready"
        deadline = time.monotonic() + 10  # the worker's last steps after result_ready
        while any(t.name == "sssi-exposure" for t in threading.enumerate()) and time.monotonic() < deadline:
            time.sleep(0.02)
        gc.collect()
        seen["alive"] = [r() is not None for r in made]
        assert c.call("status")["state"] == "idle"

    _serve(tmp_path, drv, 5.0, until)
    assert seen["alive"] == [False], seen
