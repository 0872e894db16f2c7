"""The rules of a folder of frames straight off a camera's card, for the replay camera (``fake.py``).

Which files are the burst's frames (hidden files and sidecars left out, earlier sssi results
skipped, a RAW+JPEG pair stacked once, from its RAW), what a folder without frames holds instead (a
card's DCIM subfolders, files of a kind we do not read), the files' capture order, a file re-saved
without its EXIF (timed by its neighbours), a file that is not of the burst (shot far from the
rest), one camera, one size and one way up, colour spaces the files would be decoded wrongly in,
and frames whose samples cannot be stacked with the first's.
Each rule either says what it did (a warning) or is one error naming the odd file and the fix.
"""
from __future__ import annotations

import hashlib
import json
import re
import shlex
from pathlib import Path
from typing import Any

import numpy as np

from ..decode import IMAGE_SUFFIXES, RAW_SUFFIXES
from ..frames import Encoding
from .base import BadInput, CameraError

# A file this far from its neighbours in capture time is not of the burst: more than 2 minutes and
# 100 frame periods (an astro session's pauses of tens of minutes between 30 s frames pass).
MAX_GAP_S, MAX_GAP_PERIODS = 120.0, 100.0


def natural_key(p: Path) -> list:
    """Sort key for file names with their numbers compared as numbers (IMG_2 before IMG_10)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def list_burst_files(folder: Path) -> list[Path]:
    """The image files of ``folder`` in natural name order, hidden files and truth images left out."""
    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
                   and not p.name.startswith(("truth", "."))), key=natural_key)


def no_frames_message(folder: Path) -> str:
    """The error for a folder without frames (``stack`` and ``master``): the kinds read, and what it holds instead."""
    return f"input folder {folder} has no frames ({', '.join(sorted(IMAGE_SUFFIXES))}){no_frames_hint(folder)}"


def no_frames_hint(folder: Path) -> str:
    """For the error of a folder without frames: what it holds instead ("" when nothing useful)."""
    # A card's DCIM folder holds its frames one level down (100CANON, 101NIKON...): name them.
    subs = [(q, len(list_burst_files(q))) for q in sorted(folder.iterdir(), key=natural_key)
            if q.is_dir() and not q.name.startswith(".")]
    subs = [(q, n) for q, n in subs if n]
    if subs and all(frame_kind(q.name) != "light" for q, _ in subs):
        # An imaging session's calibration folders alone (Dark/, Flat/): nothing here is a burst to stack.
        return ("; its subfolders hold no lights, only calibration frames by their names: " + "; ".join(
            f"{q.name} ({n} frames): `{master_command(frame_kind(q.name), q)}`"
            + (" (or --dark flatdark.fits; with neither the bias stays in the flat)" if frame_kind(q.name) == "flat"
               else "") for q, n in subs) + "; then stack the lights with the masters as --dark, --flat or --bias")
    if len(subs) == 1:
        return f"; its subfolder {subs[0][0].name} holds {subs[0][1]} frames: give that folder ({subs[0][0]})"
    if subs:
        # An imaging session's Light/, Dark/, Flat/: the lights are the burst, the others make masters.
        cal = [q.name for q, _ in subs if frame_kind(q.name) != "light"]
        lights = next((q for q, _ in subs if frame_kind(q.name) == "light"), subs[0][0])
        return ("; its subfolders " + ", ".join(f"{q.name} ({n} frames)" for q, n in subs[:4])
                + f" hold frames: give one of them (e.g. {lights})"
                + (f"; {', '.join(cal)}: calibration frames by their names, each combined by `sssi master` "
                   "and given to the stack as --dark, --flat or --bias" if cal else ""))
    kinds: dict[str, int] = {}
    for q in folder.iterdir():
        if q.is_file() and not q.name.startswith(".") and q.suffix \
                and q.suffix.lower() not in IMAGE_SUFFIXES:  # (truth images are skipped by name)
            kinds[q.suffix.lower()] = kinds.get(q.suffix.lower(), 0) + 1
    top = max(kinds.items(), key=lambda kv: kv[1], default=None)
    return (f"; it has {top[1]} {top[0]} file{'s' if top[1] > 1 else ''}, which sssi does not read: "
            "convert them to JPEG, 16-bit TIFF or PNG first" if top else "")


def is_result(f: Path) -> bool:
    """An sssi result or its preview: a sidecar ``STEM.json`` of ours beside it."""
    side = f.with_suffix(".json")
    if not side.is_file():
        return False
    try:
        meta = json.loads(side.read_text())
    except (ValueError, OSError, UnicodeDecodeError):
        return False
    return isinstance(meta, dict) and "stack_config" in meta and "frames" in meta


def raw_twins(files: list[Path]) -> tuple[list[Path], list[Path]]:
    """A RAW+JPEG card folder: the files to stack (a shot's RAW where it has one, so each shot is one
    frame) and the other copies of those shots (same name but for the suffix, any case)."""
    raws = {p.stem.lower() for p in files if p.suffix.lower() in RAW_SUFFIXES}
    twins = [p for p in files if p.suffix.lower() not in RAW_SUFFIXES and p.stem.lower() in raws]
    if not twins:
        return files, []
    dropped = set(twins)
    return [p for p in files if p not in dropped], twins


def dng_conversions(files: list[Path]) -> tuple[list[Path], list[Path]]:
    """DNGs made from the camera's RAW files beside them (IMG_0001.CR2 and IMG_0001.dng, as Adobe's
    converter leaves them): the files to stack (the camera's own) and those conversions."""
    own = {p.stem.lower() for p in files if p.suffix.lower() in RAW_SUFFIXES and p.suffix.lower() != ".dng"}
    copies = [p for p in files if p.suffix.lower() == ".dng" and p.stem.lower() in own]
    if not copies:
        return files, []
    dropped = set(copies)
    return [p for p in files if p not in dropped], copies


def byte_copies(files: list[Path]) -> tuple[list[Path], list[tuple[Path, Path]]]:
    """Files that are byte for byte another file of the folder (a card copied twice: IMG_0003 (1).JPG
    beside IMG_0003.JPG): the files to stack (of each set the shortest name) and each copy
    with its original. Only files of one size are read, by blocks, until they differ."""
    by_size: dict[int, list[Path]] = {}
    for p in files:
        try:
            by_size.setdefault(p.stat().st_size, []).append(p)
        except OSError:
            pass
    # Files of one size (a camera's uncompressed RAWs, an astro camera's FITS all are) by their first
    # 64 kB, which hold their headers and capture times: only true copies are compared whole.
    groups: dict[tuple[int, bytes], list[Path]] = {}
    for size, same in by_size.items():
        if size == 0 or len(same) < 2:
            continue  # (empty files are said as such when read)
        for p in same:
            groups.setdefault((size, _digest(p, 1 << 16)), []).append(p)
    copies: list[tuple[Path, Path]] = []
    for same in groups.values():
        if len(same) < 2:
            continue
        # Whole-file digests, not each file against each kept one: a lucky-imaging folder's frames (black
        # sky in their first 64 kB) are read once each, not in n^2 / 2 pairs. A copy is then checked byte
        # for byte against its original (a digest match alone is not taken for one).
        by_digest: dict[bytes, list[Path]] = {}
        for p in sorted(same, key=lambda q: (len(q.name), natural_key(q))):  # "IMG_1.JPG" before "IMG_1 (1).JPG"
            by_digest.setdefault(_digest(p), []).append(p)
        for original, *rest in by_digest.values():
            copies.extend((p, original) for p in rest if _same_bytes(p, original))
    dropped = {c for c, _ in copies}
    return [p for p in files if p not in dropped], copies


def _digest(p: Path, limit: int | None = None, block: int = 1 << 20) -> bytes:
    """blake2b of the file's first ``limit`` bytes (None: all of it), read by blocks."""

    h = hashlib.blake2b(digest_size=16)
    try:
        with open(p, "rb") as f:
            left = limit
            while left is None or left > 0:
                data = f.read(block if left is None else min(block, left))
                if not data:
                    break
                h.update(data)
                if left is not None:
                    left -= len(data)
    except OSError:
        return str(p).encode()  # unreadable: a group of its own (said when it is read)
    return h.digest()


def _same_bytes(a: Path, b: Path, block: int = 1 << 20) -> bool:
    try:
        with open(a, "rb") as fa, open(b, "rb") as fb:
            while True:
                x, y = fa.read(block), fb.read(block)
                if x != y:
                    return False
                if not x:
                    return True
    except OSError:
        return False


def frames_of(folder: Path, files: list[Path], warnings: list[str]) -> list[Path]:
    """The files of a card folder that are frames: earlier sssi results skipped, a file copied twice
    once, and of each RAW+JPEG pair the RAW only; what was skipped is said in ``warnings``.

    Raises
    ------
    CameraError
        When the folder holds only earlier results.
    """
    results = [f for f in files if is_result(f)]
    if results:  # `-o` into the input folder, then run again
        files = [f for f in files if f not in results]
        warnings.append(f"{', '.join(f.name for f in results[:4])}{' ...' if len(results) > 4 else ''} "
                        f"{'is an earlier result' if len(results) == 1 else 'are earlier results'} "
                        "of sssi (with its sidecar .json beside it), not frames: skipped")
        if not files:
            raise CameraError(f"input folder {folder} holds only earlier sssi results, no frames")
    files, dngs = dng_conversions(files)
    if dngs:
        more = f" and {len(dngs) - 1} more" if len(dngs) > 1 else ""
        own = next(f for f in files if f.stem.lower() == dngs[0].stem.lower())
        warnings.append(f"{dngs[0].name}{more} are DNG conversions of the camera's RAW files beside them "
                        f"({own.name}): each shot is stacked once, from the camera's file; to stack the DNGs "
                        "instead, move them to a folder of their own")
    files, twins = raw_twins(files)
    if twins:
        more = f" and {len(twins) - 1} more" if len(twins) > 1 else ""
        warnings.append(f"{twins[0].name}{more} are the camera's copies of RAW files beside them "
                        f"(RAW+JPEG): each shot is stacked once, from its RAW file; to stack the "
                        f"JPEGs instead, move the RAW files out of the folder")
    files, copies = byte_copies(files)
    if copies:
        more = f" and {len(copies) - 1} more" if len(copies) > 1 else ""
        warnings.append(f"{copies[0][0].name} is a copy of {copies[0][1].name} (the same bytes){more}: each shot "
                        "is stacked once")
    return files


def colour_warnings(files: list[Path], metas: list[Any], encoding: Encoding | None) -> list[str]:
    """What the files' colour spaces make of the result: a profile other than sRGB (decoded as sRGB
    all the same), a 16-bit file whose profile is not linear (taken as linear unless ``encoding``)."""
    out = []
    odd_icc = next(((f, m) for f, m in zip(files, metas)
                    if m.icc_not_srgb and f.suffix.lower() not in RAW_SUFFIXES), None)
    if odd_icc:
        f, m = odd_icc
        out.append(f"{f.name} is in the colour space '{m.icc_profile or 'unnamed ICC profile'}' ({m.icc_not_srgb}): "
                   "files are decoded as sRGB and the result is labelled linear sRGB, so its colours are off; "
                   "set the camera's colour space to sRGB, or convert the files to sRGB before stacking")
    encoded = next(((f, m) for f, m in zip(files, metas) if m.icc_linear is False
                    and m.bits_per_sample == 16 and f.suffix.lower() in (".tif", ".tiff", ".png")), None)
    if encoded and encoding is None:
        f, m = encoded
        out.append(f"{f.name} is 16-bit with the ICC profile '{m.icc_profile or 'unnamed'}', whose tone curve is not "
                   "linear, but 16-bit files are taken as linear: give --encoding srgb if they are sRGB-encoded "
                   "(a raw converter's export), or export them linear")
    return out


#: The ``sssi master`` arguments that combine a folder ``{}`` of each kind of calibration frame.
_MASTER_CMD = {"dark": "dark {} -o dark.fits", "bias": "bias {} -o bias.fits",
               "flat": "flat {} -o flat.fits --bias bias.fits", "flat-dark": "dark {} -o flatdark.fits"}

def master_command(kind: str, folder: Path) -> str:
    """The ``sssi master`` command that combines ``folder``'s frames of this kind (dark, bias, flat, flat-dark)."""
    return f"sssi master {_MASTER_CMD[kind].format(shlex.quote(str(folder)))}"


#: What each kind of calibration frame is for: the master that combines it, and how a stack takes it.
_MASTER_FIX = {
    "dark": "combine them with `sssi master dark DARKS -o dark.fits` and give `--dark dark.fits`",
    "flat": "combine them with `sssi master flat FLATS -o flat.fits` (with --bias or --dark for their offset) and "
            "give `--flat flat.fits`",
    "bias": "combine them with `sssi master bias BIASES -o bias.fits` and give `--bias bias.fits`",
    "flat-dark": "combine them with `sssi master dark FLATDARKS -o flatdark.fits`, then `sssi master flat FLATS "
                 "--dark flatdark.fits -o flat.fits`",
}


def frame_kind(image_type: str | None) -> str:
    """``light``, ``dark``, ``flat``, ``bias`` or ``flat-dark`` from FITS IMAGETYP as INDI, NINA,
    ASIAIR, SharpCap and Siril write it ("Light Frame", "DARK", "Flat Field", "Bias Frame",
    "Offset", "DARKFLAT"); a frame that does not say is a light."""
    t = (image_type or "").lower()
    if "flat" in t and "dark" in t:
        return "flat-dark"
    for kind, words in (("dark", ("dark",)), ("flat", ("flat",)), ("bias", ("bias", "offset", "zero"))):
        if any(w in t for w in words):
            return kind
    return "light"


def leave_out_calibration_frames(folder: Path, files: list[Path], metas: list[Any],
                                 warnings: list[str]) -> tuple[list[Path], list[Any]]:
    """The lights of a folder that also holds darks, flats or biases (their FITS IMAGETYP says so):
    those are left out, named with the master that uses them (a warning); a folder with no light
    is one error (``CameraError``) saying which command combines its frames. A dark among the
    lights became the reference, and the stack a stack of darks."""
    kinds = [frame_kind(getattr(m, "image_type", None)) for m in metas]
    out: dict[str, list[str]] = {}
    masters: list[str] = []  # a master made into the lights' folder: to be given, not combined
    for f, m, k in zip(files, metas, kinds):
        if k != "light" and str(getattr(m, "image_type", None) or "").strip().lower().startswith("master"):
            flag = "dark" if k == "flat-dark" else k
            masters.append(f"{f.name} is a master {flag}: give it as --{flag} {shlex.quote(str(f))}")
        elif k != "light":
            out.setdefault(k, []).append(f.name)
    if not out and not masters:
        return files, metas
    said = "; ".join([f"{len(names)} {kind} frames ({', '.join(names[:3])}{', ...' if len(names) > 3 else ''}): "
                      f"{_MASTER_FIX[kind]}" for kind, names in out.items()] + masters)
    if all(k != "light" for k in kinds):
        raise CameraError(f"{folder} has no light frames, by their FITS IMAGETYP: {said}")
    warnings.append(f"left out, not lights by their FITS IMAGETYP: {said}")
    keep = [i for i, k in enumerate(kinds) if k == "light"]
    return [files[i] for i in keep], [metas[i] for i in keep]


def check_one_filter(files: list[Path], filters: list[str | None],
                     what: str = "a stack is of one filter; stack each filter's frames on their own") -> None:
    """Frames of one FITS FILTER, where they state one: else one error (``CameraError``) naming the
    first file through another filter and what ``what`` says to do (a filter wheel's session: each
    filter's frames are a stack, or a master flat, of their own)."""
    filtered = [(f, n) for f, n in zip(files, filters) if n]
    odd = next(((f, n) for f, n in filtered if n != filtered[0][1]), None)
    if odd:
        (rf, rn), (f, n) = filtered[0], odd
        raise CameraError(f"{f.name} was taken through filter {n!r} but {rf.name} through {rn!r} (FITS FILTER): "
                          f"{what} (move the {n!r} frames to another folder)")


def check_one_camera(files: list[Path], metas: list[Any]) -> None:
    """One camera, one size, one way up, one filter: else one error (``CameraError``) naming the first file that
    differs."""
    turned = [(f, m.orientation) for f, m in zip(files, metas) if m.orientation]
    odd = next(((f, o) for f, o in turned if o != turned[0][1]), None)
    if odd:  # the camera turned mid-burst: its frames see the scene a quarter (or half) turn round
        (rf, ro), (f, o) = turned[0], odd
        raise CameraError(f"{f.name} has EXIF Orientation {o} but {rf.name} Orientation {ro}: the camera was "
                          "turned during the burst, and frames held another way up cannot be registered to "
                          f"each other; stack each orientation on its own (move {f.name} and the other files "
                          f"with Orientation {o} to another folder)")
    check_one_filter(files, [getattr(m, "filter_name", None) for m in metas])
    ref = None
    for f, m in zip(files, metas):
        if m.camera is None and m.width_px is None:
            continue
        if ref is None:
            ref = (f, m)
            continue
        rf, rm = ref
        if m.camera and rm.camera and m.camera != rm.camera:
            raise CameraError(f"{f.name} was taken with {m.camera} but {rf.name} with {rm.camera}: a burst "
                              f"must come from one camera; move {f.name} out of the folder")
        same_kind = (f.suffix.lower() in RAW_SUFFIXES) == (rf.suffix.lower() in RAW_SUFFIXES)
        if same_kind and m.width_px and rm.width_px and (m.width_px, m.height_px) != (rm.width_px, rm.height_px):
            raise CameraError(f"{f.name} is {m.width_px}x{m.height_px} but {rf.name} is {rm.width_px}x"
                              f"{rm.height_px}: all frames of a burst must have the same size; move {f.name} "
                              "out of the folder")


def exif_strays(files: list[Path], metas: list[Any], warnings: list[str]) -> set[int]:
    """The indices of files with no EXIF at all (no capture time, no exposure: re-saved by an editor)
    among files with theirs, if they are a few (at most a tenth, and two others have theirs): they
    are stacked, timed between their neighbours by name and exposed like the others, and named in
    ``warnings``; one such file took the whole burst's timing to 30 fps, exposure = frame period, so
    no blur fill. More of them, and the folder's timing is what the files give (none)."""
    readable = [i for i, m in enumerate(metas) if not m.unreadable]
    bare = {i for i in readable if metas[i].time_s is None and metas[i].exposure_s is None}
    if not bare or len(bare) > max(1, len(readable) // 10) or len(readable) - len(bare) < 2:
        return set()
    names = ", ".join(files[i].name for i in sorted(bare))
    warnings.append(f"{names} {'has' if len(bare) == 1 else 'have'} no EXIF (re-saved by an editor?): timed "
                    "between the frames beside it by name, exposed like the others")
    return bare


def capture_clock(metas: list[Any]) -> list[float | None]:
    """Each file's capture time on one clock: in UTC when every file that has a time gives its offset,
    else local times as written (a file whose editor dropped the offset would sit an hour from the rest)."""
    have = [m for m in metas if not m.unreadable and m.time_s is not None]
    utc = bool(have) and all(m.offset_original for m in have)
    return [m.time_utc_s if utc else m.time_s for m in metas]


def _duration(s: float) -> str:
    return f"{s / 3600:.1f} h" if s >= 5400 else f"{s / 60:.0f} min" if s >= 90 else f"{s:.0f} s"


def capture_order(files: list[Path], metas: list[Any], times: list[float], warnings: list[str],
                  far_ok: bool = False) -> tuple[list[Path], list[Any], list[float]]:
    """The files, their metadata and ``times`` in capture order (stable: name order on ties), said in
    ``warnings`` when the names disagree.

    Raises
    ------
    CameraError
        For a file shot far from the rest (another subject on the card), unless ``far_ok`` (--fps:
        the user's word that the files are one burst).
    """
    order = sorted(range(len(files)), key=lambda i: times[i])
    if order != list(range(len(files))):
        first_bad = next(k for k, i in enumerate(order) if i != k)
        a, b = files[order[first_bad]].name, files[first_bad].name
        warnings.append(f"file names disagree with capture times ({a} was taken before {b}); "
                        "frames are stacked in capture order")
        files, metas, times = [files[i] for i in order], [metas[i] for i in order], [times[i] for i in order]
    gaps = np.diff(np.asarray(times, np.float64))
    if gaps.size and not far_ok:
        k = int(np.argmax(gaps))
        limit = max(MAX_GAP_S, MAX_GAP_PERIODS * float(np.median(gaps)))
        if gaps[k] > limit:
            later = len(times) - 1 - k <= k + 1  # name the smaller side of the gap
            odd, near = (files[k + 1], files[k]) if later else (files[k], files[k + 1])
            rest = len(times) - 1 - k if later else k + 1
            others = f" (and the {rest - 1} files {'after' if later else 'before'} it)" if rest > 1 else ""
            raise CameraError(
                f"{odd.name} was taken {_duration(gaps[k])} {'after' if later else 'before'} {near.name}, but the "
                f"burst's frames are {float(np.median(gaps)):.3g} s apart: it is not part of this burst; move "
                f"{odd.name}{others} out of the folder, or give --fps to stack every file as one burst")
    return files, metas, times


def _channels(shape: tuple[int, ...]) -> str:
    return "greyscale" if len(shape) == 2 else "colour (RGB)"


def check_like_first(what: str, pixels: np.ndarray, first: tuple[str, tuple[int, ...], np.dtype]) -> None:
    """A decoded frame's samples stack with the first frame's (``first``: its name, shape, dtype):
    both float or both integer of one width, both colour or both grey, one size; else one error
    (``BadInput``) naming the file and what to move."""
    name0, shape, dtype = first
    if (pixels.dtype.kind == "f") != (dtype.kind == "f"):
        raise BadInput(f"{what} has {pixels.dtype} samples but {name0} {dtype}: float and "
                       "integer frames cannot be stacked as one burst; move "
                       f"{what if pixels.dtype.kind == 'f' else name0} out of the folder")
    if pixels.dtype != dtype:  # 8-bit files are sRGB-encoded, 16-bit ones linear: blended, one is far too bright
        raise BadInput(f"{what} has {8 * pixels.dtype.itemsize}-bit samples but {name0} {8 * dtype.itemsize}-bit: "
                       "a burst's files must all be 8-bit or all 16-bit (they are decoded differently); move "
                       f"{what} out of the folder, or convert it like the others")
    if pixels.shape[:2] == shape[:2] and pixels.shape != shape:
        raise BadInput(f"{what} is {_channels(pixels.shape)} but {name0} is {_channels(shape)}: a burst's "
                       f"frames must all be colour or all greyscale; move {what} out of the folder")
    if pixels.shape != shape:
        raise BadInput(f"{what} is {pixels.shape[1]}x{pixels.shape[0]} but the burst is "
                       f"{shape[1]}x{shape[0]}: all frames of a burst must have the same size")
