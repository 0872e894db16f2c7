"""The wire protocol: JSON messages as pydantic models. See docs/protocol.md.

Requests go to the command socket (ROUTER) as one JSON frame::

    {"v": 1, "id": "c0ffee", "cmd": "expose", "args": {"total_s": 0.4, "exposure_s": 0.02}}

Replies echo ``v`` and ``id``::

    {"v": 1, "id": "c0ffee", "ok": true, "result": {...}}
    {"v": 1, "id": "c0ffee", "ok": false, "error": {"code": "busy", "message": "..."}}

Events go out on the event socket (PUB) as ``[topic, json]`` (``[topic, json, jpeg]`` for
previews), topic = the event type, and carry the ``id`` of the ``expose`` that caused them.
"""
from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..capture import ExposureRequest
from ..flags import explain
from . import PROTOCOL_VERSION
MAX_JSON_DEPTH = 16
MAX_MESSAGE_BYTES = 64 * 1024

Command = Literal["ping", "status", "list_cameras", "get_config", "set_config", "expose", "abort", "result",
                  "shutdown", "stop", "save"]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Request(Strict):
    v: Literal[1] = Field(..., description="protocol version")
    id: str = Field(..., min_length=1, max_length=64)
    cmd: Command
    args: dict[str, Any] = Field(default_factory=dict)


class NoArgs(Strict):
    pass


class CameraSettings(Strict):
    """Settings in our names and units; each driver says which it offers (``get_config``)."""

    exposure_s: float | None = Field(None, gt=0, le=3600)
    interval_s: float | None = Field(None, gt=0, le=3600)
    iso: Annotated[int, Field(ge=25, le=409600)] | Annotated[str, Field(min_length=1, max_length=32)] | None = Field(
        None, description="a number, or one of the camera's choices (Auto)")
    aperture: float | None = Field(None, gt=0, le=128)
    gain_db: float | None = Field(None, ge=-20, le=60)
    pixel_format: str | None = Field(None, min_length=1, max_length=32)
    capture_target: str | None = Field(None, min_length=1, max_length=32)
    image_format: str | None = Field(None, min_length=1, max_length=32)
    width: int | None = Field(None, ge=16, le=16384)
    height: int | None = Field(None, ge=16, le=16384)
    offset_x: int | None = Field(None, ge=0, le=16384, description="the ROI's left edge on the sensor, px")
    offset_y: int | None = Field(None, ge=0, le=16384, description="the ROI's top edge on the sensor, px")
    trigger_wait_s: float | None = Field(None, ge=0, le=7 * 86400, description="how long a burst waits for a "
                                         "line trigger (GenICam, TriggerSource not Software); 0: without limit")

    def given(self) -> dict[str, Any]:
        return {k: v for k, v in self.model_dump().items() if v is not None}


class SetConfigArgs(Strict):
    values: CameraSettings = Field(default_factory=CameraSettings)
    native: dict[Annotated[str, Field(min_length=1, max_length=64)], Annotated[str, Field(max_length=256)]] = Field(
        default_factory=dict, max_length=64,
        description="settings by names that are not ours, values as text: the camera's own (a gphoto2 widget, a "
                    "GenICam feature), passed through; else an everyday name for one of ours (shutterspeed, ISO)")


class ResultArgs(Strict):
    name: str | None = Field(None, min_length=1, max_length=128)
    preview: bool = False


class SaveArgs(Strict):
    """Write again a finished result whose write failed (a full disk), kept by the daemon until then."""

    name: str | None = Field(None, min_length=1, max_length=128, description="which (default: the latest unsaved)")
    as_name: str | None = Field(None, min_length=1, max_length=128, description="write it under this name instead")
    discard: bool = Field(False, description="drop it instead of writing it")
    overwrite: bool = Field(False, description="replace a result of that name on disk (one written since)")


ARGS_MODELS: dict[str, type[BaseModel]] = {
    "ping": NoArgs, "status": NoArgs, "list_cameras": NoArgs, "get_config": NoArgs, "set_config": SetConfigArgs,
    "expose": ExposureRequest, "abort": NoArgs, "result": ResultArgs, "shutdown": NoArgs,
    "stop": NoArgs,  # end the capture; what was stacked is the complete result (a live session's end)
    "save": SaveArgs,  # write a result the disk refused (kept in memory), once space is freed
}


class ProtocolError(Exception):
    """A request that cannot be served; becomes an error reply."""

    def __init__(self, code: str, message: str, msg_id: str | None = None):
        super().__init__(message)
        self.code = code
        self.message = message
        self.msg_id = msg_id


