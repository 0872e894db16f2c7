"""DSLR and mirrorless cameras over USB, through libgphoto2 (python-gphoto2).

- Settings in our words (``exposure_s``, ``iso``, ``aperture``, ``image_format``,
  ``capture_target``); the per-brand widget names live in ``WIDGETS``, one place.
- Bursts pipeline the camera and the host: frame k+1 is triggered before frame k is
  downloaded, and decoding runs on a small thread pool, so the camera never waits. A burst's
  bookkeeping is a ``_Burst`` of its own; the camera's event queue is drained before it, so a
  stale FILE_ADDED never answers its first wait.
- ``VCAMERADIR`` set in the environment switches libgphoto2 to its virtual PTP camera
  (the ``vusb`` iolib shipped in the gphoto2 wheel): a real PTP stack, no hardware.
"""
from __future__ import annotations

import collections
import errno
import hashlib
import logging
import os
import re
import shlex
import stat
import sys
import tempfile
import time
from pathlib import Path
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable, Iterator

from ..install import extra_install

try:
    import gphoto2 as gp
except ImportError as e:  # pragma: no cover - exercised only without the extra
    raise ImportError(f"the gphoto driver needs python-gphoto2: {extra_install('gphoto')}") from e

from .. import locks, notation
from ..decode import RAW_SUFFIXES, DecodeError, decode_bytes
from ..metadata import read_meta

from ..frames import Frame
from .base import names_hint, CameraDisconnected, CameraError, DriverBase, SettingInfo, UnsupportedSetting

def use_virtual_camera(vcam_dir: str | None = None) -> None:
    """Switch libgphoto2 to its virtual PTP camera serving ``vcam_dir`` (default: $VCAMERADIR).
    Must happen before libgphoto2 loads its port drivers, i.e. before the first camera is used."""
    if vcam_dir is not None:
        os.environ["VCAMERADIR"] = str(vcam_dir)
    if "IOLIBS" in os.environ and "vusb" not in os.environ["IOLIBS"]:
        os.environ["IOLIBS"] = os.environ["IOLIBS"].replace("iolibs", "vusb")


if os.environ.get("VCAMERADIR"):
    use_virtual_camera()

# Our setting -> widget names used by Canon / Nikon / Sony / others, tried in order.
WIDGETS: dict[str, tuple[str, ...]] = {
    "exposure_s": ("shutterspeed", "shutterspeed2", "exposuretime", "eos-shutterspeed"),
    "iso": ("iso", "isospeed", "eos-iso"),
    "aperture": ("f-number", "aperture", "fnumber"),
    "image_format": ("imageformat", "imagequality", "eos-imageformat"),
    "capture_target": ("capturetarget",),
    "burst_number": ("burstnumber",),
    "auto_iso": ("autoiso",),  # Nikon: auto-ISO On/Off beside iso; part of our iso (settings, configure)
    "drive_mode": ("capturemode", "drivemode", "stillcapturemode"),
}
_BULB = re.compile(r"bulb|time|b", re.I)  # the shutter open for as long as the camera is told
_CONTINUOUS = re.compile(r"burst|continuous|cont\b|high.?speed", re.I)
# An image format that makes two files per shot (RAW + JPEG: "RAW + JPEG Fine", "NEF+Fine", "RAW+L").
_TWO_FILES = re.compile(r"\+|&|raw.*jpe?g|jpe?g.*raw", re.I)
_DISCONNECT = {getattr(gp, n) for n in ("GP_ERROR_IO", "GP_ERROR_IO_USB_FIND", "GP_ERROR_MODEL_NOT_FOUND",
                                        "GP_ERROR_IO_READ", "GP_ERROR_IO_WRITE", "GP_ERROR_TIMEOUT") if hasattr(gp, n)}
_BUSY = getattr(gp, "GP_ERROR_CAMERA_BUSY", -110)
_INTERRUPTED = object()  # _retry's answer when interrupt() ended its back-off (a call may return None)
_CLAIM = getattr(gp, "GP_ERROR_IO_USB_CLAIM", -53)
_NO_MEMORY = getattr(gp, "GP_ERROR_NO_MEMORY", -3)
log = logging.getLogger("sssi.gphoto")


def parse_shutter(text: str) -> float | None:
    """A camera's shutter speed text ('1/250', '0.0100s', '30', '2.5"', '2"5') -> seconds, read as the
    user's words are (:func:`notation.parse_seconds`); 'bulb' and the like -> None."""
    try:
        return notation.parse_seconds(text)
    except notation.NotationError:
        return None


def parse_fnumber(text: str) -> float | None:
    m = re.search(r"(\d+(?:\.\d+)?)", text)
    return float(m.group(1)) if m else None


def _iso_key(text: Any) -> str:
    """An ISO as compared: case, spaces and the word ISO ignored ('ISO 100' is '100', 'Hi 1' is 'hi1',
    'Auto ISO' is 'auto')."""
    return re.sub(r"^iso|iso$", "", re.sub(r"\s+", "", str(text)).lower())


def parse_iso(text: str) -> int | str | None:
    """'100' and 'ISO 100' -> 100; any other choice ('Hi 1', 'Lo 1', 'H-1', '3200 (extended)', 'Auto ISO')
    -> its text as the camera shows it, which is how users write it."""
    t = str(text).strip()
    key = _iso_key(t)
    return None if not key else int(key) if key.isdigit() else t


def pick_iso(choices: list[str], value: Any) -> str | None:
    """The camera's choice for the ISO a user wrote (``_iso_key`` equal); else, for a number, the one
    choice showing it with a remark ('3200' picks '3200 (extended)'); else None."""
    want = _iso_key(value)
    exact = [c for c in choices if _iso_key(c) == want]
    if exact or not want.isdigit():
        return exact[0] if exact else None
    marked = [c for c in choices if (m := re.match(r"(\d+)\D", _iso_key(c))) and m.group(1) == want]
    return marked[0] if len(marked) == 1 else None


