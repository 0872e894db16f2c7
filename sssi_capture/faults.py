"""Fault injection at the pipeline's stage boundaries, for the failure-path tests.

Off unless ``SSSI_INJECT_FAULT`` is set (read at import, so it reaches a daemon
process too), e.g. ``SSSI_INJECT_FAULT=registration:raise@3`` (the 4th time the
point is passed) or ``blurfill_worker:hang``. A ``raise`` raises
:class:`InjectedFault`; a ``hang`` blocks until the exposure that passed the point
is aborted (as a real blocked call returns once its camera or socket is closed),
then returns. When no fault is set, :func:`check` is one dict lookup.
"""
from __future__ import annotations

import os
import sys
import threading

#: The stage boundaries, in pipeline order.
POINTS = ("driver_open", "driver_frames", "ring_put", "ring_get", "registration", "warp_sum", "blurfill_worker",
          "blurfill_finish", "output_write", "event_emit")

#: Human names, for the error a user sees.
STAGE_NAMES = {"driver_open": "opening the camera", "driver_frames": "the camera's frames",
               "ring_put": "handing a frame to the stacker", "ring_get": "taking a frame from the ring buffer",
               "registration": "registration", "warp_sum": "warp and sum", "blurfill_worker": "the blur fill",
               "blurfill_finish": "finishing the blur fill", "output_write": "writing the result",
               "event_emit": "sending an event"}


class InjectedFault(RuntimeError):
    """Raised by an injected ``raise`` fault."""


def _parse(spec: str) -> dict[str, tuple[str, int]]:
    plan = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        point, _, rest = item.partition(":")
        kind, _, at = rest.partition("@")
        if point not in POINTS or kind not in ("raise", "hang"):
            raise ValueError(f"SSSI_INJECT_FAULT: {item!r}: use POINT:raise|hang[@N] with POINT one of {', '.join(POINTS)}")
        plan[point] = (kind, int(at or 0))
    return plan


_plan: dict[str, tuple[str, int]] = _parse(os.environ.get("SSSI_INJECT_FAULT", ""))
_passes: dict[str, int] = {}
_lock = threading.Lock()
_watched: list[threading.Event] = []  # abort events of running exposures: any set releases a hang
hung = threading.Event()  # set while an injected hang is holding a thread (tests wait for it)


def configure(spec: str) -> None:
    """Set the plan in-process (tests); ``""`` switches injection off."""
    global _plan
    with _lock:
        _plan = _parse(spec)
        _passes.clear()
    hung.clear()


def watch(abort: threading.Event) -> None:
    """Register an abort event (an exposure's, the daemon's): setting it releases injected hangs."""
    if _plan:
        with _lock:
            _watched.append(abort)


def unwatch(abort: threading.Event) -> None:
    with _lock:
        if abort in _watched:
            _watched.remove(abort)


def check(point: str) -> None:
    """Pass a stage boundary; raises or hangs if a fault is planned here."""
    if not _plan or point not in _plan:
        return
    kind, at = _plan[point]
    with _lock:
        n = _passes.get(point, 0)
        _passes[point] = n + 1
    if n != at:
        return
    if kind == "raise":
        raise InjectedFault(f"injected fault at {point}")
    hung.set()
    sys.stderr.write(f"sssi-fault: hanging at {point}\n")  # tests outside the process wait for this line
    sys.stderr.flush()
    while not any(e.is_set() for e in list(_watched)):
        threading.Event().wait(0.02)  # interruptible by Ctrl-C on the main thread
