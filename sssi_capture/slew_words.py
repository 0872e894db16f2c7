"""The frames a star-field slew's earlier stacks (``NAME_partN``) hold, in words beside the last stack's
count: "5 of 13 frames stacked" alone reads as 8 rejected when 6 are in ``NAME_part1``. Plain Python:
``sssi expose`` (the client) imports it without the pipeline's numpy and OpenCV."""
from __future__ import annotations

from typing import Any


def segments_note(summary: dict[str, Any]) -> str:
    """``" (6 more in night_part1)"`` from the summary's ``frames_in_segments`` (name: frames stacked, in
    order); empty without segments.

    Parameters
    ----------
    summary : dict
        An exposure's summary (the sidecar less its records), as ``sssi stack`` and ``result`` have it.

    Returns
    -------
    str
        The note, with its leading space, or ``""``.
    """
    parts = summary.get("frames_in_segments") or {}
    if not parts:
        return ""
    return " (" + ", ".join(f"{n} more in {name}" for name, n in parts.items()) + ")"
