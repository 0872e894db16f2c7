"""Daemon settings: a TOML file, then ``SSSI_*`` environment variables, then flags (later wins).

Unknown keys are errors that name the key. Network exposure is refused unless CURVE
keys are configured (see ``CurveSettings``).
"""
from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, InitSettingsSource, PydanticBaseSettingsSource, SettingsConfigDict

from ..blurfill import BlurConfig
from ..denoise import DenoiseConfig
from ..capture import PipelineConfig
from ..sim.camera import FaultPlan
from ..ringbuffer import OverflowPolicy
from ..sim.scene import SimConfig
from ..stacker import StackConfig
from ..calibrate import CalibrationConfig
from .paths import default_runtime_dir  # noqa: F401  (where it used to live)


def _default_sim() -> SimConfig:
    return SimConfig(width=960, height=540, color=True, sprite=True, rotator=True, sprite_speed_px_s=300,
                     exposure_s=0.01, interval_s=0.04)


class FakeCameraSettings(BaseModel):
    """The simulated camera used by ``--camera fake`` (test mode)."""

    model_config = ConfigDict(extra="forbid")

    sim: SimConfig = Field(default_factory=_default_sim)
    realtime: bool = True
    prerender: int = Field(0, ge=0, le=2000)
    faults: FaultPlan = Field(default_factory=FaultPlan)


class CurveSettings(BaseModel):
    """ZeroMQ CURVE: the server's secret certificate and a folder of allowed clients' public ones
    (``zmq.auth.create_certificates`` makes both)."""

    model_config = ConfigDict(extra="forbid")

    server_secret_file: Path
    clients_dir: Path


def _is_loopback_endpoint(ep: str) -> bool:
    if not ep.startswith("tcp://"):
        return ep.startswith(("ipc://", "inproc://"))
    host = ep[len("tcp://"):].rsplit(":", 1)[0].strip("[]")
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # an interface name or '*': network-facing


