"""The pip command that installs a missing package for this sssi, for messages that name it.

Into the interpreter running it (from a clone, ./sssi's .venv: a bare ``pip`` may be another
Python's), and an extra from the clone when it runs from one (PyPI has no sssi-capture to name).
The standard library only: drivers name it while their own imports fail.
"""
from __future__ import annotations

import importlib
import shlex
import sys
from pathlib import Path


class MissingPackage(ImportError):
    """A package sssi needs here is not installed; the message names it and the command that installs
    it, and is shown as it is (no stage failed, no camera was opened)."""


def pip_install(what: str) -> str:
    """``python -m pip install WHAT`` with this interpreter."""
    return f"{shlex.quote(sys.executable)} -m pip install {what}"  # quoted: a path with a space pastes whole


def require(module: str, why: str, package: str | None = None, name: str | None = None):
    """``module`` imported, else :class:`MissingPackage` saying what needs it (``why``: "to read RAW
    files") and the pip that installs ``package`` (pip's name, the module's top package unless given;
    ``name``: the package as a user knows it)."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        package = package or module.split(".")[0]
        raise MissingPackage(f"{name or package} is missing ({e}); sssi-capture needs it {why}: "
                             f"{pip_install(package)} (or reinstall sssi-capture)") from e


#: sssi-capture's dependencies (pyproject's), by the module imported: pip's name for each.
DEPENDENCIES = {"numpy": "numpy", "cv2": "opencv-python-headless", "tifffile": "tifffile", "pydantic": "pydantic",
                "pydantic_settings": "pydantic-settings", "zmq": "pyzmq", "rawpy": "rawpy", "exiv2": "exiv2",
                "astropy": "astropy", "threadpoolctl": "threadpoolctl", "tqdm": "tqdm", "tomli": "tomli"}


def missing_dependency(e: ModuleNotFoundError) -> str | None:
    """What to say for ``e``, when the module it lacks is one of sssi's dependencies (an install
    missing it, or broken); None for any other (a bug, shown as one)."""
    top = (e.name or "").split(".")[0]
    if top not in DEPENDENCIES:
        return None
    return (f"{DEPENDENCIES[top]} is missing ({e}), which sssi-capture needs: {pip_install(DEPENDENCIES[top])} "
            "(or reinstall sssi-capture)")


def extra_install(extra: str) -> str:
    """The command that installs sssi-capture's ``extra`` (web, gphoto, v4l2) for this sssi."""
    root = Path(__file__).resolve().parents[1]
    return pip_install("-e " + shlex.quote(f"{root}[{extra}]") if (root / "pyproject.toml").is_file()
                       else shlex.quote(f"sssi-capture[{extra}]"))
