"""Progress on the command line, one implementation for ``sssi stack``, ``expose`` and ``simulate``.

On a terminal it is a tqdm bar whose description names the stage (capturing and stacking,
blur fill, writing). Without one (a log file, a pipe, CI) it writes a plain line when the
frames pass another 10 % of the total, or 5 s after the last line, and one per stage, never
one per frame. ``quiet`` (``-q``) writes nothing. Messages (a rejected frame) go through
:meth:`Progress.note` so that they don't break the bar.
"""
from __future__ import annotations

import sys
import time
from typing import TextIO

CAPTURING = "capturing and stacking"
BLUR_FILL = "blur fill"
WRITING = "writing"


class Progress:
    """Frames done out of ``total`` (None: unknown), in stages.

    Parameters
    ----------
    total : int, optional
        Frames expected.
    quiet : bool
        Show nothing (notes too, except those marked ``always``).
    stream : file, optional
        Default ``sys.stderr``.
    tty : bool, optional
        Force terminal (bar) or plain-line output; default: whether ``stream`` is a terminal.
    every_s, step : float
        Plain-line output: a line at least every ``every_s`` seconds while frames come, and at
        every ``step`` fraction of ``total``.
    """

    def __init__(self, total: int | None = None, quiet: bool = False, stream: TextIO | None = None,
                 tty: bool | None = None, stage: str = CAPTURING, unit: str = "frames", every_s: float = 5.0,
                 step: float = 0.1):
        self.total = total or None
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.stage_name = stage
        self.unit = unit
        self.every_s = every_s
        self.step = step
        self.done = 0
        self.extra = ""
        self._t0 = time.monotonic()
        self._last_line = self._t0
        self._printed = 0  # frames the last plain line showed
        self._next_fraction = step
        self._bar = None
        self._drops = 0  # frames the ring dropped, said once (see on_event)
        if not quiet and self.tty:
            try:
                from tqdm import tqdm
            except ImportError as e:  # a broken install: the lines a pipe gets, and why there is no bar
                from .install import pip_install

                self.stream.write(f"sssi: no progress bar: tqdm is missing ({e}); {pip_install('tqdm')} (or "
                                  "reinstall sssi-capture); progress as lines meanwhile\n")
                self.stream.flush()
                return
            self._bar = tqdm(total=self.total, desc=stage, unit=unit.rstrip("s") or "it", file=self.stream,
                             dynamic_ncols=True, leave=True, mininterval=0.1)

    # ------------------------------------------------------------------ frames
    def update(self, done: int, total: int | None = None, extra: str = "") -> None:
        """``done`` frames so far (absolute), optionally a better ``total`` and a short status."""
        if total and total != self.total:
            self.total = total
            if self._bar is not None:
                self._bar.total = total
        self.done, self.extra = done, extra
        if self.quiet:
            return
        if self._bar is not None:
            if extra:
                self._bar.set_postfix_str(extra, refresh=False)
            self._bar.update(done - self._bar.n)  # redrawn at most every mininterval
            return
        now = time.monotonic()
        due = now - self._last_line >= self.every_s
        if self.total:
            if done >= self.total:
                due = due or self._next_fraction <= 1.0 + 1e-9
                self._next_fraction = 2.0  # the last line is the 100 % one
            elif done / self.total >= self._next_fraction - 1e-9:
                due = True
                while done / self.total >= self._next_fraction - 1e-9:
                    self._next_fraction += self.step
        if due:
            self._line()

    def _line(self) -> None:
        self._last_line = time.monotonic()
        self._printed = self.done
        pct = f" ({100 * self.done / self.total:.0f} %)" if self.total else ""
        of = f"/{self.total}" if self.total else ""
        extra = f", {self.extra}" if self.extra else ""
        self.stream.write(f"sssi: {self.stage_name}: {self.done}{of} {self.unit}{pct}{extra}, "
                          f"{self._last_line - self._t0:.1f} s\n")
        self.stream.flush()

    # ------------------------------------------------------------------ stages and messages
    def stage(self, name: str) -> None:
        """A new stage (blur fill, writing): the bar says so; without a terminal, one line."""
        if name == self.stage_name:
            return
        self.stage_name = name
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.set_description_str(name, refresh=True)
            return
        if self.done > self._printed:  # where the frames ended (fewer than expected, say), before the next stage
            self._line()
        self._last_line = time.monotonic()
        self.stream.write(f"sssi: {name} ({self._last_line - self._t0:.1f} s)\n")
        self.stream.flush()

    def note(self, message: str, always: bool = False) -> None:
        """A line of its own (above the bar on a terminal)."""
        if self.quiet and not always:
            return
        if self._bar is not None:
            self._bar.write(message, file=self.stream)
        else:
            self.stream.write(message + "\n")
            self.stream.flush()

    def on_event(self, kind: str, data: dict, final: bool = False) -> None:
        """What an exposure's events (in-process or from the daemon) show, but for ``progress``,
        whose line each command words itself: rejections, stages, and error reports."""
        if kind == "frame_aligned" and not data["accepted"]:
            file = data.get("file")  # frames go in capture order: seq is not the file's number
            which = f"{data['seq']} ({file})" if file and file not in str(data.get("detail")) else data["seq"]
            self.note(f"sssi: frame {which} rejected: {data['reason']}: {data['detail']}")
        elif kind == "closing":  # said only when a frame was accepted (Exposure._finish): else nothing closes
            runs = data.get("blur_fill") != "off" and not data.get("blur_fill_skipped")
            self.stage(BLUR_FILL if runs else WRITING)
        elif kind == "writing":
            self.stage(WRITING)
        elif kind == "stack_restarted":  # a slew on a star field: the stack so far is written
            path = (data.get("paths") or {}).get("tiff") or (data.get("paths") or {}).get("fits")
            self.note(f"sssi: {data.get('message')}" + (f": {path}" if path else ""), always=True)
        elif kind == "waiting":  # the camera waits for its trigger: once a wait, so that it is not taken for a hang
            self.note(f"sssi: {trigger_wait_words(data)}", always=True)
        elif kind == "error" and not final and data.get("code") == "frame_dropped":
            # One line for the first, a count at the end: a camera faster than the stacker drops
            # hundreds (the sidecar's dropped.ring_seqs lists them all).
            self._drops += 1
            if self._drops == 1:
                self.note(f"sssi: frame {data.get('seq')} dropped: {data.get('message')} (any more are counted at the end)",
                          always=True)
        elif kind == "error" and not final:  # a report; the exposure goes on or ends with a result
            self.note(f"sssi: {data.get('message', data.get('code'))}", always=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        if self._drops > 1:
            self.stream.write(f"sssi: {self._drops} frames dropped in all, the stacker behind the camera "
                              "(their numbers: the sidecar's dropped.ring_seqs)\n")
            self.stream.flush()
            self._drops = 0

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def trigger_wait_words(w: dict) -> str:
    """What a camera waits for, from its driver's ``waiting_for`` (``sssi expose``'s note, ``sssi status``):
    ``the camera waits for a trigger on Line0 (TriggerMode=On), without limit (trigger_wait_s=0)``."""
    limit = f"for up to {w['limit_s']:g} s (trigger_wait_s)" if w.get("limit_s") else "without limit (trigger_wait_s=0)"
    return f"the camera waits for a trigger on {w['trigger_source']} (TriggerMode=On), {limit}"