def parse_http_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6, or ``PORT`` alone for 127.0.0.1) for the live-view page."""
    host, sep, port = text.strip().rpartition(":")
    if not sep:
        host, port = "127.0.0.1", text.strip()
    host = host.strip("[]") or "127.0.0.1"
    if host == "localhost":
        host = "127.0.0.1"
    try:
        ipaddress.ip_address(host)
        p = int(port)
    except ValueError:
        raise ValueError(f"http {text!r}: give HOST:PORT with an IP address, e.g. 127.0.0.1:8080 (this machine only), "
                         "0.0.0.0:8080 (every network, needs http_token) or this machine's LAN address") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"http {text!r}: port must be 0-65535 (0: any free port)")
    return host, p


def http_is_loopback(host: str) -> bool:
    return ipaddress.ip_address(host).is_loopback


# The parsed config file while load_settings() builds the settings (pydantic-settings asks for
# sources through a classmethod, so the file cannot be passed in any other way).
_FILE_VALUES: dict[str, Any] | None = None


class DaemonSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SSSI_", env_nested_delimiter="__", extra="forbid")

    camera: str = "fake"
    bind: str | None = None
    events: str | None = None
    output_dir: Path = Path("sssi-output")
    runtime_dir: Path = Field(default_factory=default_runtime_dir)
    pid_file: Path | None = None
    log_level: str = Field("info", pattern="^(debug|info|warning|error)$")
    frame_timeout_s: float = Field(10.0, gt=0, le=3600)
    ring_capacity: int = Field(32, ge=1, le=4096)
    ring_policy: OverflowPolicy = OverflowPolicy.BLOCK
    preview_interval_s: float = Field(1.0, ge=0, description="0 disables live previews")
    heartbeat_s: float = Field(1.0, gt=0)
    shutdown_grace_s: float = Field(30.0, gt=0)
    drain_budget_s: float = Field(0.25, ge=0, le=60, description="after an abort, frames already captured are "
                                  "stacked for at most this long; the rest are reported as not stacked")
    fake: FakeCameraSettings = Field(default_factory=FakeCameraSettings)
    curve: CurveSettings | None = None
    http: str | None = Field(None, description="HOST:PORT of the live-view page (off by default); beyond "
                             "loopback only with http_token")
    http_token: SecretStr | None = Field(None, description="access token for the page; without one a new token is "
                                         "made at each start (loopback only)")
    stack: StackConfig = Field(default_factory=StackConfig)
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)
    blur: BlurConfig = Field(default_factory=BlurConfig)
    denoise: DenoiseConfig = Field(default_factory=DenoiseConfig)
    format: Literal["tiff", "fits"] = Field("tiff", description="the result's file: linear TIFF (ICC profile, "
                                            "EXIF) or FITS (float32, EXPTIME, DATE-OBS, per-frame table)")

    @classmethod
    def settings_customise_sources(cls, settings_cls: type[BaseSettings], init_settings: PydanticBaseSettingsSource,
                                   env_settings: PydanticBaseSettingsSource, dotenv_settings: PydanticBaseSettingsSource,
                                   file_secret_settings: PydanticBaseSettingsSource):
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        if _FILE_VALUES is not None:
            sources.append(InitSettingsSource(settings_cls, init_kwargs=_FILE_VALUES))
        return tuple(sources)

    @field_validator("http_token")
    @classmethod
    def _token_shape(cls, v: SecretStr | None) -> SecretStr | None:
        if v is not None and not (len(v.get_secret_value()) >= 16 and
                                  all(ch.isascii() and (ch.isalnum() or ch in "-_.~") for ch in v.get_secret_value())):
            raise ValueError("use at least 16 letters, digits, '-', '_', '.' or '~', for example the output of "
                             "python3 -c 'import secrets; print(secrets.token_urlsafe(24))'")
        return v

    @property
    def pipeline(self) -> PipelineConfig:
        return PipelineConfig(stack=self.stack, calibration=self.calibration, blur=self.blur, denoise=self.denoise,
                              ring_capacity=self.ring_capacity,
                              ring_policy=self.ring_policy, frame_timeout_s=self.frame_timeout_s,
                              preview_every_s=self.preview_interval_s, drain_budget_s=self.drain_budget_s,
                              output_format=self.format)

    @model_validator(mode="after")
    def _endpoints(self) -> "DaemonSettings":
        if self.bind is None:
            self.bind = f"ipc://{self.runtime_dir}/cmd.sock"
        if self.events is None:
            self.events = f"ipc://{self.runtime_dir}/events.sock"
        for ep in (self.bind, self.events):
            if not ep.startswith(("tcp://", "ipc://")):
                raise ValueError(f"endpoint {ep!r} must start with tcp:// or ipc://")
            if not _is_loopback_endpoint(ep) and self.curve is None:
                raise ValueError(f"refusing to bind {ep} beyond this machine without CURVE keys: set [curve] "
                                 "server_secret_file and clients_dir, or bind to ipc:// or 127.0.0.1")
        if self.http is not None:
            host, _port = parse_http_address(self.http)
            if not http_is_loopback(host) and self.http_token is None:
                raise ValueError(f"refusing to serve the live-view page on {self.http} beyond this machine without an "
                                 "access token: set http_token (or SSSI_HTTP_TOKEN), or use 127.0.0.1:PORT")
            if self.curve is not None:
                raise ValueError("http: the live-view page talks to the daemon's own sockets, which CURVE closes to it; "
                                 "leave [curve] out (bind commands to ipc://, the default) to use http")
            if "preview_interval_s" not in self.model_fields_set:
                self.preview_interval_s = 0.5  # the page refreshes at least twice a second
        return self


class SettingsError(ValueError):
    pass


_UNITS = {"_s": "seconds", "_px": "pixels", "_db": "dB", "_deg": "degrees", "_dps": "degrees per second",
          "_hz": "hertz"}


def _unit_hint(loc: str, given: Any) -> str:
    """The unit is in the key's name, never in its value: ``frame_timeout_s = 10``, not ``"10s"``."""
    key = loc.rsplit(".", 1)[-1]
    unit = next((u for suffix, u in _UNITS.items() if key.endswith(suffix)), None)
    if unit is None:
        return ""
    example = 10
    if unit == "seconds" and isinstance(given, str):
        from ..notation import NotationError, parse_seconds

        try:  # the words the user meant, as a number: "500ms" -> 0.5, not an example 20 times as long
            example = round(parse_seconds(given, key), 9)
        except NotationError:
            pass
    return f" (its unit, {unit}, is in its name: write a plain number, e.g. {key} = {example:g}, not {given!r})"


def load_settings(config_file: str | Path | None = None, **flags: Any) -> DaemonSettings:
    """Settings from ``config_file`` (TOML), ``SSSI_*`` variables and ``flags``; errors name the key."""
    global _FILE_VALUES
    values = None
    if config_file is not None:
        p = Path(config_file)
        if not p.is_file():
            raise SettingsError(f"config file {p} not found")
        try:
            import tomllib
        except ImportError:  # Python 3.10: the same parser, as the tomli package
            import tomli as tomllib
        try:
            values = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as e:
            raise SettingsError(f"config file {p} is not valid TOML: {e}") from None
    _FILE_VALUES = values
    try:
        return DaemonSettings(**{k: v for k, v in flags.items() if v is not None})
    except ValidationError as e:
        msgs = []
        for err in e.errors():
            loc = ".".join(str(x) for x in err["loc"])
            msg = err["msg"].removeprefix("Value error, ")
            if err["type"] in ("float_parsing", "int_parsing", "float_type", "int_type") and loc:
                msg += _unit_hint(loc, err.get("input"))
            msgs.append(f"unknown setting {loc!r}" if err["type"] == "extra_forbidden" else
                        f"{loc}: {msg}" if loc else msg)
        raise SettingsError("; ".join(msgs)) from None
    finally:
        _FILE_VALUES = None