def _is_on(value: Any) -> bool:
    return str(value).strip().lower() in ("on", "1", "true", "yes")


_RAM = ("internal ram", "sdram", "ram")
_CARD = ("memory card", "card", "sd")


def list_cameras() -> list[dict[str, Any]]:
    cams = gp.Camera.autodetect()
    return [{"id": cams.get_name(i), "model": cams.get_name(i), "port": cams.get_value(i)} for i in range(cams.count())]


def _write_synced(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` and fsync it (and its folder) before returning; a failed write
    leaves no partial file."""
    tmp = path.with_name(f".{path.name}.part")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


class StoreFull(CameraError):
    """The camera's object store (RAM or card) is full."""


class NoPicture(CameraDisconnected):
    """A trigger brought no picture in time."""


def _lock_dir() -> Path:
    """Where the cameras' locks are: one place for every daemon of this user, whatever its sockets."""
    d = Path(os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()) / f"sssi-capture-{os.getuid()}-cameras"
    d.mkdir(mode=0o700, exist_ok=True)
    # Its name is easy to guess (in /tmp without XDG_RUNTIME_DIR): one made first by another user, or open to
    # all, would let them take a camera's lock or swap its file.
    st = d.lstat()
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise CameraError(f"the cameras' lock folder {d} is not this user's alone (owner uid {st.st_uid}, "
                          f"{stat.filemode(st.st_mode)}): another user could take its locks; remove it (`rm -r "
                          f"{shlex.quote(str(d))}`), or set XDG_RUNTIME_DIR to a folder of your own")
    return d


def _explain(e: "gp.GPhoto2Error", action: str) -> CameraError:
    code = e.code
    if code == _NO_MEMORY:
        return StoreFull(f"camera storage is full while trying to {action}; capture to RAM, or empty the card")
    if code == _CLAIM:
        try:
            held = [locks.holder(f) for f in _lock_dir().glob("gphoto-*.lock")]
        except CameraError:  # a lock folder not ours alone names no daemon (opening a camera says why)
            held = []
        ours = sorted({pid for pid in held if pid not in (None, str(os.getpid()))})
        if ours:  # an sssi daemon of this user has a camera open: most likely this one
            return CameraError(f"could not claim the USB device while trying to {action}: another sssi daemon "
                               f"(pid {', '.join(ours)}) has a camera open; stop it (`kill {ours[0]}`, or `sssi "
                               "shutdown` against it), or choose another camera (`sssi cameras`, --camera gphoto:MODEL)")
        return CameraError(f"could not claim the USB device while trying to {action}: another process holds the "
                           "camera, usually the desktop's auto-mounter (gvfs-gphoto2-volume-monitor, or a photo "
                           "app). Stop it (e.g. `pkill -f gvfs-gphoto2`) and try again.")
    if code in _DISCONNECT or code == getattr(gp, "GP_ERROR_MODEL_NOT_FOUND", -105):
        return CameraDisconnected(f"camera went away while trying to {action} ({e}); check the cable and that "
                                  "the camera is on and in PTP mode")
    if code == getattr(gp, "GP_ERROR", -1):  # libgphoto2's catch-all: seen when the camera's link is gone
        return CameraError(f"camera failed to {action} ({e}: libgphoto2 gives no reason); check that the camera "
                           "is on, its cable in and its screen not in a menu, then `sssi cameras` to see it again")
    return CameraError(f"camera refused to {action}: {e}")


