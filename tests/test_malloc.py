"""The pipeline keeps freed frame-sized blocks in the process (sssi_capture/_malloc.py)."""
import ctypes.util
import json
import os
import subprocess
import sys

import pytest

PROBE = r"""
import ctypes, ctypes.util, json, sys
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.mallinfo2.restype = Info
import numpy as np
if sys.argv[1] == "pipeline":
    import sssi_capture.stacker  # noqa: F401
    # the stacker's own import, not this probe's (importing _malloc here would apply it anyway)
    _malloc = sys.modules.get("sssi_capture._malloc")
    applied = None if _malloc is None else _malloc.APPLIED
else:
    applied = None
before = libc.mallinfo2().hblkhd
frame = np.ones((1080, 1920, 3), np.uint16)  # 12 MB, a 1080p RGB frame
print(json.dumps({"applied": applied, "mmapped_bytes": libc.mallinfo2().hblkhd - before}))
"""


def _probe(mode, **env):
    # the probe's own settings only: none inherited from the shell that runs the tests
    base = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True,
                         env={**base, "PYTHONPATH": os.getcwd(), **env})
    return json.loads(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux") or not ctypes.util.find_library("c") or sys.maxsize < 2**32,
                    reason="glibc's mallopt")
def test_a_frame_sized_block_comes_from_the_kept_heap_once_the_pipeline_is_imported():
    """Without the setting glibc maps a 12 MB block on its own pages (given back when freed, so the
    next frame first-touches new ones); with the stacker imported it comes from the heap. The
    environment's own MALLOC_ setting wins."""
    plain = _probe("plain")
    assert plain["mmapped_bytes"] >= 12_000_000  # the probe sees the mapping glibc would make
    piped = _probe("pipeline")
    assert piped["applied"] is True and piped["mmapped_bytes"] == 0
    theirs = _probe("pipeline", MALLOC_MMAP_THRESHOLD_="131072")
    assert theirs["applied"] is False and theirs["mmapped_bytes"] >= 12_000_000


@pytest.mark.skipif(not sys.platform.startswith("linux") or not ctypes.util.find_library("c") or sys.maxsize < 2**32,
                    reason="glibc's mallopt")
@pytest.mark.parametrize("tunable", ["glibc.malloc.mmap_threshold=131072",
                                     "glibc.malloc.check=0:glibc.malloc.trim_threshold=131072"])
def test_the_environment_s_glibc_tunables_win_too(tunable):
    """GLIBC_TUNABLES is glibc's own way to set these (MALLOC_*_ are its older aliases): a threshold
    set there is the user's, and mallopt would silently override it."""
    theirs = _probe("pipeline", GLIBC_TUNABLES=tunable)
    assert theirs["applied"] is False and theirs["mmapped_bytes"] >= 12_000_000
