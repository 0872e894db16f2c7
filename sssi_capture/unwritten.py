"""A finished result that could not be written (a full disk, a folder gone read-only): kept in
memory with everything its files need, so that it can be written again, here once space is freed
or into another folder, instead of being lost with the exposure."""
from __future__ import annotations

import errno
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .output import safe_output_base, write_result

#: What the preview (JPEG at quality 90, at most 1600 px a side: ~3 bits a pixel) and the sidecar take
#: beside the image's own bytes.
_PREVIEW_PX = 1600 * 1600
_SIDECAR_BYTES_PER_FRAME = 4096


def write_error_code(e: OSError) -> str:
    """``disk_full`` (no space, or over quota) or ``write_failed`` (read-only, gone...): a failed
    result write's error code, whose fix words differ ("free space" misled on a read-only disk)."""
    return "disk_full" if e.errno in (errno.ENOSPC, errno.EDQUOT) else "write_failed"


@dataclass
class UnwrittenResult:
    """The result of exposure ``name``: its image, sidecar and the ``write_result`` arguments."""

    name: str
    image: np.ndarray
    sidecar: dict[str, Any]
    options: dict[str, Any] = field(default_factory=dict)  # bits, fmt, camera, start, suffix, row_order
    overwrite: bool = False  # the request's: an earlier result of its own name is replaced
    source: Path | None = None  # its own kept frames (NAME.burst/): no conflict for its own name

    def file_name(self) -> str:
        """The result's main file, e.g. ``NAME.tiff``."""
        return f"{self.name}{self.options.get('suffix') or '.' + self.options.get('fmt', 'tiff')}"

    def bytes_needed(self) -> int:
        """About what its files take: the image at its bit depth, the preview and the sidecar."""
        bits = int(self.options.get("bits", 32))
        preview = min(_PREVIEW_PX, self.image.shape[0] * self.image.shape[1]) * 3 // 8
        return int(self.image.size * bits // 8 + preview + _SIDECAR_BYTES_PER_FRAME * (len(self.sidecar.get("frames")
                                                                                          or []) + 4))

    def write(self, out_dir: str | Path, name: str | None = None, overwrite: bool = False) -> dict[str, str]:
        """Write the result's files into ``out_dir`` (made if missing) as ``name`` (default its own);
        an existing result of that name is kept unless ``overwrite``; under its own name, as its
        exposure would have written it (its request's overwrite, beside its kept frames). Returns the
        paths written; raises ``OSError`` (nothing left behind) or ``OutputError`` (a name not allowed or taken)."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        own = name is None or name == self.name
        base = safe_output_base(out_dir, self.name if own else name, overwrite or (own and self.overwrite),
                                self.source if own else None)
        paths = write_result(base, self.image, self.sidecar, **self.options)
        self.name = base.name
        return paths

    def why_not_written(self, out_dir: str | Path, e: OSError) -> str:
        """The failure in words: the file, the system's reason, and for a full disk the space needed
        against what is free, with what to do."""
        path = Path(out_dir) / self.file_name()
        why = os.strerror(e.errno) if e.errno else str(e)
        if write_error_code(e) == "disk_full":
            try:
                free = f", {shutil.disk_usage(out_dir).free / 1e6:.1f} MB are free"
            except OSError:
                free = ""
            return (f"could not write the result {path}: {why}; it needs about {self.bytes_needed() / 1e6:.1f} MB "
                    f"there{free}: free space or choose another output folder")
        return f"could not write the result {path}: {why}; make it writable or choose another output folder"
