"""The driver Protocol and what all drivers share: the burst loop (``DriverBase.frames``)."""
from __future__ import annotations

import logging
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Iterator, Protocol, runtime_checkable

from ..frames import Frame

log = logging.getLogger(__name__)


class CameraError(RuntimeError):
    """A camera problem with a message that says what to do."""


class CameraDisconnected(CameraError):
    """The camera went away mid-burst; frames already delivered are still good."""


class UnsupportedSetting(CameraError):
    """The camera does not offer this setting or value."""


class BadInput(CameraError):
    """An offline input that cannot be stacked as one burst (a file of another kind mid-folder): the
    user's to fix, so nothing is written, not a partial result of the frames before it."""


@dataclass
class SettingInfo:
    """What a camera offers for one setting, in our names and units."""

    name: str  # e.g. "exposure_s", "gain_db", "iso"
    kind: str  # "float", "int", "choice", "str"
    value: Any = None
    min: float | None = None
    max: float | None = None
    choices: list[Any] | None = None
    readonly: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v is not None}


def names_hint(name: str, names) -> str:
    """The valid names for an error message: all of them when few, else the closest and where to see all."""
    import difflib

    names = sorted(names)
    if len(names) <= 30:
        return ", ".join(names) or "none"
    close = difflib.get_close_matches(name, names, n=5, cutoff=0.5)
    return (f"closest: {', '.join(close)}; " if close else "") + f"all {len(names)}: `sssi config list`"


def no_frame_limit_s(floor_s: float, period_s: float | None, exposure_s: float | None) -> float:
    """How long a burst goes without a frame before its camera counts as stalled or gone: ``floor_s``,
    and at least two frame periods or exposures (a frame every 12 s is a slow camera, not a lost one).
    The one rule of the drivers' own watchdogs and the exposure's stall limit."""
    return max(floor_s, 2.0 * max(period_s or 0.0, exposure_s or 0.0))


@dataclass
class DriverStats:
    captured: int = 0
    dropped: int = 0  # frames the camera or transport lost, as far as the driver can tell
    dropped_reasons: dict[str, int] = field(default_factory=dict)
    # A recording (a folder, a video) ran out: the burst is whole, however many frames its
    # count promised (a video's frame count is the container's estimate).
    source_ended: bool = False

    def drop(self, reason: str, n: int = 1) -> None:
        self.dropped += n
        self.dropped_reasons[reason] = self.dropped_reasons.get(reason, 0) + n


@dataclass(frozen=True)
class Burst:
    """One burst as the base loop runs it, for a driver's :meth:`DriverBase._raw_frames`."""

    n_frames: int | None  # at most this many frames; None: until the source ends (a recording)
    total_s: float | None  # no frame is waited for that could not start within this, from the first
    period_s: float  # the shortest time from one frame's start to the next's


@runtime_checkable
class Driver(Protocol):
    """A camera that can take a burst.

    ``frames`` yields frames in capture order, numbered ``seq`` 0, 1, 2 ... as delivered, with
    ``t_start_s`` on the camera's clock, in seconds from the first frame; it raises
    :class:`CameraDisconnected` if the camera goes away. ``interrupt`` may be called from any
    thread: a running ``frames`` iterator then ends (returns, no exception) within 0.5 s, even
    while it is waiting for the camera.
    """

    name: str
    stats: DriverStats
    live: bool  # frames are taken now, so the exposure's start is when they were (False: a recording)

    @property
    def is_open(self) -> bool: ...

    def open(self) -> None: ...

    def close(self) -> None: ...

    def __enter__(self) -> "Driver": ...

    def __exit__(self, *exc: object) -> None: ...

    def settings(self) -> dict[str, SettingInfo]: ...

    def identity(self) -> dict[str, str]: ...

    def configure(self, **values: Any) -> None: ...

    def frames(self, n_frames: int | None = None, total_s: float | None = None,
               exposure_s: float | None = None, interval_s: float | None = None) -> Iterator[Frame]: ...

    def interrupt(self) -> None: ...


