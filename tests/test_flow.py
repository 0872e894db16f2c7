"""Dense optical flow (sssi_capture/flow.py): OpenCV's DIS on images of any size.

OpenCV's DIS crashes the process (a segfault) on short, wide images, so each check runs in a
child process: a crash there fails the test instead of killing pytest."""
import subprocess
import sys
import textwrap

import pytest


def _run(code: str, timeout_s: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout_s)


@pytest.mark.parametrize("h, w", [(20, 200), (12, 40), (31, 1024), (1, 64), (40, 12)])
def test_dis_flow_of_a_short_wide_image_is_its_motion_not_a_crash(h, w):
    r = _run(f"""
        import cv2, numpy as np
        from sssi_capture.flow import dis_flow
        rng = np.random.default_rng(0)
        a = cv2.GaussianBlur(rng.integers(0, 255, ({h}, {w} + 8), np.uint8), (3, 3), 0)
        b = a[:, 6:6 + {w}].copy()  # the content moves 2 px left
        a = a[:, 8:8 + {w}].copy()
        for preset in ("FAST", "ULTRAFAST"):
            dis = cv2.DISOpticalFlow_create(getattr(cv2, "DISOPTICAL_FLOW_PRESET_" + preset))
            f = dis_flow(dis, a, b)
            assert f.shape == ({h}, {w}, 2) and f.dtype == np.float32, f.shape
            print(preset, float(np.median(f[..., 0])), float(np.median(f[..., 1])))
        """)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    if h >= 12 and w >= 40:  # enough texture for the flow to say something: 2 px to the right
        for line in r.stdout.split("\n")[:2]:
            _, dx, dy = line.split()
            assert abs(float(dx) - 2.0) < 0.5 and abs(float(dy)) < 0.5, r.stdout


def test_a_burst_whose_moving_region_is_short_and_wide_is_stacked_with_its_gaps_filled(tmp_path):
    # Found by a review: a 56 x 332 px moving region (flow image 28 x 166) crashed `sssi stack`.
    r = _run(f"""
        import json
        from pathlib import Path
        from sssi_capture.cli import main
        from sssi_capture.sim.burst import write_burst
        from sssi_capture.sim.scene import SimConfig
        d = Path({str(tmp_path)!r})
        write_burst(SimConfig(width=1920, height=1080, n_frames=4, sprite=True, bit_depth=16, shake_tilt_deg=1.5,
                              focal_length_px=1200, seed=22), d / "b", truths=False)
        assert main(["stack", str(d / "b"), "-o", str(d / "r.tiff")]) == 0
        side = json.loads((d / "r.json").read_text())
        boxes = [g["box_yx"] for gap in side["blur_fill"]["gaps"] for g in gap.get("regions", [])]
        # filled regions under 64 px tall and over 80 px wide: under 32 x 40 at the flow's half scale
        print(sum(1 for y0, x0, y1, x1 in boxes if y1 - y0 < 64 and x1 - x0 > 80), side["blur_fill"]["applied"])
        """)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    assert (tmp_path / "r.tiff").stat().st_size > 1_000_000
    short_wide, applied = r.stdout.split("\n")[-2].split()
    assert int(short_wide) >= 1 and applied == "True", r.stdout[-2000:]
