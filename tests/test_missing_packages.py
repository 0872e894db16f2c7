"""A user whose install lacks a package: each is hidden by an import hook (``sitecustomize`` on
PYTHONPATH) in the command's own process, as if it were not installed. The message names the pip that
installs it, and nothing claims a step ran that did not."""
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from dng import dng_bytes, mosaic_rggb
from sssi_capture.sim.scene import Scene, SimConfig

HOOK = textwrap.dedent('''
    import importlib.util, os, sys
    _hidden = set(filter(None, os.environ.get("SSSI_TEST_HIDE", "").split(",")))

    class _Hide:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in _hidden:
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            return None

    sys.meta_path.insert(0, _Hide())
    _find_spec = importlib.util.find_spec
    importlib.util.find_spec = lambda name, package=None: (
        None if name.split(".")[0] in _hidden else _find_spec(name, package))
''')


def _env(tmp_path, hide: str) -> dict:
    d = tmp_path / "hook"
    d.mkdir(exist_ok=True)
    (d / "sitecustomize.py").write_text(HOOK)
    pp = os.pathsep.join(p for p in (str(d), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": pp, "SSSI_TEST_HIDE": hide}


def _sssi(env, *args, tty=False, timeout=300):
    """The CLI; with ``tty`` its stderr is a terminal (a pty), as in a shell."""
    cmd = [sys.executable, "-m", "sssi_capture.cli", *args]
    if not tty:
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
        return p.returncode, p.stdout, p.stderr
    import pty

    master, slave = pty.openpty()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=slave, env=env, text=True)
    os.close(slave)
    chunks = []
    while True:
        try:
            b = os.read(master, 65536)
        except OSError:  # EIO: the pty's other side closed
            break
        if not b:
            break
        chunks.append(b)
    out = p.stdout.read()
    p.wait(timeout=timeout)
    os.close(master)
    return p.returncode, out, b"".join(chunks).decode(errors="replace")


def _dngs(d, n=4):
    d.mkdir()
    sc = Scene(SimConfig(width=160, height=120, color=True, n_frames=n, seed=9, shake_px=2))
    for k in range(n):
        lin = (sc.frame(k).pixels.astype(np.float32) / 255) ** 2.2 * 0.5
        (d / f"IMG_{k:04d}.dng").write_bytes(dng_bytes(mosaic_rggb(lin)))
    return d


def _jpegs(d, n=4):
    import cv2

    d.mkdir()
    sc = Scene(SimConfig(width=160, height=120, color=True, n_frames=n, seed=9, shake_px=2))
    for k in range(n):
        cv2.imwrite(str(d / f"f{k:03d}.jpg"), cv2.cvtColor(sc.frame(k).pixels, cv2.COLOR_RGB2BGR))
    return d


def test_stack_of_raw_files_without_rawpy_names_its_pip_and_writes_nothing(tmp_path):
    src = _dngs(tmp_path / "raws")
    rc, out, err = _sssi(_env(tmp_path, "rawpy"), "stack", str(src), "-o", str(tmp_path / "r.tiff"))
    assert rc == 1, err
    assert f"{sys.executable} -m pip install rawpy" in err, err  # this interpreter's pip
    assert "Traceback" not in err and "stacked" not in err, err
    assert "opening the camera" not in err, err  # a folder of files: no camera was opened, nor failed to be
    assert not list(tmp_path.glob("r.*"))


@pytest.mark.parametrize("hide, pip", [("exiv2", "exiv2"), ("rawpy", "rawpy")])
def test_stack_without_a_package_says_only_which_and_its_pip(tmp_path, hide, pip):
    # exiv2 writes every result's metadata (a JPEG folder needs it too); rawpy reads the RAW folder.
    src = _dngs(tmp_path / "raws") if hide == "rawpy" else _jpegs(tmp_path / "jpegs")
    rc, out, err = _sssi(_env(tmp_path, hide), "stack", str(src), "-o", str(tmp_path / "r.tiff"))
    assert rc == 1, err
    line = err.strip().splitlines()[-1]
    assert line.startswith("sssi: error: ") and "is missing" in line, err
    assert f"{sys.executable} -m pip install {pip}" in line, err
    assert "opening the camera" not in err and "failed" not in err and "ImportError" not in err, err
    assert not list(tmp_path.glob("r.*"))


def test_stack_to_fits_without_astropy_is_refused_before_any_frame_is_stacked(tmp_path):
    # FITS is written by astropy: without it the whole stack was done, then lost at the write.
    src = _jpegs(tmp_path / "jpegs")
    rc, out, err = _sssi(_env(tmp_path, "astropy"), "stack", str(src), "-o", str(tmp_path / "r.fits"))
    assert rc == 1, err
    assert f"{sys.executable} -m pip install astropy" in err, err
    assert "stacked" not in err and "failed" not in err and "ModuleNotFoundError" not in err, err
    assert not list(tmp_path.glob("r.*"))


@pytest.mark.parametrize("hide, pip, args", [
    ("cv2", "opencv-python-headless", ("stack", "{src}", "-o", "{out}")),
    ("zmq", "pyzmq", ("status",)),
])
def test_a_missing_dependency_is_named_with_its_pip_not_a_traceback(tmp_path, hide, pip, args):
    src = _jpegs(tmp_path / "jpegs")
    args = [a.format(src=src, out=tmp_path / "r.tiff") for a in args]
    rc, out, err = _sssi(_env(tmp_path, hide), *args)
    assert rc == 1, err
    assert "Traceback" not in err, err
    assert f"{sys.executable} -m pip install {pip}" in err, err  # pip's name, not the module's
    assert not list(tmp_path.glob("r.*"))


@pytest.mark.parametrize("hide, camera, conf", [
    # A DSLR's RAW frames are decoded by rawpy: without it, each would be downloaded (and gone from a
    # camera shooting to its RAM) only to fail; the daemon says so before taking any.
    ("rawpy", "gphoto", ""),
    ("astropy", "fake", 'format = "fits"\n'),  # each result would be stacked, then lost at its FITS write
])
def test_serve_without_a_package_its_results_need_is_refused_at_start_naming_its_pip(tmp_path, hide, camera, conf):
    (tmp_path / "c.toml").write_text(f'runtime_dir = "{tmp_path / "rt"}"\noutput_dir = "{tmp_path / "out"}"\n'
                                     + conf)
    rc, out, err = _sssi(_env(tmp_path, hide), "serve", "--config", str(tmp_path / "c.toml"),
                         "--camera", camera, timeout=60)
    assert rc == 2, err
    assert f"{sys.executable} -m pip install {hide}" in err, err
    assert "ready" not in out


def test_stack_of_fits_frames_without_astropy_says_only_which_and_its_pip(tmp_path):
    from astropy.io import fits  # here, in the test's process; hidden only in the command's

    src = tmp_path / "fits"
    src.mkdir()
    sc = Scene(SimConfig(width=160, height=120, color=False, n_frames=3, seed=9, shake_px=2))
    for k in range(3):
        fits.PrimaryHDU(sc.frame(k).pixels.astype(np.uint16) * 200).writeto(src / f"L_{k:03d}.fits")
    rc, out, err = _sssi(_env(tmp_path, "astropy"), "stack", str(src), "-o", str(tmp_path / "r.tiff"))
    assert rc == 1, err
    assert f"{sys.executable} -m pip install astropy" in err.strip().splitlines()[-1], err
    assert "opening the camera" not in err and "ModuleNotFoundError" not in err and "unreadable" not in err, err
    assert not list(tmp_path.glob("r.*"))


def test_master_without_astropy_is_refused_before_its_frames_are_combined(tmp_path):
    # A master is FITS: without astropy its frames were read and combined, then a traceback at the write.
    import cv2

    src = tmp_path / "darks"
    src.mkdir()
    rng = np.random.default_rng(3)
    for k in range(3):  # linear 16-bit frames, as a master's are
        cv2.imwrite(str(src / f"d{k}.png"), rng.integers(200, 300, (60, 80), dtype=np.uint16))
    rc, out, err = _sssi(_env(tmp_path, "astropy"), "master", "dark", str(src), "-o", str(tmp_path / "d.fits"))
    assert rc == 1, err
    assert f"{sys.executable} -m pip install astropy" in err, err
    assert "Traceback" not in err and "master dark from" not in err, err
    assert not list(tmp_path.glob("d.*"))


def test_cameras_without_the_drivers_packages_name_each_whole_install(tmp_path):
    # Each driver's whole command, this sssi's pip and extra (PyPI has no sssi-capture), uncut.
    from sssi_capture.install import extra_install

    rc, out, err = _sssi(_env(tmp_path, "gi,gphoto2,linuxpy"), "cameras", "--connect", f"ipc://{tmp_path}/none",
                         timeout=60)
    assert rc == 0, err
    for kind, package in (("gphoto", "python-gphoto2"), ("aravis", "PyGObject"), ("v4l2", "linuxpy")):
        line = next(ln for ln in err.splitlines() if ln.startswith(f"({kind}: not available"))
        assert package in line and line.endswith(f"{extra_install(kind)})"), line
    assert "sssi-capture[" not in err and "aravis-python" not in err, err


def test_stack_on_a_terminal_without_tqdm_says_progress_as_lines(tmp_path):
    src = _jpegs(tmp_path / "jpegs")
    rc, out, err = _sssi(_env(tmp_path, "tqdm"), "stack", str(src), "-o", str(tmp_path / "r.tiff"), tty=True)
    assert rc == 0, err
    assert "Traceback" not in err, err
    assert f"{sys.executable} -m pip install tqdm" in err, err  # said once: why there is no bar
    assert "4 of 4 frames stacked" in err
    assert out.strip().splitlines()[-1] == str(tmp_path / "r.tiff")


def test_expose_on_a_terminal_without_tqdm_takes_the_exposure(tmp_path):
    from daemon_util import running_daemon

    with running_daemon(tmp_path) as (proc, ready, c):
        env = {**_env(tmp_path, "tqdm"), "SSSI_BIND": ready["command"], "SSSI_EVENTS": ready["events"]}
        rc, out, err = _sssi(env, "expose", "--frames", "4", "--name", "bar", tty=True)
    assert rc == 0, err
    assert "Traceback" not in err and f"{sys.executable} -m pip install tqdm" in err, err
    assert out.strip().splitlines()[-1].endswith("bar.tiff")


@pytest.mark.parametrize("exe", ["/home/ann smith/sssi/.venv/bin/python", "/opt/it's/python3"])
def test_the_pip_named_is_one_command_to_paste_whatever_the_interpreter_path(monkeypatch, exe):
    # An interpreter (or clone) under a folder with a space or a quote: the command printed split there,
    # and pasted ran `/home/ann` with `smith/sssi/...` as its script.
    import shlex

    from sssi_capture import install

    monkeypatch.setattr(sys, "executable", exe)
    assert shlex.split(install.pip_install("rawpy")) == [exe, "-m", "pip", "install", "rawpy"]
    cmd = shlex.split(install.extra_install("web"))
    assert cmd[:4] == [exe, "-m", "pip", "install"] and cmd[-1].endswith("[web]")