class DriverBase:
    """Context-manager plumbing, settings checks and the burst loop shared by the drivers.

    :meth:`frames` is a template method: it configures the camera for the burst, works out how
    many frames it takes, numbers the frames it delivers (``seq``) and puts their times relative
    to the first, and stops at ``n_frames``, at ``total_s`` or on :meth:`interrupt`. A driver
    supplies only the camera's parts:

    - :meth:`_begin_burst`: note what decoding this burst needs; return the frame period;
    - :meth:`_raw_frames`: a generator of the camera's buffers in capture order. Each buffer is
      yielded inside the ``with`` block that gives it back to the camera, so closing the
      generator (the burst ending, however it ends) always returns it. Every wait for the camera
      lasts at most :attr:`wait_slice_s`, and the generator ends once :attr:`interrupted`;
    - :meth:`_to_frame`: one buffer's pixels, as a :class:`Frame` with ``t_start_s`` on the
      camera's clock (its ``seq`` is replaced), or None for an unusable buffer (the driver
      counts the drop). By default the buffers are finished frames already.

    Where the defaults don't fit: :meth:`_configure_burst` (by default a burst's exposure and
    interval are set for it, in :meth:`settings_restored`; the simulated camera keeps them to the burst
    without touching its settings), :meth:`_snapshot`/:meth:`_restore` (what a put-back reads and sets),
    :meth:`_burst_length` (a recording ends by itself), or :meth:`_frames` (gphoto's come from triggers).
    """

    name = "driver"
    live = True  # a camera: its frames are taken during the exposure
    wait_slice_s = 0.2  # the longest a driver waits for its camera without looking at interrupt()

    def __init__(self) -> None:
        self.stats = DriverStats()
        self._is_open = False
        self._interrupt = threading.Event()
        # What configure set in settings_restored(); what a put-back missed; the blocks running (nested).
        self._touched, self._pending, self._blocks = set(), {}, 0
        self._not_put_back: dict[str, Any] = {}  # the camera's own values it is not at now: a put-back failed

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        self._is_open = True  # a driver's own open calls this last: the camera answers
        self._restore_settings()
        self._put_back_pending()

    def _restore_settings(self) -> None:
        """At open, before a missed put-back is made: set again what a restarted camera lost (Aravis)."""

    def close(self) -> None:
        self._is_open = False

    @property
    def is_open(self) -> bool:
        return self._is_open

    def _require_open(self) -> None:
        if not self._is_open:
            raise CameraError(f"{self.name} camera is not open; use `with driver:` or call open() first")

    def settings(self) -> dict[str, SettingInfo]:
        return {}

    def identity(self) -> dict[str, str]:
        """The camera's ``make`` and ``model`` as the driver knows them, for the result's EXIF and FITS
        INSTRUME where the frames carry none of their own (a machine-vision camera's). Known from
        open on, without asking the camera: the result is written after it may have gone."""
        return {}

    def waiting_for(self) -> dict[str, Any] | None:
        """What a running burst waits for beyond its frames, for ``status`` (a GenICam camera's line trigger);
        None: nothing. Read from any thread."""
        return None

    def frame_wait_s(self, limit_s: float) -> float:
        """How long the running burst may go without a frame before the exposure calls its camera stalled:
        ``limit_s``, the exposure's own, unless the user let the driver wait longer (a trigger wait)."""
        return limit_s

    #: What the camera's own setting names are called ("gphoto2 widget", "GenICam feature"); None: no own names.
    native_kind: str | None = None

    def native_settings(self) -> dict[str, SettingInfo]:
        """Every setting in the camera's own names (gphoto2 widgets, GenICam features), read from it."""
        return {}

    def configure_native(self, values: dict[str, Any]) -> None:
        """Set settings by the camera's own names, values as the user wrote them (text)."""
        if values:
            raise UnsupportedSetting(f"the {self.name} camera has no settings of its own beyond ours; "
                                     f"it offers: {', '.join(sorted(self.settings())) or 'none'}")

    def check_settings(self, values: dict[str, Any]) -> None:
        """Reject unknown names and out-of-range values before touching the camera."""
        offered = self.settings()
        for key, val in values.items():
            info = offered.get(key)
            if info is None:
                raise UnsupportedSetting(
                    f"{self.name} camera has no setting {key!r}; it offers: {', '.join(sorted(offered)) or 'none'}")
            if info.readonly:
                raise UnsupportedSetting(f"{key} is read-only on the {self.name} camera")
            if info.choices is not None and val not in info.choices:
                raise UnsupportedSetting(f"{key}={val!r} not offered; choose one of {info.choices}")
            if info.min is not None and val < info.min or info.max is not None and val > info.max:
                raise UnsupportedSetting(f"{key}={val!r} out of range [{info.min}, {info.max}]")

    @staticmethod
    def burst_length(n_frames: int | None, total_s: float | None, interval_s: float) -> int:
        if n_frames is not None:
            return int(n_frames)
        if total_s is not None:
            return max(1, int(round(total_s / interval_s)))
        raise CameraError("give n_frames or total_s for a burst")

    # ------------------------------------------------------------------ interrupt
    def interrupt(self) -> None:
        """End the running burst from any thread: ``frames()`` returns within 0.5 s, no exception."""
        self._interrupt.set()

    @property
    def interrupted(self) -> bool:
        return self._interrupt.is_set()

    def _sleep(self, seconds: float) -> bool:
        """Sleep, waking at once on :meth:`interrupt`; False if it was interrupted."""
        return not self._interrupt.wait(seconds) if seconds > 0 else not self._interrupt.is_set()

    # ------------------------------------------------------------------ the burst loop
    def frames(self, n_frames: int | None = None, total_s: float | None = None,
               exposure_s: float | None = None, interval_s: float | None = None) -> Iterator[Frame]:
        """A burst: ``n_frames`` frames, or as many as fit in ``total_s`` seconds.

        ``exposure_s`` and ``interval_s`` set the burst's exposure and frame interval first.
        """
        self._interrupt.clear()  # a new burst: an interrupt() of the one before is spent
        self.stats = DriverStats()  # drops are counted per burst (the sidecar reports this burst's)
        return self._unless_interrupted(self._frames(n_frames, total_s, exposure_s, interval_s))

    def _unless_interrupted(self, burst: Iterator[Frame]) -> Iterator[Frame]:
        # Interrupted before the first frame was asked for (an abort that came first): the burst
        # never starts, so no setting is written and no shutter fires, whatever the driver's loop.
        if self.interrupted:
            burst.close()
            return
        yield from burst

    def _frames(self, n_frames, total_s, exposure_s, interval_s) -> Iterator[Frame]:
        self._require_open()
        with self.settings_restored([k for k, v in (("exposure_s", exposure_s), ("interval_s", interval_s)) if v]):
            self._configure_burst(exposure_s, interval_s)
            yield from self._burst(n_frames, total_s)

    def _burst(self, n_frames, total_s) -> Iterator[Frame]:
        period_s = self._begin_burst()
        n = self._burst_length(n_frames, total_s, period_s)
        if n is not None and n <= 0:
            return
        raw = self._raw_frames(Burst(n, total_s, period_s))
        t0_s = None
        seq = 0
        try:
            for item in raw:
                if self.interrupted:
                    return
                fr = self._to_frame(item)
                if fr is None:
                    continue
                t_s = fr.t_start_s
                t0_s = t_s if t0_s is None else t0_s
                self.stats.captured += 1
                yield fr.replace(seq=seq, t_start_s=t_s - t0_s)
                seq += 1
                if seq == n or self.interrupted:
                    return
                if total_s is not None and t_s - t0_s + period_s > total_s:
                    return  # the next frame could not start in time: don't wait for it
        finally:
            raw.close()  # the driver's with blocks give its buffers back, its finally stops the stream

    # ------------------------------------------------------------------ settings put back
    @contextmanager
    def settings_restored(self, names: list[str] | None = None) -> Iterator[None]:
        """Put back, however the block ends, what it set (``_note_set``) of our settings ``names`` (None: all), as
        python-gphoto2's examples do; the rest may have been changed by hand. The one rule for deferring: a camera
        gone (the block ended with :class:`CameraDisconnected`, or it is closed) is not tried (a GigE one costs
        seconds of retries); it gets them at its next open or block, whichever comes first."""
        self._put_back_pending()
        saved, self._touched, gone = self._snapshot(names), set(), False
        self._blocks += 1  # a camera opened again inside (Aravis) leaves a pending put-back to the end
        try:
            yield
        except CameraDisconnected:
            gone = True
            raise
        finally:
            self._blocks -= 1
            if saved.keys() & self._touched:
                self._put_back({k: v for k, v in saved.items() if k in self._touched}, gone)
            if not gone and self.is_open:
                self._put_back_pending()  # deferred from inside the block: the burst ran as it began

    def _note_set(self, names) -> None:
        """``configure`` notes what it sets: put back after the block; a missed put-back of it is void."""
        self._touched.update(names)
        self._void_put_back(names)

    def _void_put_back(self, names) -> None:
        """Our settings ``names`` were set (by ours or by the camera's own names): the user's own now, so a missed
        or pending put-back of them is void."""
        self._pending = {k: v for k, v in self._pending.items() if k not in names}
        self._not_put_back = {k: v for k, v in self._not_put_back.items() if k not in names}

    def not_put_back(self) -> dict[str, Any]:
        """The camera's own settings a put-back could not set (left at a burst's), as ``sssi config set`` takes
        them (name: value); empty once put back or set again. For the exposure's summary and ``status``."""
        return dict(self._not_put_back)

    def _snapshot(self, names: list[str] | None) -> dict[str, Any]:
        """Our settings ``names`` (None: all) as they are now, as :meth:`_restore` sets them."""
        now = self.settings() if names is None or names else {}
        return {k: i.value for k, i in now.items() if (names is None or k in names) and i.value is not None}

    def _restore(self, values: dict[str, Any]) -> None:
        """Set values :meth:`_snapshot` read back on the camera: in one call (checked together), else, refused,
        each on its own, so that one the camera refuses leaves the others put back. The error then says which
        were not (``e.not_put_back``, as :meth:`_put_back` reads it)."""
        try:
            self.configure(**values)
            return
        except CameraDisconnected:
            raise  # none could be set
        except CameraError as e:
            refused = e
        left = dict(values)
        taken = True
        while left and taken:  # another pass: one refused before may fit now (an exposure and its frame period)
            taken = False
            for name in list(left):
                try:
                    self.configure(**{name: left[name]})
                except CameraDisconnected as e:
                    e.not_put_back = set(left)
                    raise
                except CameraError as e:
                    refused = e
                    continue
                del left[name]
                taken = True
        if left:
            refused.not_put_back = set(left)
            raise refused

    def _put_back(self, values: dict[str, Any], gone: bool = False) -> bool:
        """Set ``values`` back (the camera gone: later); False, said, if they were not."""
        try:
            if gone or not self.is_open:
                raise CameraDisconnected("the camera is gone")
            self._restore(values)
            self._not_put_back = {k: v for k, v in self._not_put_back.items() if k not in values}
            return True
        except Exception as e:  # said, never raised: it would replace the block's own error (GLib.Error, OSError)
            later = isinstance(e, CameraDisconnected)
            # A driver's _restore that set some before it failed says which it did not (``e.not_put_back``).
            left = {k: v for k, v in values.items() if k in getattr(e, "not_put_back", values)}
            self._not_put_back = {k: v for k, v in self._not_put_back.items() if k in left or k not in values}
            self._pending = {**left, **self._pending} if later else self._pending  # an earlier one's is its own
            self._not_put_back = {**left, **self._not_put_back}
            if done := [k for k in values if k not in left]:
                log.info("put the %s camera's %s back", self.name, ", ".join(done))
            log.warning("could not put the %s camera's %s back (%s); %s", self.name,  # the one report of it
                        ", ".join(f"{k}={v}" for k, v in left.items()), e,
                        "put back when it is opened again" if later else "set them again (`sssi config set`)")
            return False

    def _put_back_pending(self) -> None:
        if self._blocks:  # not under a running burst: its frames are taken as the camera was when it began
            return
        pending, self._pending = self._pending, {}  # what a put-back could not set: the camera was gone
        if pending and self._put_back(pending):
            log.info("put the %s camera's %s back (a burst could not: it was gone)", self.name, ", ".join(pending))

    # ------------------------------------------------------------------ the camera's parts
    def _configure_burst(self, exposure_s: float | None, interval_s: float | None) -> None:
        """Set the burst's exposure and interval, in one call: both are checked before either is set."""
        values = {k: v for k, v in (("exposure_s", exposure_s), ("interval_s", interval_s)) if v is not None}
        if values:
            self.configure(**values)

    def _begin_burst(self) -> float:
        """Note what decoding this burst needs; return the frame period in seconds."""
        raise NotImplementedError

    def _burst_length(self, n_frames: int | None, total_s: float | None, period_s: float) -> int | None:
        """Frames to take; None: until the source ends."""
        return self.burst_length(n_frames, total_s, period_s)

    def _raw_frames(self, burst: Burst) -> Iterator[Any]:
        """The camera's buffers in capture order, each held until the loop asks for the next."""
        raise NotImplementedError

    def _to_frame(self, raw: Any) -> Frame | None:
        """One buffer as a frame on the camera's clock; None if it is unusable."""
        return raw
