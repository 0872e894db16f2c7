"""darktable, as a photographer opens our result: it must take the TIFF as linear light (its ICC
profile), not as sRGB (which shows it far too dark). darktable-cli exports what darktable shows."""
import shutil
import subprocess

import cv2
import numpy as np
import pytest
import tifffile

from conftest import require_or_skip

if shutil.which("darktable-cli") is None:
    require_or_skip("darktable is not installed (apt-get install darktable)")

from sssi_capture.color import linear_to_srgb  # noqa: E402
from sssi_capture.output import write_tiff  # noqa: E402

LEVELS = (0.18, 0.5, 0.05)  # linear light: mid grey, a light and a dark patch


def _patches():
    img = np.zeros((120, 180, 3), np.float32)
    for i, v in enumerate(LEVELS):
        img[:, 60 * i:60 * (i + 1)] = v
    return img


def _shown(tmp_path, tiff):
    """The patches' mean 8-bit values in darktable's sRGB export of ``tiff``."""
    out = tmp_path / (tiff.stem + ".jpg")
    run = subprocess.run(["darktable-cli", str(tiff), str(out), "--core", "--configdir", str(tmp_path / "dtconf")],
                         capture_output=True, text=True, timeout=300, env={"HOME": str(tmp_path), "PATH": "/usr/bin:/bin"})
    assert run.returncode == 0 and out.exists(), run.stdout + run.stderr
    im = cv2.imread(str(out))
    return [float(im[10:-10, 60 * i + 10:60 * (i + 1) - 10].mean()) for i in range(3)]


@pytest.mark.parametrize("bits", [32, 16])
def test_darktable_shows_our_tiff_at_its_linear_brightness(tmp_path, bits):
    path = write_tiff(tmp_path / f"r{bits}.tiff", _patches(), bits, {"test": True})
    want = [255 * float(linear_to_srgb(np.float32(v))) for v in LEVELS]  # 118, 188, 63
    got = _shown(tmp_path, path)
    assert np.allclose(got, want, atol=3), (got, want)


def test_without_the_profile_darktable_takes_16_bits_as_srgb(tmp_path):
    """The control: the same 16-bit pixels with no ICC profile are shown as sRGB codes (46, 128,
    13), far too dark: what the profile is there to prevent. (darktable takes a float TIFF as
    linear even without one.)"""
    path = tmp_path / "bare.tiff"
    tifffile.imwrite(path, np.round(_patches() * 65535).astype(np.uint16), photometric="rgb")
    got = _shown(tmp_path, path)
    assert np.allclose(got, [255 * v for v in LEVELS], atol=3), got