class GPhotoCamera(DriverBase):
    """A camera found by libgphoto2.

    Parameters
    ----------
    ident : str, optional
        Model name (as ``gphoto2 --auto-detect`` prints it) or port (``usb:001,004``);
        default: the first camera found.
    raw_half_size : bool
        Decode RAW by 2x2 binning of the Bayer quad (fast, no interpolation): measured
        faster than a full demosaic (bench/bench_gphoto.py).
    busy_retries : int
        How often to retry when the camera says it is busy (-110).
    continuous : bool
        Where the camera has a continuous drive (a ``burstnumber`` setting) and the burst is
        not paced by ``interval_s``, one trigger takes several frames at the camera's own
        rate; otherwise each frame is its own trigger.
    before_trigger, before_download : callable, optional
        Called with the frame index just before each trigger / each download. Tests use
        ``before_download`` to set what libgphoto2's virtual camera serves for frame k
        (it reads its one file at download time, not at capture time).
    """

    name = "gphoto"

    def __init__(self, ident: str | None = None, raw_half_size: bool = True, busy_retries: int = 20,
                 decode_workers: int = 2, before_trigger: Callable[[int], None] | None = None,
                 before_download: Callable[[int], None] | None = None,
                 download_timeout_s: float = 10.0, max_session_captures: int | None = None,
                 continuous: bool = True):
        super().__init__()
        self.continuous = continuous
        self.ident = ident
        self.raw_half_size = raw_half_size
        self.busy_retries = busy_retries
        self.decode_workers = decode_workers
        self.before_trigger = before_trigger
        self.before_download = before_download
        self.download_timeout_s = download_timeout_s
        # A wait for the camera's events lasts at most this, so that interrupt() is seen. (On
        # libgphoto2's virtual camera, waits under 1 s play its capture delay, ~100 ms, in real
        # time, where 1 s and more returned events early; and there a wait over ~50 ms can take
        # twice as long: 200 ms took 400, measured.)
        self.event_wait_ms = 50
        self.drain_wait_ms = 10  # whatever is already waiting comes at once
        self.max_session_captures = max_session_captures
        self.files_per_shot = 1  # 2 when the camera saves RAW + JPEG: a burst sets it from the image format
        self.burst_settings: dict[str, Any] | None = None  # our settings as the latest burst set them
        self.camera: "gp.Camera | None" = None
        self.model = None
        self._captures_since_init = 0
        self._keep_dir: Path | None = None  # keep-raw: the camera's own files go here before deletion
        self._keep_failed: str | None = None
        self.kept_on_camera = 0  # files left on the camera because they could not be kept
        self._held: int | None = None  # the lock naming this process as the camera's user (_hold)

    def keep_originals(self, folder: Path | None) -> None:
        """With a folder, each downloaded file's bytes are written there as the camera made them
        (never re-encoded) and fsynced before the file is deleted from the camera; once a write
        fails (the disk is full), files are no longer deleted: they stay on the camera. None: off."""
        self._keep_dir = Path(folder) if folder is not None else None
        self._keep_failed = None
        self.kept_on_camera = 0

    # ------------------------------------------------------------------ open/close
    def _connect(self) -> "gp.Camera":
        cam = gp.Camera()
        if self.ident:
            found = list_cameras()
            match = [c for c in found if self.ident in (c["model"], c["port"])]
            if not match:
                names = ", ".join(f"{c['model']} on {c['port']}" for c in found) or "none"
                raise CameraError(f"no camera {self.ident!r} found; cameras seen: {names}")
            ports = gp.PortInfoList()
            ports.load()
            cam.set_port_info(ports[ports.lookup_path(match[0]["port"])])
            abil = gp.CameraAbilitiesList()
            abil.load()
            cam.set_abilities(abil[abil.lookup_model(match[0]["model"])])
        self._retry(cam.init, "open the camera")
        self._captures_since_init = 0
        return cam

    def open(self) -> None:
        try:
            cam = self._connect()
        except CameraDisconnected as e:
            raise CameraError(f"no camera found ({e}); connect it, switch it on and set USB mode to PTP") from None
        self.camera = cam
        try:
            summary = cam.get_summary().text
        except gp.GPhoto2Error:
            summary = ""
        if self.max_session_captures is None and "Manufacturer: GP" in summary and "Model: VC" in summary:
            # libgphoto2's virtual camera holds 26 objects per session, deleted or not.
            self.max_session_captures = 25
        try:
            self.model = cam.get_abilities().model
        except gp.GPhoto2Error:
            self.model = "?"
        self._hold(cam)
        super().open()

    def _hold(self, cam: "gp.Camera") -> None:
        """Note this process as the camera's user (a lock named after its port), or refuse, naming the sssi
        daemon that has it: two would trigger one camera (libgphoto2's virtual one lets them; a real one's
        USB claim fails, where the message could only guess at the desktop's auto-mounter)."""
        try:
            port = cam.get_port_info().get_path()
        except gp.GPhoto2Error:
            return
        key = re.sub(r"[^A-Za-z0-9.-]", "_", port)
        if os.environ.get("VCAMERADIR"):  # libgphoto2's virtual cameras all sit on usb:001,001: one a folder
            key += "-" + hashlib.sha1(os.path.realpath(os.environ["VCAMERADIR"]).encode()).hexdigest()[:12]
        try:
            folder = _lock_dir()
        except CameraError:
            self._let_go(cam)
            raise
        try:
            self._held = locks.take(folder / f"gphoto-{key}.lock")
        except locks.Held as e:
            if e.pid == str(os.getpid()):
                return  # this process's other driver (a library caller's): its own business
            self._let_go(cam)
            raise CameraError(f"another sssi daemon (pid {e.pid}) has this camera ({self.model} on {port}); stop it "
                              f"(`kill {e.pid}`, or `sssi shutdown` against it), or choose another camera "
                              "(`sssi cameras`, --camera gphoto:MODEL)") from None

    def _let_go(self, cam: "gp.Camera") -> None:
        """The camera just opened, closed again: it is not to be used (refused by its lock)."""
        self.camera = None
        try:
            cam.exit()
        except gp.GPhoto2Error:
            pass

    def close(self) -> None:
        if self.camera is not None:
            try:
                self.camera.exit()
            except gp.GPhoto2Error:
                pass
        self.camera = None
        if self._held is not None:
            locks.release(self._held)
            self._held = None
        super().close()

    def _reinit(self) -> None:
        """A fresh session empties the camera's object store. It must be a new Camera
        object: libgphoto2 double-frees when one object is exited and initialised again."""
        old, self.camera = self.camera, None
        try:
            old.exit()
        except gp.GPhoto2Error:
            pass
        del old  # the old object must be gone before the new session starts (its teardown touches the port)
        self.camera = self._connect()

    def _retry(self, fn, action: str, *args, interruptible: bool = False):
        """``fn(*args)``, again after a back-off while the camera says it is busy. ``interruptible``:
        :meth:`interrupt` ends the back-off and the call returns ``_INTERRUPTED``, never having
        succeeded (what starts a capture; restoring settings and deleting downloaded files must
        finish even when the burst is ending)."""
        delay = 0.02
        for attempt in range(self.busy_retries + 1):
            try:
                return fn(*args)
            except gp.GPhoto2Error as e:
                if e.code == _BUSY and attempt < self.busy_retries:
                    # "I/O in progress": the camera is still writing
                    if interruptible:
                        if not self._sleep(delay):
                            return _INTERRUPTED
                    else:
                        time.sleep(delay)
                    delay = min(delay * 2, 0.5)
                    continue
                raise _explain(e, action) from None

    # ------------------------------------------------------------------ settings
    def _widgets(self) -> dict[str, Any]:
        cfg = self._retry(self.camera.get_config, "read settings")
        found = {}
        for ours, names in WIDGETS.items():
            for n in names:
                try:
                    found[ours] = cfg.get_child_by_name(n)
                    break
                except gp.GPhoto2Error:
                    continue
        self._widget_names = {ours: w.get_name() for ours, w in found.items()}  # this camera's own, for hints
        return found

    @staticmethod
    def _choices(w) -> list[str]:
        try:
            return [w.get_choice(i) for i in range(w.count_choices())]
        except gp.GPhoto2Error:
            return []

    def identity(self) -> dict[str, str]:
        return {"model": self.model} if self.model and self.model != "?" else {}

    def settings(self) -> dict[str, SettingInfo]:
        self._require_open()
        out: dict[str, SettingInfo] = {}
        ws = self._widgets()
        for ours, w in ws.items():
            if ours in ("burst_number", "drive_mode", "auto_iso"):
                continue
            value = w.get_value()
            choices = self._choices(w)
            ro = bool(w.get_readonly())
            if ours == "exposure_s":
                secs = sorted({s for s in map(parse_shutter, choices) if s})
                now = parse_shutter(value)
                if now is None and _BULB.fullmatch(str(value).strip()):
                    now = "bulb"  # said as it is: no speed of its own (a burst refuses it)
                out[ours] = SettingInfo(ours, "float", now, min(secs, default=None),
                                        max(secs, default=None), choices=secs or None, readonly=ro)
            elif ours == "aperture":
                fs = [f for f in map(parse_fnumber, choices) if f]
                out[ours] = SettingInfo(ours, "choice", parse_fnumber(value), choices=fs or None, readonly=ro)
            elif ours == "iso":
                isos = [i for i in map(parse_iso, choices) if i is not None]
                now = parse_iso(value)
                auto = ws.get("auto_iso")
                if auto is not None:  # Nikon: with auto-ISO on the camera chooses, whatever iso holds
                    if not auto.get_readonly() and pick_iso(choices, "auto") is None:
                        isos.append("Auto")
                    now = "Auto" if _is_on(auto.get_value()) else now
                out[ours] = SettingInfo(ours, "choice", now, choices=isos or None, readonly=ro)
            elif ours == "capture_target":
                out[ours] = SettingInfo(ours, "choice", self._target_name(value), choices=["ram", "card"], readonly=ro)
            else:
                out[ours] = SettingInfo(ours, "choice", value, choices=choices or None, readonly=ro)
        return out

    @staticmethod
    def _target_name(v: str) -> str:
        return "ram" if v.lower() in _RAM else "card" if v.lower().startswith(_CARD) else v

    def check_settings(self, values: dict[str, Any]) -> None:
        """Refuse, before anything is set, a setting this camera lacks or a value it does not offer."""
        self._plan(values)

    def _plan(self, values: dict[str, Any]) -> list[tuple[str, Any, Any]]:
        """What setting ``values`` (ours) writes, each found before any is written, so that a value the
        camera does not offer changes nothing: (our name, widget, its text), the text None for a Nikon's
        iso=Auto (its auto-ISO switched on, its iso left as it was)."""
        offered = self.settings()
        for k in values:
            if k not in offered:
                raise UnsupportedSetting(f"this camera ({self.model}) does not offer {k!r}; it offers: "
                                         f"{', '.join(sorted(offered)) or 'nothing we know'}")
        ws = self._widgets()
        steps = []
        for k, v in values.items():
            w = ws[k]
            choices = self._choices(w)
            if k == "exposure_s":
                cands = [(abs(parse_shutter(c) - float(v)) / float(v), c) for c in choices if parse_shutter(c)]
                if not cands:
                    raise UnsupportedSetting("camera offers no numeric shutter speeds")
                err, text = min(cands)
                if err > 0.25:
                    raise UnsupportedSetting(f"exposure_s={float(v):g} is not near any shutter speed this camera "
                                             f"({self.model}) offers; choose one of: "
                                             f"{', '.join(c for c in choices if parse_shutter(c))}")
            elif k == "aperture":
                text = next((c for c in choices if parse_fnumber(c) == float(v)), None)
            elif k == "iso":
                text = pick_iso(choices, v)
                auto = ws.get("auto_iso")
                if text is None and _iso_key(v) == "auto" and auto is not None and not auto.get_readonly():
                    steps.append((k, auto, None))
                    continue
            elif k == "capture_target":
                said = str(v).strip().lower()
                want = _RAM if said == "ram" else _CARD if said == "card" else (said,)
                text = next((c for c in choices if c.lower() in want or c.lower().startswith(want)), None)
            else:  # the camera's text, else ignoring case and spaces ("raw+jpeg fine" is "RAW + JPEG Fine")
                key = re.sub(r"\s+", "", str(v)).lower()
                text = v if v in choices else next((c for c in choices if re.sub(r"\s+", "", c).lower() == key), None)
            if text is None:
                raise UnsupportedSetting(f"{k}={v!r} not offered; choose one of {offered[k].choices}")
            steps.append((k, w, text))
        return steps

    def configure(self, **values: Any) -> None:
        """Set settings in our words; exposure_s snaps to the nearest shutter speed offered."""
        self._require_open()
        steps = self._plan(values)
        self._note_set(values)
        ws = self._widgets()
        for k, w, text in steps:
            if text is None:  # iso=Auto on a Nikon: its auto-ISO on
                self._set_auto_iso(w, True)
                continue
            w.set_value(text)
            self._retry(self.camera.set_single_config, f"set {k}", w.get_name(), w)
            if k == "iso" and _iso_key(text) != "auto":
                self._set_auto_iso(ws.get("auto_iso"), False)  # else the camera overrides it

    def _set_auto_iso(self, w, on: bool) -> bool:
        """A Nikon's auto-ISO (``w``; None elsewhere) set ``on``, or off for an ISO of the user's own: with
        it on, the camera overrides the ISO set. Noted for the put-back: a burst's iso=800 turns it off for
        the burst only. False: the camera has no auto-ISO of its own to set."""
        if w is None or w.get_readonly():
            return False
        if _is_on(w.get_value()) == on:
            return True
        choices = self._choices(w)
        want = ("on", "1") if on else ("off", "0")
        pick = next((c for c in choices if c.strip().lower() in want), None) if choices else int(on)
        if pick is None:
            raise UnsupportedSetting(f"this camera ({self.model}) offers no auto-ISO {want[0]}: its autoiso "
                                     f"choices are {', '.join(choices)}")
        self._note_set(["auto_iso"])
        w.set_value(pick)
        self._retry(self.camera.set_single_config, f"turn auto-ISO {want[0]}", w.get_name(), w)
        if not on:
            log.info("auto-ISO turned off: the camera would override the ISO set")
        return True

    # ------------------------------------------------------------------ the camera's own widgets
    native_kind = "gphoto2 widget"
    _CONTAINERS = (gp.GP_WIDGET_WINDOW, gp.GP_WIDGET_SECTION)
    _KINDS = {gp.GP_WIDGET_RADIO: "choice", gp.GP_WIDGET_MENU: "choice", gp.GP_WIDGET_RANGE: "float",
              gp.GP_WIDGET_TOGGLE: "bool", gp.GP_WIDGET_TEXT: "str", gp.GP_WIDGET_DATE: "int"}

    def _native_widgets(self, cfg=None) -> dict[str, Any]:
        """Every leaf widget of the camera's configuration tree, by name (``gphoto2 --list-config``)."""
        cfg = cfg or self._retry(self.camera.get_config, "read settings")
        found: dict[str, Any] = {}
        stack = [cfg]
        while stack:
            w = stack.pop()
            for i in range(w.count_children()):
                ch = w.get_child(i)
                if ch.get_type() in self._CONTAINERS:
                    stack.append(ch)
                elif ch.get_type() in self._KINDS:  # not buttons
                    found.setdefault(ch.get_name(), ch)
        return found

    def native_settings(self) -> dict[str, SettingInfo]:
        self._require_open()
        out = {}
        for name, w in sorted(self._native_widgets().items()):
            t = w.get_type()
            info = SettingInfo(name, self._KINDS[t], w.get_value(), readonly=bool(w.get_readonly()))
            if t in (gp.GP_WIDGET_RADIO, gp.GP_WIDGET_MENU):
                info.choices = self._choices(w)
            elif t == gp.GP_WIDGET_RANGE:
                info.min, info.max, _step = w.get_range()
            out[name] = info
        return out

    @staticmethod
    def _as_number(text: str) -> float | None:
        t = str(text).strip().lower()
        return parse_fnumber(t) if t.startswith("f") else parse_shutter(t)

    def check_native(self, values: dict[str, Any]) -> None:
        """Refuse, before anything is set, a widget this camera lacks or a value it does not take."""
        self._plan_native(values)

    def _plan_native(self, values: dict[str, Any]) -> list[tuple[str, Any, Any]]:
        """(widget name, widget, value to write) for each of ``values``, all found before any is written."""
        ws = self._native_widgets()
        steps = []
        for name, v in values.items():
            w = ws.get(name)
            if w is None:
                raise UnsupportedSetting(f"this camera ({self.model}) has no setting {name!r}; its gphoto2 widgets "
                                         f"are: {names_hint(name, ws)}")
            if w.get_readonly():
                raise UnsupportedSetting(f"{name} is read-only on this camera ({self.model})")
            t, text = w.get_type(), str(v).strip()
            if t in (gp.GP_WIDGET_RADIO, gp.GP_WIDGET_MENU):
                choices = self._choices(w)
                want = self._as_number(text)
                pick = next((c for c in choices if c == text), None) \
                    or next((c for c in choices if c.lower() == text.lower()), None) \
                    or next((c for c in choices if want is not None and (self._as_number(c) or 0) > 0
                             and abs(self._as_number(c) - want) <= 1e-3 * want), None)
                if pick is None:
                    raise UnsupportedSetting(f"{name}={text!r} is not offered by this camera ({self.model}); "
                                             f"choose one of: {', '.join(choices)}")
                value = pick
            elif t == gp.GP_WIDGET_RANGE:
                lo, hi, _step = w.get_range()
                try:
                    value = float(text)
                except ValueError:
                    raise UnsupportedSetting(f"{name} takes a number from {lo:g} to {hi:g}, got {text!r}") from None
                if not lo <= value <= hi:
                    raise UnsupportedSetting(f"{name}={text} is out of range: {lo:g} to {hi:g}")
            elif t == gp.GP_WIDGET_TOGGLE:
                value = {"1": 1, "on": 1, "true": 1, "yes": 1, "0": 0, "off": 0, "false": 0, "no": 0}.get(text.lower())
                if value is None:
                    raise UnsupportedSetting(f"{name} is on or off (1/0), got {text!r}")
            elif t == gp.GP_WIDGET_DATE:
                try:
                    value = int(text)
                except ValueError:
                    raise UnsupportedSetting(f"{name} takes seconds since 1970, got {text!r}") from None
            else:
                value = text
            steps.append((name, w, value))
        return steps

    def configure_native(self, values: dict[str, Any]) -> None:
        """Set widgets by their gphoto2 names (``shutterspeed=1/100``, ``f-number=8``,
        ``capturetarget="Internal RAM"``). A choice matches exactly, else ignoring case, else by
        its number (``1/100`` is ``0.0100s``; ``8`` is ``f/8``). All are checked before any is set."""
        self._require_open()
        for name, w, value in self._plan_native(values):
            w.set_value(value)
            self._retry(self.camera.set_single_config, f"set {name}", name, w)
            self._set_by_name(name)

    def _set_by_name(self, name: str) -> None:
        """A widget set by its gphoto2 name is the user's own now, as one of ours set is (``_note_set``): a
        missed or pending put-back of the same setting is void."""
        if not (self._not_put_back or self._pending):
            return
        self._void_put_back([o for o, w in self._widgets().items() if w.get_name() == name])

    def _snapshot(self, names) -> dict[str, Any]:
        """Our writable widgets' text ('1/100', not seconds), all of them (gphoto's burst asks for all)."""
        return {k: w.get_value() for k, w in self._widgets().items() if not w.get_readonly()}

    def not_put_back(self) -> dict[str, Any]:
        """As the base's, a widget that is not one of our settings under its gphoto2 name (``autoiso``)."""
        from ..notation import OURS

        names = getattr(self, "_widget_names", {})
        return {k if k in OURS else names.get(k, WIDGETS[k][0]): v for k, v in super().not_put_back().items()}

    def _restore(self, values: dict[str, Any]) -> None:  # where they differ
        if self.camera is None:  # a fresh session that could not start
            raise CameraDisconnected("the camera is closed")
        ws, done = self._widgets(), set()
        try:
            for k, v in values.items():
                if k in ws and ws[k].get_value() != v:
                    ws[k].set_value(v)
                    self._retry(self.camera.set_single_config, f"put {k} back", ws[k].get_name(), ws[k])
                done |= {k} & ws.keys()
            if missing := sorted(set(values) - set(ws)):
                raise UnsupportedSetting(f"this camera ({self.model}) has no {', '.join(missing)} now")
        except Exception as e:
            e.not_put_back = set(values) - done  # the others were set: _put_back says only these
            raise

    # ------------------------------------------------------------------ capture
    def _trigger(self, k: int, count: int = 1) -> float:
        """Start capture of frames k .. k+count-1 (count > 1 only in continuous drive); return the host time."""
        if self.before_trigger:
            self.before_trigger(k)
        t = time.monotonic()
        # A back-off ended by interrupt() triggered nothing (the wait for the picture then sees the
        # interrupt); a trigger that went through counts, even if interrupt() came during the call.
        if self._retry(self.camera.trigger_capture, "trigger a capture", interruptible=True) is not _INTERRUPTED:
            self._captures_since_init += count * self.files_per_shot  # the store holds files, not shots
        return t

    def _session_full(self) -> bool:
        return self.max_session_captures is not None and \
            self._captures_since_init + self.files_per_shot > self.max_session_captures

    def _drain_events(self, max_events: int = 200) -> int:
        """Discard the events already waiting, as python-gphoto2's examples do before capturing:
        a FILE_ADDED left from before (a picture an interrupted burst never fetched, or one taken
        by hand) must not answer this burst's first wait. Its file stays on the camera."""
        for n in range(max_events):
            try:
                kind, _ = self.camera.wait_for_event(self.drain_wait_ms)
            except gp.GPhoto2Error as e:
                raise _explain(e, "read the camera's events") from None
            if kind == gp.GP_EVENT_TIMEOUT:
                return n
        return max_events  # a camera that never goes quiet (live view, say): start anyway

    def _wait_file(self, timeout_s: float | None = None) -> "gp.CameraFilePath | None":
        """The next picture the camera reports; None if interrupt() came first."""
        timeout_s = timeout_s or self.download_timeout_s
        deadline = time.monotonic() + timeout_s
        while not self.interrupted:
            left_s = deadline - time.monotonic()
            if left_s <= 0:
                raise NoPicture(f"no picture arrived within {timeout_s:.0f} s of the trigger")
            try:
                kind, data = self.camera.wait_for_event(min(self.event_wait_ms, int(left_s * 1000) + 1))
            except gp.GPhoto2Error as e:
                raise _explain(e, "wait for the picture") from None
            if kind == gp.GP_EVENT_FILE_ADDED:
                return data
        return None

    def _download(self, path, k: int = 0) -> tuple[bytes, dict[str, Any]]:
        """The picture's bytes, and what became of the original (kept where, or why not)."""
        f = self._retry(self.camera.file_get, "download the picture", path.folder, path.name, gp.GP_FILE_TYPE_NORMAL)
        data = bytes(memoryview(f.get_data_and_size()))
        kept: dict[str, Any] = {}
        # Captured to the camera's RAM, a file not downloaded is gone when the session ends: leaving
        # it there keeps nothing, and fills the RAM.
        target = (self.burst_settings or {}).get("capture_target")
        in_ram = target == "ram"
        if self._keep_dir is not None:
            if self._keep_failed is None:
                name = f"{k:05d}_{os.path.basename(path.name)}"
                try:
                    _write_synced(self._keep_dir / name, data)
                    kept["kept_file"] = name
                except OSError as e:
                    self._keep_failed = "the disk is full" if e.errno == errno.ENOSPC else str(e)
                    fix = "free space" if e.errno == errno.ENOSPC else "make the output folder writable"
                    kept["kept_error"] = (
                        f"keeping the camera's files stopped at {path.name}: {self._keep_failed}; the camera captures "
                        "to its RAM, so the originals from here on are not kept (they are stacked): "
                        f"{fix}, or set capture_target=card to keep them on its card" if in_ram else
                        f"keeping the camera's files stopped at {path.name}: {self._keep_failed}; from here on "
                        "they are not deleted from the camera's card (nothing is lost)")
            if "kept_file" not in kept and not in_ram:
                self.kept_on_camera += 1
                kept["on_camera"] = f"{path.folder}/{path.name}"
                return data, kept  # not on our disk: the camera's copy stays
        elif target == "card":  # the photographer's card, and the original is kept nowhere else
            kept["on_camera"] = f"{path.folder}/{path.name}"
            return data, kept
        try:
            self._retry(self.camera.file_delete, "delete the picture from the camera", path.folder, path.name)
        except CameraError:
            pass  # on a card that refuses deletion the picture just stays there
        return data, kept

    def _decode(self, data: bytes, name: str):
        return decode_bytes(data, name, raw_half_size=self.raw_half_size), read_meta(data, name)

    def _frames(self, n_frames, total_s, exposure_s, interval_s) -> Iterator[Frame]:
        """Not the base loop: frames come from triggers, several a trigger in continuous drive, and
        total_s stops the triggers, not the frames a trigger has already exposed (:class:`_Burst`)."""
        self._require_open()
        with self.settings_restored():
            self._configure_burst(exposure_s, None)  # the interval paces the triggers (_Burst): not a setting
            now = self.settings()
            self.burst_settings = {k: v.value for k, v in now.items()}  # what this burst is shot at
            info = now.get("exposure_s")
            exp_setting = info.value if info else None
            if exp_setting == "bulb":
                raise UnsupportedSetting(f"the camera ({self.model}) is set to Bulb, which exposes for as long as "
                                         "the shutter is held: a burst needs a shutter speed; set one on the camera, "
                                         "with `sssi config set exposure_s=1/100`, or for this exposure (--exposure-s)")
            n = self.burst_length(n_frames, total_s, interval_s or max(exp_setting or 0.0, 0.2))
            # Timed and unpaced, the count is only a guess at how many frames the seconds hold (a camera
            # is 1 to 20 a second): total_s ends the burst, not the guess, or a fast camera ends early.
            cap = n if n_frames is not None or interval_s else sys.maxsize
            yield from _Burst(self, n, total_s, interval_s, exp_setting, cap).frames()


