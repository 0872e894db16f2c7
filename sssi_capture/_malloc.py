"""Keep freed frame-sized blocks in the process for the next frame, set when the stacker is
imported (beside ``_blas.py``).

By default glibc gives a large block (a frame, a warped read, a weight field) fresh pages of
its own until its adaptive threshold has grown past that size, and hands back freed heap beyond
twice the threshold. The fill's blocks come in many sizes (12 MB reads, 8 MB fields, 24 MB
temporaries at 1080p RGB), so new arrays kept first-touching fresh pages, which on these
machines costs as much as the work done in them: a 1080p RGB warp plus one multiply-add, its
arrays made anew each time, 7.8-9.1 ms a read; into one kept buffer 3.6-4.0 ms; made anew with
these settings 3.6-4.0 ms (measured). Blocks up to 32 MB (glibc's largest threshold on 64-bit)
now come from the heap from the first frame on, and up to ``TRIM_BYTES`` of freed heap stays in
each of glibc's arenas (one per busy thread; the daemon hands it back after each exposure,
``service/daemon.py``). A larger frame (24 MP) still gets its own
pages. MALLOC_MMAP_THRESHOLD_ or MALLOC_TRIM_THRESHOLD_ in the environment, or either threshold
in GLIBC_TUNABLES (glibc.malloc.mmap_threshold, glibc.malloc.trim_threshold), win: nothing is
changed then. Not glibc (macOS, musl): nothing is changed.
"""
import ctypes
import ctypes.util
import os

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt's parameter numbers (malloc.h)
# glibc's ceiling for M_MMAP_THRESHOLD: 4 MB x sizeof(long) on 64-bit, 512 kB on 32-bit
MMAP_BYTES = 32 * 1024 * 1024 if ctypes.sizeof(ctypes.c_void_p) == 8 else 512 * 1024
TRIM_BYTES = 512 * 1024 * 1024
_TUNABLES = ("glibc.malloc.mmap_threshold", "glibc.malloc.trim_threshold")


def _set_by_environment() -> bool:
    """Either threshold already set by the user, under its old name or as a glibc tunable."""
    if "MALLOC_MMAP_THRESHOLD_" in os.environ or "MALLOC_TRIM_THRESHOLD_" in os.environ:
        return True
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    return any(t.split("=", 1)[0].strip() in _TUNABLES for t in tunables.split(":"))


def keep_freed_blocks() -> bool:
    """Apply the setting; True if glibc took it."""
    if _set_by_environment():
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_BYTES)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_BYTES))


APPLIED = keep_freed_blocks()
