"""Command-line words shared by ``sssi`` and its client verbs: argparse number types that name
a bad flag, the request fields as the flags that set them, and pydantic errors in those words.
(No pydantic import here: the client verbs start without it.)"""
from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pydantic import ValidationError


def _number(kind, low: float, inclusive: bool):
    """An argparse type: a number above ``low`` (or at least it), so a bad flag is named by argparse."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a{'n integer' if kind is int else ' number'}") from None
        if v < low or (v == low and not inclusive) or v != v:
            raise argparse.ArgumentTypeError(f"must be {'at least' if inclusive else 'more than'} {low:g}, got {text}")
        return v
    return parse


def align_to_arg(text: str) -> str:
    """``--align-to``: background, subject or subject:X,Y,W,H (a bad box is a usage error naming the form)."""
    from .notation import parse_align_to

    try:
        parse_align_to(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text.strip()


def seconds_arg(text: str) -> float:
    """A time in seconds as photographers write it (``1/100``, ``0.01``, ``10ms``, ``2"``), as
    ``config set exposure_s=`` takes it; a bad one is a usage error saying how to write it."""
    from .notation import NotationError, parse_seconds

    try:
        if float(text) <= 0:  # a plain number: said as the other number flags say it
            return positive_float(text)
    except ValueError:
        pass
    try:
        return parse_seconds(text, "")
    except NotationError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("=")) from None


positive_int = _number(int, 1, True)
positive_float = _number(float, 0, False)
non_negative_int = _number(int, 0, True)

#: Request fields as the user typed them, for error messages.
FLAG_NAMES = {"n_frames": "--frames", "total_s": "--seconds", "exposure_s": "--exposure-s",
              "interval_s": "--interval-s", "name": "--name", "bits": "--bits", "blur_fill": "--blur-fill",
              "align_to": "--align-to"}


def explain(e: ValidationError, flags: dict[str, str] = FLAG_NAMES, unknown: str | None = None,
            most: int | None = None) -> str:
    """A pydantic error in the user's words: flag names, no "Value error," prefix, a model's own
    rule (no field) in its own words; ``unknown``: the words for a field the model does not have;
    ``most``: at most that many of the errors."""
    parts = []
    for err in e.errors()[:most]:
        loc = ".".join(str(x) for x in err["loc"])
        msg = unknown if unknown and err["type"] == "extra_forbidden" else err["msg"].removeprefix("Value error, ")
        for field, flag in flags.items():
            msg = msg.replace(field, flag)
        parts.append(f"{flags.get(loc, loc)}: {msg}" if loc else msg)
    return "; ".join(parts)
