"""Camera settings as photographers and lab users write them, turned into ours.

``exposure_s=1/100`` (also ``1/100s``, ``0.01``, ``10ms``, ``2"``), ``iso=800`` or a camera's
choice (``iso=Auto``), ``aperture=f/8``. A name that is not one of ours is passed to the camera
under its own name (a gphoto2 widget, a GenICam feature) when the camera has it, and otherwise,
if it is a common name for one of ours (``shutterspeed``, ``ISO``, ``f-number``, ``gain``),
read as ours. No imports beyond the standard library: the client uses it.
"""
from __future__ import annotations

import re
from typing import Any

#: Our settings and what their values are.
OURS: dict[str, str] = {"exposure_s": "seconds", "interval_s": "seconds", "iso": "iso", "aperture": "fnumber",
                        "gain_db": "db", "pixel_format": "str", "capture_target": "str", "image_format": "str",
                        "width": "int", "height": "int", "offset_x": "int", "offset_y": "int",
                        "trigger_wait_s": "wait"}

#: Everyday names for ours, used when the camera has no setting of that name itself (lower case).
ALIASES: dict[str, str] = {"shutterspeed": "exposure_s", "shutter": "exposure_s", "shutter_speed": "exposure_s",
                           "exposure": "exposure_s", "exposuretime_s": "exposure_s", "iso": "iso",
                           "isospeed": "iso", "f-number": "aperture", "fnumber": "aperture", "f": "aperture",
                           "gain": "gain_db", "pixelformat": "pixel_format", "capturetarget": "capture_target",
                           "imageformat": "image_format", "interval": "interval_s", "fps": "interval_s"}

_SECONDS = re.compile(r"^\s*(?:(\d+(?:\.\d*)?|\.\d+)\s*/\s*(\d+(?:\.\d*)?)|(\d+(?:\.\d*)?(?:e-?\d+)?|\.\d+))\s*"
                      r"(s|sec|ms|us|\u00b5s|\u03bcs|\"|'')?\s*$", re.I)
# Micro as the micro sign (U+00B5) or the Greek mu (U+03BC): they look the same on screen, and
# the regex's IGNORECASE matches one for the other.
_UNIT_S = {"s": 1.0, "sec": 1.0, '"': 1.0, "''": 1.0, "ms": 1e-3, "us": 1e-6, "\u00b5s": 1e-6, "\u03bcs": 1e-6}


class NotationError(ValueError):
    """A value that can't be read; the message says how to write it."""


def parse_seconds(text: str, name: str = "exposure_s") -> float:
    """``1/100``, ``1/100s``, ``0.01``, ``10ms``, ``2"``, ``2"5`` (a camera's 2.5 s) -> seconds."""
    if str(text).strip().lower() in ("bulb", "time"):
        raise NotationError(f"{name}={text!r}: {str(text).strip()} exposes for as long as the shutter is held; a burst "
                            "needs a shutter speed: give seconds as the camera shows them, e.g. 30\", 2\"5 or 1/100")
    text = re.sub(r'^\s*(\d+)"(\d+)\s*$', r"\1.\2s", str(text))  # 2"5, 0"3: how a camera's screen writes it
    m = _SECONDS.match(str(text))
    if not m:
        raise NotationError(f"{name}={text!r}: write seconds as 1/100, 0.01, 10ms or 2\"")
    if m.group(1) and float(m.group(2)) == 0:
        raise NotationError(f"{name}={text!r}: a fraction of seconds needs a denominator above 0, e.g. 1/100")
    v = float(m.group(1)) / float(m.group(2)) if m.group(1) else float(m.group(3))
    unit = (m.group(4) or "s").lower()
    if unit not in _UNIT_S:  # a look-alike IGNORECASE let through (the long s, U+017F): never guess seconds
        raise NotationError(f"{name}={text!r}: write seconds as 1/100, 0.01, 10ms, 500us or 2\"")
    v *= _UNIT_S[unit]
    if not v > 0:
        raise NotationError(f"{name}={text!r}: must be more than 0 s")
    return v


#: The speeds a camera marks (third and half stops), as fractions and as seconds.
_MARKED_S = tuple(1 / n for n in (8000, 6400, 6000, 5000, 4000, 3200, 3000, 2500, 2000, 1600, 1500, 1250, 1000,
                                  800, 750, 640, 500, 400, 350, 320, 250, 200, 180, 160, 125, 100, 90, 80, 60,
                                  50, 45, 40, 30, 25, 20, 15, 13, 10, 8, 6, 5, 4, 3, 2)) + (
    0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 1, 1.3, 1.5, 1.6, 2, 2.5, 3, 3.2, 4, 5, 6, 8, 10, 13, 15, 20, 25, 30)


def seconds_text(seconds: float, marked: bool = False) -> str:
    """Seconds as a camera's screen writes them, and :func:`parse_seconds` reads them back: ``1/800``,
    ``1/3``, else ``0"3``, ``2"5``, ``30"`` (below 0.3 s, ``1.2ms``).

    Parameters
    ----------
    seconds : float
        An exposure, above 0.
    marked : bool
        A camera's own choice: said as the marked speed within 6 % of it (libgphoto2 writes a
        camera's 1/800 as 0.0012s); else exact (a fraction only when it is one, else ms).
    """
    s = float(seconds)
    if marked:
        near = min(_MARKED_S, key=lambda m: abs(m - s) / m)
        if abs(near - s) / near <= 0.06:
            s = near
    n = round(1 / s)
    if s < 1 and abs(n * s - 1) <= 1e-3:
        return f"1/{n}"
    if s < 0.3:
        return f"{s * 1e3:.4g}ms"
    whole, _, frac = f"{s:.4g}".partition(".")
    return f'{whole}"{frac}'


