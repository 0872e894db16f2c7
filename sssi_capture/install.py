"""The pip command that installs a missing package for this sssi, for messages that name it.

Into the interpreter running it (from a clone, ./sssi's .venv: a bare ``pip`` may be another
Python's), and an extra from the clone when it runs from one (PyPI has no sssi-capture to name).
The standard library only: drivers name it while their own imports fail.
"""
from __future__ import annotations

import shlex
import sys
from pathlib import Path


def pip_install(what: str) -> str:
    """``python -m pip install WHAT`` with this interpreter."""
    return f"{shlex.quote(sys.executable)} -m pip install {what}"  # quoted: a path with a space pastes whole


def extra_install(extra: str) -> str:
    """The command that installs sssi-capture's ``extra`` (web, gphoto, v4l2) for this sssi."""
    root = Path(__file__).resolve().parents[1]
    return pip_install("-e " + shlex.quote(f"{root}[{extra}]") if (root / "pyproject.toml").is_file()
                       else shlex.quote(f"sssi-capture[{extra}]"))
