"""Keep freed frame-sized blocks in the process for the next frame, set when the stacker is
imported (beside ``_blas.py``).

glibc hands each large block (a frame, a warped read, a weight field) its own fresh pages and
gives them back when it is freed, so every new 1080p-sized array pays for first-touching its
pages again; on these machines that costs as much as the work done in it (a 1080p RGB warp
plus one multiply-add: 7.8-9.1 ms a read with fresh arrays, 3.6-4.0 ms with the block kept).
Blocks up to 32 MB (glibc's largest threshold) now come from the heap, and up to
``TRIM_BYTES`` of freed heap stays with the process. A larger frame (24 MP) still gets its own
pages. MALLOC_MMAP_THRESHOLD_ or MALLOC_TRIM_THRESHOLD_ in the environment, or either threshold
in GLIBC_TUNABLES (glibc.malloc.mmap_threshold, glibc.malloc.trim_threshold), win: nothing is
changed then. Not glibc (macOS, musl): nothing is changed.
"""
import ctypes
import ctypes.util
import os

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt's parameter numbers (malloc.h)
MMAP_BYTES = 32 * 1024 * 1024  # glibc's ceiling for M_MMAP_THRESHOLD on 64-bit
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
