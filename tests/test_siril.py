"""The results as Siril (``siril-cli``, 1.0.6 on Debian 12) reads them: the astronomer's stacker."""
from __future__ import annotations

import datetime
import shutil
import subprocess

import camera_files as cf
import cv2
import numpy as np
import pytest

from sssi_capture.cli import main as cli_main

T0 = datetime.datetime(2026, 12, 12, 21, 30, 5, 120000)


def siril_png(tmp_path, image, name) -> np.ndarray:
    """``image`` loaded by Siril and saved as PNG: the picture the way Siril shows it."""
    if shutil.which("siril-cli") is None:
        pytest.skip("siril-cli is missing (apt-get install siril)")
    script = tmp_path / f"{name}.ssf"
    script.write_text(f"requires 1.0.0\nload {image}\nsavepng {tmp_path / name}\n")
    p = subprocess.run(["siril-cli", "-s", str(script)], capture_output=True, text=True, timeout=120, check=False)
    out = tmp_path / f"{name}.png"
    assert out.exists(), p.stdout[-2000:]
    return cv2.imread(str(out), cv2.IMREAD_UNCHANGED)


def red_rows(img: np.ndarray) -> tuple[int, int]:
    """The rows of the red block (BGR as OpenCV reads it)."""
    f = img.astype(np.float32)
    r = f[..., 2] - f[..., 1]
    ys = np.nonzero(r > 0.5 * r.max())[0]
    return int(ys.min()), int(ys.max())


@pytest.mark.parametrize("orientation", ["6", "8"])
def test_a_portrait_dslr_bursts_fits_shows_in_siril_as_the_cameras_own_files_and_says_how_it_was_held(
        tmp_path, orientation):
    """FITS has no orientation tag, and Siril shows a camera's JPEGs as the sensor saw them (it does not
    turn them by EXIF Orientation): so the FITS result of a portrait burst keeps the sensor's
    viewpoint too, and shows in Siril as the camera's own frames do there; its header says how the
    camera was held, and the preview JPEG turns by its Orientation (as photo viewers turn the TIFF)."""
    from astropy.io import fits

    from sssi_capture.color import frame_to_linear, linear_to_srgb
    from sssi_capture.sim.scene import Scene, SimConfig

    sc = Scene(SimConfig(width=320, height=240, n_frames=4, color=True, shake_px=2, seed=5))
    d = tmp_path / "portrait"
    d.mkdir()
    for k in range(4):
        lin = frame_to_linear(sc.frame(k))
        lin[:30, :60] = [1.0, 0.0, 0.0]  # red, at the sensor's top left
        rgb = np.round(linear_to_srgb(lin.clip(0, 1)) * 255).astype(np.uint8)
        fields = {**cf.camera_fields(T0 + datetime.timedelta(seconds=k * 0.1)), "Exif.Image.Orientation": orientation}
        (d / f"DSC_{k:04d}.jpg").write_bytes(cf.exif_jpeg(rgb, fields))
    assert cli_main(["stack", str(d), "-o", str(tmp_path / "r.fits"), "--no-blur", "-q"]) == 0
    camera = siril_png(tmp_path, d / "DSC_0000.jpg", "camera")
    result = siril_png(tmp_path, tmp_path / "r.fits", "result")
    assert camera.shape[:2] == result.shape[:2] == (240, 320)
    assert red_rows(camera) == (0, 29) and abs(red_rows(result)[0] - 0) <= 1 and abs(red_rows(result)[1] - 29) <= 1
    hd = fits.getheader(tmp_path / "r.fits")
    said = " ".join(str(c) for c in hd.get("COMMENT", []))
    assert f"EXIF Orientation {orientation}" in said and ("90 deg clockwise" if orientation == "6"
                                                         else "90 deg counter-clockwise") in said, said