def setting_text(v: Any, info: dict[str, Any]) -> str | None:
    """``v`` (the value or a choice of the setting ``info``, as ``get_config`` gives it) in words when
    the setting is one of our seconds (its name ends in ``_s``), a camera's choices as the speeds it
    marks; None for any other."""
    if not str(info.get("name", "")).endswith("_s") or isinstance(v, bool) or not isinstance(v, (int, float)) \
            or not v > 0:
        return None
    return seconds_text(v, marked=bool(info.get("choices")))


def parse_ours(name: str, text: Any, alias: str | None = None) -> Any:
    """The value of our setting ``name`` from what the user wrote (``alias``: the name they used)."""
    said = alias or name
    kind = OURS[name]
    t = str(text).strip()
    try:
        if kind == "seconds":
            if alias is not None and alias.lower() == "fps":
                if not float(t) > 0:
                    raise NotationError(f"fps={text!r}: must be more than 0")
                return 1.0 / float(t)
            return parse_seconds(t, said)
        if kind == "wait":  # seconds, or none: without limit
            return 0.0 if t.lower() in ("0", "0s", "none", "off") else parse_seconds(t, said)
        if kind == "iso":
            # A number ('800', 'ISO 800'), or the camera's choice as it shows it ('Auto', 'Hi 1')
            m = re.fullmatch(r"(?:iso\s*)?(\d+)", t, re.I)
            return int(m.group(1)) if m else t
        if kind == "fnumber":
            m = re.fullmatch(r"(?:f\s*/?\s*)?(\d+(?:\.\d+)?)", t, re.I)
            if not m:
                raise NotationError(f"{said}={t!r}: write the f-number as 8, f/8 or f8")
            return float(m.group(1))
        if kind == "db":
            m = re.fullmatch(r"([-+]?(?:\d+(?:\.\d*)?|\.\d+))\s*(?:db)?", t, re.I)
            if not m:
                raise NotationError(f"{said}={t!r}: write the gain in dB as 6 or 6dB")
            return float(m.group(1))
        if kind == "int":
            return int(t)
    except ValueError as e:
        if isinstance(e, NotationError):
            raise
        raise NotationError(f"{said}={t!r}: not a{'n integer' if kind == 'int' else ' number'}") from None
    return t


def config_set_command(values: dict[str, Any]) -> str:
    """The ``sssi config set`` command that sets ``values`` (name: value) on the camera, quoted for a shell."""
    import shlex

    return "sssi config set " + " ".join(shlex.quote(f"{k}={v}") for k, v in values.items())


def split_pairs(pairs: list[str]) -> tuple[dict[str, Any], dict[str, str]]:
    """``KEY=VALUE`` arguments -> (ours, parsed; everything else, as text for the daemon to resolve)."""
    ours: dict[str, Any] = {}
    other: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise NotationError(f"{pair!r} is not KEY=VALUE (e.g. exposure_s=1/100 iso=800)")
        if key in OURS:
            ours[key] = parse_ours(key, value)
        else:
            other[key] = value.strip()
    return ours, other


def resolve(other: dict[str, str], native_names) -> tuple[dict[str, Any], dict[str, str], list[str]]:
    """Names that are not ours: the camera's own (passed through), everyday names for ours
    (parsed), and the unknown ones."""
    native_names = set(native_names)
    ours: dict[str, Any] = {}
    native: dict[str, str] = {}
    unknown: list[str] = []
    for key, value in other.items():
        if key in native_names or key + "Abs" in native_names:
            native[key] = value
        elif key.lower() in ALIASES:
            ours[ALIASES[key.lower()]] = parse_ours(ALIASES[key.lower()], value, alias=key)
        else:
            unknown.append(key)
    return ours, native, unknown


# --- what the stack registers to (--align-to, [stack] align_to, the expose request) ---------------
BACKGROUND = "background"
SUBJECT = "subject"
_BOX_RE = re.compile(r"^subject:\s*(-?\d+(?:\.\d*)?)\s*,\s*(-?\d+(?:\.\d*)?)\s*,\s*(\d+(?:\.\d*)?)\s*,"
                     r"\s*(\d+(?:\.\d*)?)\s*$")


def parse_align_to(text: str) -> tuple[str, tuple[float, float, float, float] | None]:
    """``background``, ``subject`` or ``subject:X,Y,W,H`` as (mode, box or None).

    Raises
    ------
    ValueError
        Naming what is allowed, for anything else (a box with a zero side, a negative corner).
    """
    t = text.strip()
    if t in (BACKGROUND, SUBJECT):
        return t, None
    m = _BOX_RE.match(t)
    if m is None:
        raise ValueError(f"align_to {text!r} is not understood; use 'background', 'subject' (the largest moving "
                         "region) or 'subject:X,Y,W,H' (a box in the first frame, pixels, e.g. subject:800,400,240,200)")
    x, y, w, h = (float(v) for v in m.groups())
    if x < 0 or y < 0 or w <= 0 or h <= 0:
        raise ValueError(f"align_to {text!r}: the box needs X, Y >= 0 and W, H > 0 (pixels of the first frame)")
    return SUBJECT, (x, y, w, h)
