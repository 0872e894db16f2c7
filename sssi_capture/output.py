"""Writing results: linear TIFF, sRGB preview, JSON sidecar. Every write is atomic."""
from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .color import linear_to_srgb

_UMASK = os.umask(0o022)
os.umask(_UMASK)
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class OutputError(ValueError):
    """An output path or name that must not be used."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over ``path``.

    A crash leaves either the old file or the new one, never half of one.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600; results should be as readable as any file
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def safe_output_base(out_dir: Path, name: str, overwrite: bool = False) -> Path:
    """``out_dir/name`` (without suffix), refusing anything that escapes ``out_dir``.

    Names are plain file names: letters, digits, ``.``, ``_`` and ``-``; no
    separators, no ``..``, not absolute. An existing result is kept unless ``overwrite``.
    """
    if not isinstance(name, str) or not _NAME_RE.match(name) or ".." in name:
        raise OutputError(f"output name {name!r} is not allowed: use 1-128 letters, digits, '.', '_' or '-', "
                          "starting with a letter or digit (no folders, no '..')")
    out_dir = Path(out_dir).resolve()
    base = (out_dir / name).resolve()
    if base.parent != out_dir:
        raise OutputError(f"output name {name!r} leaves the output folder {out_dir}")
    if not overwrite and any((out_dir / f"{name}{s}").exists() for s in (".tiff", ".json")):
        raise OutputError(f"a result named {name!r} exists in {out_dir}; choose another name or ask to overwrite")
    return base


def encode_tiff(img: np.ndarray, bits: int = 32, description: dict[str, Any] | None = None) -> bytes:
    """Linear image to TIFF bytes: float32 (bits=32) or uint16 scaled so 1.0 = 65535 (bits=16)."""
    import io

    import tifffile

    if bits == 32:
        data = np.ascontiguousarray(img, dtype=np.float32)
    elif bits == 16:
        data = np.round(np.clip(img, 0, 1) * 65535).astype(np.uint16)
    else:
        raise OutputError("TIFF bit depth must be 16 or 32")
    buf = io.BytesIO()
    photometric = "rgb" if data.ndim == 3 else "minisblack"
    tifffile.imwrite(buf, data, photometric=photometric, metadata=None,
                     description=json.dumps(description or {}, separators=(",", ":")),
                     software="sssi-capture")
    return buf.getvalue()


def write_tiff(path: Path, img: np.ndarray, bits: int = 32, description: dict[str, Any] | None = None) -> Path:
    atomic_write_bytes(Path(path), encode_tiff(img, bits, description))
    return Path(path)


def preview_image(img: np.ndarray, max_side: int = 1600, auto_exposure: bool = True) -> np.ndarray:
    """8-bit sRGB (RGB order) preview of a linear image, shrunk to ``max_side``.

    With ``auto_exposure`` the 99.5th percentile maps to white, so a dim exposure is
    still visible; the TIFF keeps the true values.
    """
    h, w = img.shape[:2]
    s = min(1.0, max_side / max(h, w))
    small = cv2.resize(img, (max(1, int(w * s)), max(1, int(h * s))), interpolation=cv2.INTER_AREA) if s < 1 else img
    if auto_exposure:
        hi = float(np.percentile(small, 99.5)) or 1.0
        small = small / max(hi, 1e-6)
    return np.round(linear_to_srgb(small) * 255).astype(np.uint8)


def encode_preview(img: np.ndarray, fmt: str = ".jpg", max_side: int = 1600) -> bytes:
    p = preview_image(img, max_side)
    if p.ndim == 3:
        p = cv2.cvtColor(p, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(fmt, p, [cv2.IMWRITE_JPEG_QUALITY, 90] if fmt == ".jpg" else [])
    if not ok:
        raise OutputError(f"could not encode preview as {fmt}")
    return buf.tobytes()


def write_preview(path: Path, img: np.ndarray, max_side: int = 1600) -> Path:
    path = Path(path)
    atomic_write_bytes(path, encode_preview(img, path.suffix.lower() or ".jpg", max_side))
    return path


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "value"):
        return o.value
    raise TypeError(f"not JSON-serialisable: {type(o)}")


def write_json(path: Path, obj: Any) -> Path:
    atomic_write_bytes(Path(path), json.dumps(obj, indent=2, default=_jsonable).encode())
    return Path(path)


def write_result(base: Path, image: np.ndarray, sidecar: dict[str, Any], bits: int = 32,
                 preview: bool = True) -> dict[str, str]:
    """Write ``base.tiff``, ``base.jpg`` and ``base.json``; the sidecar goes last, so its presence
    means the result is complete."""
    base = Path(base)
    paths = {"tiff": f"{base}.tiff"}
    desc = {"sssi": "sssi-capture", "partial": sidecar.get("partial", False), "frames": sidecar.get("frames_accepted")}
    write_tiff(Path(paths["tiff"]), image, bits, desc)
    if preview:
        paths["preview"] = str(write_preview(Path(f"{base}.jpg"), image))
    paths["sidecar"] = f"{base}.json"
    write_json(Path(paths["sidecar"]), {**sidecar, "paths": paths})
    return paths
