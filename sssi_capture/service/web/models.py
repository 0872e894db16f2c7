"""Every message the web side sends or takes, as a pydantic model with unknown fields refused.

Three wires: the daemon's (its replies and events, docs/protocol.md), the launcher's (the
settings the daemon hands the web process on its stdin) and the browser's (API bodies and
answers, and the messages pushed over the WebSocket). Units are in the names.
"""
from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---------------------------------------------------------------------- daemon -> web launcher
class WebConfig(Strict):
    """What the daemon tells the web process, as one JSON line on its stdin (then stdin stays
    open: its end means the daemon is gone)."""

    command: str = Field(..., description="the daemon's command endpoint")
    events: str = Field(..., description="the daemon's event endpoint")
    output_dir: str = Field(..., description="absolute; downloads are confined to it")
    token: str = Field(..., min_length=16, repr=False)
    fd: int = Field(..., ge=0, description="the listening socket, bound by the daemon")
    page_url: str
    cookie_name: str = Field(..., pattern=r"^[A-Za-z0-9_]+$")
    cookie_max_age_s: int | None = Field(None, gt=0, description="None: a browser-session cookie")
    log_level: str = "info"
    version: str = "?"
    max_browsers: int = Field(16, ge=1, le=1000)
    stall_timeout_s: float = Field(5.0, gt=0, description="a browser that takes longer to take one message is dropped")
    max_queued_messages: int = Field(5000, ge=10)
    command_timeout_s: float = Field(5.0, gt=0)


# ---------------------------------------------------------------------- daemon -> web (protocol v1)
class DaemonErrorBody(Strict):
    code: str
    message: str


class DaemonRequest(Strict):
    """A command to the daemon; its ``args`` are checked by the daemon's own models."""

    v: Literal[1]
    id: str
    cmd: str
    args: dict[str, Any]


class DaemonReply(Strict):
    v: Literal[1]
    id: str | None
    ok: bool
    result: dict[str, Any] | None = None
    error: DaemonErrorBody | None = None


class DaemonEvent(Strict):
    v: Literal[1]
    type: str
    id: str | None
    seq: int
    t: float
    final: bool = False
    data: dict[str, Any]


# ---------------------------------------------------------------------- browser -> web
class AbortBody(Strict):
    """``POST /api/abort`` takes an empty JSON object."""


class StopBody(Strict):
    """``POST /api/stop`` takes an empty JSON object (a live session's end: the result is complete)."""


class PageRequest(Strict):
    """The only message a page may send on its WebSocket (it needs none; anything else closes it)."""

    type: Literal["ping"]


# ---------------------------------------------------------------------- web -> browser
class ApiErrorBody(Strict):
    code: str
    message: str


class ApiError(Strict):
    error: ApiErrorBody


class ApiOk(Strict):
    ok: Literal[True] = True
    result: dict[str, Any] = Field(default_factory=dict)


class ResultFiles(Strict):
    """File names (never paths) in the output folder, for ``/files/NAME``."""

    tiff: str | None = None
    fits: str | None = None
    preview: str | None = None
    sidecar: str | None = None


class ResultItem(Strict):
    name: str
    modified_unix_s: float
    size_bytes: int
    partial: bool | None = None
    files: ResultFiles


class ResultsList(Strict):
    output_dir: str
    results: list[ResultItem]


class PageState(Strict):
    type: Literal["state"] = "state"
    state: str
    uptime_s: float | None = None
    browsers: int


class PageExposure(Strict):
    type: Literal["exposure_started"] = "exposure_started"
    id: str | None
    name: str
    n_frames: int | None = None
    total_s: float | None = None
    exposure_s: float | None = None
    interval_s: float | None = None
    blur_fill: str | None = None


class PageFrame(Strict):
    type: Literal["frame"] = "frame"
    seq: int
    t_start_s: float | None = None
    accepted: bool
    reason: str | None = None
    detail: str | None = None
    shift_px: float | None = None
    shift_xy_px: list[float] | None = None
    rotation_deg: float | None = None
    correlation: float | None = None
    dropped: int | None = None
    # A star field's quality (see FrameReport): None elsewhere.
    stars: int | None = None
    fwhm_px: float | None = None


class PageProgress(Strict):
    type: Literal["progress"] = "progress"
    frames: int
    accepted: int
    expected: int | None = None
    integrated_s: float
    eta_s: float | None = None
    t_unix_s: float = Field(..., description="when the daemon published it (frame stacked)")


class PagePreview(Strict):
    """Announces the binary WebSocket message that follows: the running stack as a JPEG."""

    type: Literal["preview"] = "preview"
    seq: int
    bytes: int
    t_unix_s: float = Field(..., description="when the daemon published the preview")


class PageClosing(Strict):
    type: Literal["closing"] = "closing"
    frames: int | None = None
    accepted: int | None = None
    blur_fill: str | None = None


class PageWriting(Strict):
    type: Literal["writing"] = "writing"
    name: str | None = None


class PageError(Strict):
    type: Literal["error"] = "error"
    code: str
    message: str
    final: bool = False
    name: str | None = None
    stage: str | None = None


class PageResult(Strict):
    type: Literal["result"] = "result"
    name: str
    partial: bool
    stop_reason: str
    files: ResultFiles
    summary: dict[str, Any] = Field(default_factory=dict)


class PageHello(Strict):
    """The first message on a WebSocket (and ``GET /api/state``): everything a new page needs."""

    type: Literal["hello"] = "hello"
    version: str
    state: str
    browsers: int
    exposure: PageExposure | None = None
    progress: PageProgress | None = None
    frames: list[PageFrame] = Field(default_factory=list)
    frames_total: int = 0
    preview_seq: int | None = None
    result: PageResult | None = None
    errors: list[PageError] = Field(default_factory=list)
    output_dir: str
    daemon_reachable: bool