def _depth(obj: Any, limit: int) -> int:
    """Nesting depth of parsed JSON, stopping early past ``limit``."""
    stack = [(obj, 1)]
    deepest = 0
    while stack:
        o, d = stack.pop()
        deepest = max(deepest, d)
        if deepest > limit:
            return deepest
        if isinstance(o, dict):
            stack.extend((v, d + 1) for v in o.values())
        elif isinstance(o, list):
            stack.extend((v, d + 1) for v in o)
    return deepest


def _scan_depth(raw: bytes, limit: int) -> bool:
    """Cheap pre-parse check so that a deeply nested message never reaches json.loads' recursion."""
    depth = 0
    in_str = esc = False
    for b in raw:
        if in_str:
            if esc:
                esc = False
            elif b == 0x5C:
                esc = True
            elif b == 0x22:
                in_str = False
        elif b == 0x22:
            in_str = True
        elif b in (0x5B, 0x7B):
            depth += 1
            if depth > limit:
                return False
        elif b in (0x5D, 0x7D):
            depth -= 1
    return True


class _NotJson(ValueError):
    """What Python's json module accepts but JSON does not, or what would be read two ways."""


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    # json.loads keeps the last of a repeated key, other parsers the first: one message, two readings.
    d = dict(pairs)
    if len(d) != len(pairs):
        seen: set[str] = set()
        dup = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise _NotJson(f"key {dup!r} is given twice in one object; give it once")
    return d


def _no_constant(name: str) -> Any:
    raise _NotJson(f"{name} is not a JSON number; give a finite number")


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > 30:  # no setting needs more; int() of thousands of digits is slow
        raise _NotJson(f"a number of {len(text.lstrip('-'))} digits; give at most 30 digits")
    return int(text)


def parse_request(frames: list[bytes]) -> tuple[Request, BaseModel]:
    """Validate one request message; raises ProtocolError with a code that names the problem."""
    if len(frames) != 1:
        raise ProtocolError("bad_frames", f"a request is exactly one JSON frame; got {len(frames)}")
    raw = frames[0]
    if len(raw) > MAX_MESSAGE_BYTES:
        raise ProtocolError("too_large", f"request is {len(raw)} bytes; the limit is {MAX_MESSAGE_BYTES}")
    if not _scan_depth(raw, MAX_JSON_DEPTH):
        raise ProtocolError("too_deep", f"JSON nested deeper than {MAX_JSON_DEPTH} levels")
    try:
        obj = json.loads(raw.decode("utf-8"), object_pairs_hook=_no_duplicate_keys, parse_constant=_no_constant,
                         parse_int=_bounded_int)
    except _NotJson as e:
        raise ProtocolError("bad_json", f"request is not valid JSON: {e}") from None
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise ProtocolError("bad_json", f"request is not valid UTF-8 JSON: {str(e)[:120]}") from None
    if not isinstance(obj, dict):
        raise ProtocolError("bad_request", "request must be a JSON object with v, id, cmd and args")
    msg_id = obj.get("id") if isinstance(obj.get("id"), str) and len(obj.get("id")) <= 64 else None
    if _depth(obj, MAX_JSON_DEPTH) > MAX_JSON_DEPTH:
        raise ProtocolError("too_deep", f"JSON nested deeper than {MAX_JSON_DEPTH} levels", msg_id)
    try:
        req = Request.model_validate(obj)
    except ValidationError as e:
        raise ProtocolError("bad_request", _explain(e), msg_id) from None
    try:
        args = ARGS_MODELS[req.cmd].model_validate(req.args)
    except ValidationError as e:
        raise ProtocolError("bad_args", f"{req.cmd}: {_explain(e)}", req.id) from None
    return req, args


def _explain(e: ValidationError) -> str:
    return explain(e, {}, unknown="unknown field", most=5)  # the wire's own field names


def reply_ok(msg_id: str | None, result: dict[str, Any] | None = None) -> bytes:
    return json.dumps({"v": PROTOCOL_VERSION, "id": msg_id, "ok": True, "result": result or {}},
                      default=str).encode()


def reply_error(msg_id: str | None, code: str, message: str) -> bytes:
    return json.dumps({"v": PROTOCOL_VERSION, "id": msg_id, "ok": False,
                       "error": {"code": code, "message": message}}).encode()


def event_message(kind: str, msg_id: str | None, seq: int, t: float, data: dict[str, Any], final: bool = False) -> bytes:
    """``final`` marks an exposure's last event (result_ready, or the error that ended it)."""
    return json.dumps({"v": PROTOCOL_VERSION, "type": kind, "id": msg_id, "seq": seq, "t": round(t, 6), "final": final,
                       "data": data}, default=str).encode()
