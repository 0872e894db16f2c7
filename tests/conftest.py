import os
import signal
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"

# A suite started as a background job (``./run-tests &``) inherits SIGINT ignored, and Python then
# installs no KeyboardInterrupt handler: the Ctrl-C tests would hang. Give them a terminal's Ctrl-C.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2
    if mask is not None:
        d = d[mask]
    return float(10 * np.log10(1.0 / max(d.mean(), 1e-20)))


def interior(shape, margin=24) -> np.ndarray:
    m = np.zeros(shape[:2], bool)
    m[margin:-margin, margin:-margin] = True
    return m


def require_or_skip(reason: str):
    """Skip, unless CI asked for the optional components to be present (then fail loudly)."""
    if os.environ.get("SSSI_REQUIRE_HARDWARE_FAKES"):
        pytest.fail(f"required in CI but missing: {reason}", pytrace=False)
    pytest.skip(reason, allow_module_level=True)


@pytest.fixture
def tmp_out(tmp_path):
    d = tmp_path / "out"
    d.mkdir()
    return d


@pytest.fixture
def small_disk(tmp_path):
    """A real 256 kB file system (tmpfs) to fill: a write there meets ENOSPC from the kernel, whoever
    writes (Python, libtiff, astropy). Skipped where tmpfs cannot be mounted (not root)."""
    import subprocess

    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a small tmpfs here (not root?)")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
