"""The driver Protocol and what all drivers share."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterator, Protocol, runtime_checkable

from ..frames import Frame


class CameraError(RuntimeError):
    """A camera problem with a message that says what to do."""


class CameraDisconnected(CameraError):
    """The camera went away mid-burst; frames already delivered are still good."""


class UnsupportedSetting(CameraError):
    """The camera does not offer this setting or value."""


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


@dataclass
class DriverStats:
    captured: int = 0
    dropped: int = 0  # frames the camera or transport lost, as far as the driver can tell
    dropped_reasons: dict[str, int] = field(default_factory=dict)

    def drop(self, reason: str, n: int = 1) -> None:
        self.dropped += n
        self.dropped_reasons[reason] = self.dropped_reasons.get(reason, 0) + n


@runtime_checkable
class Driver(Protocol):
    """A camera that can take a burst.

    ``frames`` yields frames in capture order with ``t_start_s`` on the camera's
    clock (seconds); it raises :class:`CameraDisconnected` if the camera goes away.
    """

    name: str
    stats: DriverStats

    @property
    def is_open(self) -> bool: ...

    def open(self) -> None: ...

    def close(self) -> None: ...

    def __enter__(self) -> "Driver": ...

    def __exit__(self, *exc: object) -> None: ...

    def settings(self) -> dict[str, SettingInfo]: ...

    def configure(self, **values: Any) -> None: ...

    def frames(self, n_frames: int | None = None, total_s: float | None = None,
               exposure_s: float | None = None, interval_s: float | None = None) -> Iterator[Frame]: ...


class DriverBase:
    """Context-manager plumbing and settings checks shared by the drivers."""

    name = "driver"

    def __init__(self) -> None:
        self.stats = DriverStats()
        self._is_open = False

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        self._is_open = True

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