class _Burst:
    """One gphoto burst's bookkeeping: the triggers, the files they are expected to bring, how many
    frames one trigger takes (continuous drive), a fresh session when the camera's object store is
    full, and the decoding. Pipelined: the camera exposes frame k+1 while frame k is downloaded.

    Parameters
    ----------
    cam : GPhotoCamera
    n : int
        Frames to take, or for a timed burst the frames expected (continuous drive sizes its triggers by it).
    total_s : float, optional
        No trigger after this long; frames a trigger has already exposed are still taken.
    interval_s : float, optional
        Pace: frame k is triggered k intervals after the burst's start (one trigger per frame).
    exp_setting : float, optional
        The camera's exposure setting, for frames whose EXIF says none.
    cap : int, optional
        At most this many frames (default ``n``); a timed burst that is not paced has none: total_s ends it.
    """

    def __init__(self, cam: GPhotoCamera, n: int, total_s: float | None, interval_s: float | None,
                 exp_setting: float | None, cap: int | None = None):
        self.cam, self.n, self.total_s, self.interval_s = cam, n, total_s, interval_s
        self.cap = n if cap is None else cap
        self.exp_setting = exp_setting
        self.t0 = time.monotonic()
        self.limit = 1  # frames one trigger may take
        self.widget = None  # burstnumber, found once when the camera is in continuous drive
        self.burst_set: int | None = None  # what burstnumber was last set to
        self.t_trig = 0.0  # host time of the latest trigger
        self.expected = 0  # files the triggers so far deliver
        self.first_of_trigger = 0  # the latest trigger's first frame
        self.latency_s = 0.0  # from that trigger to its first file
        self.exif_anchor_s: float | None = None  # camera clock at host time 0, from the first frame
        self.last_t_s = -1.0

    def frames(self) -> Iterator[Frame]:
        cam = self.cam
        pool = ThreadPoolExecutor(max_workers=cam.decode_workers, thread_name_prefix="sssi-decode")
        waiting: collections.deque[tuple[int, float, str, Future]] = collections.deque()
        try:
            if cam._session_full():
                cam._reinit()
            self.limit = self._continuous_limit()
            cam.files_per_shot = self._files_per_shot()
            cam._drain_events()
            self._start(0)
            stopping = False
            # Interrupted, the loop ends and what was already downloaded is still delivered: its
            # original is kept and gone from the camera, so it must reach the burst's record.
            for k in range(self.cap):
                path = self._file_for(k)
                if path is None:
                    break  # interrupted
                arrived = time.monotonic()
                # Host time of the exposure start: the trigger time, and in continuous drive, for
                # the later frames of one trigger, their arrival less the first one's latency.
                # EXIF sub-second times replace these where the camera writes them (_frame_time).
                if k == self.first_of_trigger:
                    self.latency_s = arrived - self.t_trig
                    stamp = self.t_trig - self.t0
                else:
                    stamp = arrived - self.latency_s - self.t0
                path, twin = self._twin_of(path)
                # Past total_s no trigger follows, but frames a continuous trigger still has
                # coming are taken: the camera exposed them, and left there they would only
                # fill its store.
                stopping = stopping or (self.total_s is not None and time.monotonic() - self.t0 >= self.total_s)
                more = k + 1 < self.cap and not stopping
                due = more and k + 1 == self.expected  # the camera has no more coming: trigger again
                # Pipelined: the camera exposes k+1 while we fetch k. Only when the session's
                # object store is full do we fetch first and start a fresh session.
                later = due and cam._session_full()
                if due and not later:
                    if not self._wait_interval(k + 1):
                        break
                    try:
                        self._start(k + 1)
                    except StoreFull:
                        later = True
                if cam.before_download:
                    cam.before_download(k)
                data, kept = cam._download(path, k)
                if twin is not None:  # kept beside the frame and deleted from the camera; not stacked
                    _, twin_kept = cam._download(twin, k)
                    kept["twin"] = twin.name
                    if "kept_file" in twin_kept:
                        kept["twin_kept_file"] = twin_kept["kept_file"]
                waiting.append((k, stamp, path.name, kept, pool.submit(cam._decode, data, path.name)))
                if later:
                    cam._reinit()  # burstnumber is the camera's setting: it outlives the session
                    if not self._wait_interval(k + 1):
                        break
                    self._start(k + 1)
                while waiting and (waiting[0][4].done() or len(waiting) > cam.decode_workers):
                    yield self._finish(waiting.popleft())
                if cam.interrupted:
                    break
                if stopping and k + 1 >= self.expected:
                    break
            while waiting:
                yield self._finish(waiting.popleft())
        except CameraError:
            # The camera went away: what was already downloaded is still delivered.
            while waiting:
                yield self._finish(waiting.popleft())
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def _continuous_limit(self) -> int:
        """Frames one trigger may take: the camera's burstnumber range, when its drive mode is
        continuous (in single-frame drive a camera ignores burstnumber) and interval_s does not
        pace the burst."""
        cam = self.cam
        if not cam.continuous or self.interval_s:
            return 1
        ws = cam._widgets()
        w, drive = ws.get("burst_number"), ws.get("drive_mode")
        if w is None or w.get_readonly() or drive is None or not _CONTINUOUS.search(str(drive.get_value())):
            return 1
        try:
            lo, hi, _step = w.get_range()
        except gp.GPhoto2Error:
            return 1
        self.widget = w  # burstnumber is touched only in continuous drive
        return max(1, int(hi))

    def _files_per_shot(self) -> int:
        """2 when the camera's image format makes a RAW and a JPEG of each shot, else 1 (from the
        settings the burst read as it began: the camera's configuration is slow to read again)."""
        fmt = (self.cam.burst_settings or {}).get("image_format")
        return 2 if fmt is not None and _TWO_FILES.search(str(fmt)) else 1

    def _twin_of(self, path) -> tuple[Any, Any]:
        """With RAW + JPEG, the shot's other file, which comes right after the first: (the file to
        stack, the other), the RAW stacked (as from a card folder). Else (path, None)."""
        cam = self.cam
        if cam.files_per_shot < 2:
            return path, None
        try:
            twin = cam._wait_file(max(2.0, 4 * self.latency_s))
        except NoPicture:
            cam.files_per_shot = 1  # the camera makes one file a shot after all: go on so
            return path, None
        if twin is None:  # interrupted: the twin stays on the camera
            return path, None
        if os.path.splitext(twin.name)[1].lower() in RAW_SUFFIXES \
                and os.path.splitext(path.name)[1].lower() not in RAW_SUFFIXES:
            return twin, path
        return path, twin

    def _start(self, k: int) -> None:
        """Trigger for frames k onwards: one, or a continuous run of several."""
        cam = self.cam
        room = ((cam.max_session_captures - cam._captures_since_init) // cam.files_per_shot
                if cam.max_session_captures else self.cap)
        count = max(1, min(self.limit, self.n - k, self.cap - k, room))
        w = self.widget  # reading the whole config again for it is slow on a real camera
        if w is not None and count != self.burst_set:
            w.set_value(type(w.get_value())(count))
            cam._note_set(["burst_number"])
            cam._retry(cam.camera.set_single_config, "set the burst length", w.get_name(), w)
            self.burst_set = count
        self.t_trig = cam._trigger(k, count)
        self.expected, self.first_of_trigger = k + count, k

    def _file_for(self, k: int) -> "gp.CameraFilePath | None":
        """Frame k's file, as the camera reports it; None if interrupted."""
        cam = self.cam
        if k == self.first_of_trigger:
            return cam._wait_file(self._first_wait_s())
        try:  # the next frame of a continuous trigger comes a frame time after the last
            return cam._wait_file(max(2.0, 4 * self.latency_s))
        except NoPicture:
            # Fewer frames than asked: the camera does not burst after all. Go on one trigger
            # per frame rather than failing the exposure.
            self.limit = 1
            self._start(k)
            return cam._wait_file(self._first_wait_s())

    def _first_wait_s(self) -> float:
        """How long a trigger's first picture may take: the download timeout after the exposure itself (a
        30" exposure is not a camera gone at 10 s)."""
        return self.cam.download_timeout_s + (self.exp_setting or 0.0)

    def _wait_interval(self, k: int) -> bool:
        """With interval_s, wait until frame k is due; False if interrupted."""
        return not self.interval_s or self.cam._sleep(self.t0 + k * self.interval_s - time.monotonic())

    def _finish(self, item) -> Frame:
        k, stamp, name, kept, fut = item
        cam, exp_setting = self.cam, self.exp_setting
        try:
            dec, exif = fut.result()
        except DecodeError as e:
            # Reported and rejected downstream, never blended; the burst goes on.
            cam.stats.captured += 1
            return Frame.damaged(k, stamp, exp_setting or 0.0, f"{name}: {e}", **kept)
        cam.stats.captured += 1
        t, source = self._frame_time(stamp, exif)
        camera_meta = exif.for_output()
        camera_meta.setdefault("model", cam.model)
        return Frame(pixels=dec.pixels, seq=k, t_start_s=t, exposure_s=exif.exposure_s or exp_setting or 0.0,
                     pixel_format=dec.pixel_format, encoding=dec.encoding,
                     metadata={"file": name, "camera": cam.model, "time_source": source, "camera_meta": camera_meta,
                               "exposure_source": "exif" if exif.exposure_s else "setting", **kept, **dec.metadata})

    def _frame_time(self, host_s: float, exif) -> tuple[float, str]:
        """The camera's own clock (EXIF time with sub-seconds) where it has one, anchored to the
        first frame's host time; otherwise the host's trigger time. Seconds-only EXIF times are
        too coarse for a burst, and a time that runs backwards means the clocks can't be mixed."""
        t, source = host_s, "host"
        if exif.subsec and exif.time_s is not None:
            if self.exif_anchor_s is None:
                self.exif_anchor_s = exif.time_s - host_s
            cam_t = exif.time_s - self.exif_anchor_s
            if cam_t > self.last_t_s and abs(cam_t - host_s) < 5.0:
                t, source = cam_t, "exif"
        self.last_t_s = max(self.last_t_s, t)
        return t, source
