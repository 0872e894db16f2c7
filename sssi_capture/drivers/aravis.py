"""Machine-vision cameras through Aravis 0.8 (GenICam: GigE Vision and USB3 Vision).

Frames stream from a pool of pre-allocated buffers; each buffer is popped and pushed back
in one ``with`` block (its pixels copied out in between), so it returns to the pool however
the burst ends. Anything but a complete buffer (missing packets, timeouts, size mismatches)
is counted as dropped, with its status, and never passed on; a gap in frame ids counts too.

Set-up: ``apt-get install gir1.2-aravis-0.8 aravis-tools libgirepository1.0-dev
libcairo2-dev`` then the ``aravis`` extra (``pygobject<3.51``: 3.51+ needs girepository-2.0).
``aravis:Fake_1`` is Aravis's in-process fake camera; ``arv-fake-gv-camera-0.8 -i
127.0.0.1`` gives a GigE Vision one on loopback.
"""
from __future__ import annotations

import ipaddress
import logging
import socket
import struct
import threading
import time
from contextlib import contextmanager
from typing import Any, Iterator

import numpy as np

try:
    import gi

    gi.require_version("Aravis", "0.8")
    from gi.repository import Aravis
except (ImportError, ValueError) as e:
    from ..install import extra_install

    raise ImportError(
        "the aravis driver needs Aravis 0.8 through PyGObject: apt-get install gir1.2-aravis-0.8 "
        "libgirepository1.0-dev libcairo2-dev, then pygobject<3.51 (3.51+ needs girepository-2.0): "
        f"{extra_install('aravis')}"
    ) from e

from ..frames import Encoding, Frame, Layout, PixelFormat
from .frame_period import check_exposure_fits
from .pfnc import PACKED, packed_size, unpack
from .base import (names_hint, no_frame_limit_s, Burst, CameraDisconnected, CameraError, DriverBase, SettingInfo,
                   UnsupportedSetting)

log = logging.getLogger(__name__)

_BAYER_LAYOUTS = {"BayerRG": Layout.BAYER_RGGB, "BayerBG": Layout.BAYER_BGGR, "BayerGR": Layout.BAYER_GRBG,
                  "BayerGB": Layout.BAYER_GBRG}

# GenICam PFNC name -> (layout, significant bits, numpy dtype of a pixel as unpacked, channels)
PIXEL_FORMATS: dict[str, tuple[Layout, int, Any, int]] = {
    "Mono8": (Layout.MONO, 8, np.uint8, 1),
    # a uint16 a pixel, this many bits of it significant
    **{f"Mono{bits}": (Layout.MONO, bits, np.uint16, 1) for bits in (10, 12, 14, 16)},
    **{f"{bayer}{bits}": (layout, bits, np.uint16, 1) for bayer, layout in _BAYER_LAYOUTS.items()
       for bits in (10, 12, 14, 16)},
    "RGB8": (Layout.RGB, 8, np.uint8, 3),
    "RGB8Packed": (Layout.RGB, 8, np.uint8, 3),
    **{f"{bayer}8": (layout, 8, np.uint8, 1) for bayer, layout in _BAYER_LAYOUTS.items()},
    # packed (pfnc.py unpacks them): Mono10p, Mono12Packed, BayerRG12p ...
    **{name: (Layout.MONO if name.startswith("Mono") else _BAYER_LAYOUTS[name[:7]], bits, np.uint16, 1)
       for name, (bits, _) in PACKED.items()},
}


# SFNC features whose number has a unit, and the one of ours that takes a unit as written.
_FEATURE_UNITS = {"ExposureTime": (" of microseconds", "; or give exposure_s={text}"),
                  "Gain": (" of dB", "; or give gain_db={text}"),
                  "AcquisitionFrameRate": (" of frames a second", "")}


# The SFNC features behind our settings: one set by its own name voids a missed put-back of ours.
_OURS_BY_FEATURE = {"ExposureTime": "exposure_s", "Gain": "gain_db", "GainRaw": "gain_db",
                    "AcquisitionFrameRate": "interval_s", "PixelFormat": "pixel_format", "Width": "width",
                    "Height": "height", "OffsetX": "offset_x", "OffsetY": "offset_y"}


# SFNC features of the sensor's temperature (°C), the sensor's own first; read again at most this often:
# one register read a frame would cost a GigE camera's frame rate, and a sensor warms over minutes.
_TEMPERATURE_FEATURES = ("SensorTemperature", "DeviceTemperature")
_TEMPERATURE_EVERY_S = 1.0
_WEEK_S = 7 * 86400.0  # the longest trigger wait that is a number

GVCP_PORT = 3956
_CHECK_CAMERA = ("check that it is powered and its cable is in, that this host has an address on its subnet "
                 "(`ip addr`; `sssi cameras` lists the cameras that answer), and that no firewall drops UDP port 3956")


def gvcp_answers(address: str, timeout_s: float, tries: int, local: str | None = None) -> bool:
    """Whether a GigE Vision camera at ``address`` answers one register read (GVCP READREG of its
    Version register), ``tries`` times at most, ``timeout_s`` each. Aravis's own reads of a camera that
    went away take 2.5 s each (5 retries of 500 ms, fixed in libaravis 0.8); this takes at most the budget.
    Any host may read a camera's registers (only writes need control), so the controller's session is
    left alone. ``local``: the host's address on the camera's interface, as Aravis uses it (a link-local
    camera may have no route but that interface's)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(timeout_s)
        if local:
            try:
                sock.bind((local, 0))
            except OSError:
                pass  # the routing table's choice, then
        for req_id in range(1, tries + 1):
            # header: key 0x42, flags 0x01 (acknowledge), READREG_CMD 0x0080, 4 payload bytes, request id
            try:
                sock.sendto(struct.pack(">BBHHHI", 0x42, 0x01, 0x0080, 4, req_id, 0x0000), (address, GVCP_PORT))
                while True:
                    data = sock.recv(64)
                    if len(data) >= 8 and struct.unpack(">HHHH", data[:8])[1:4:2] == (0x0081, req_id):
                        return True  # READREG_ACK to this request
            except socket.timeout:
                continue
            except OSError:  # nothing listens there (ICMP port unreachable), or no route to it
                time.sleep(timeout_s)
    return False


def _release(held: list) -> None:
    """Let go of a GigE camera that does not answer, on a thread of its own. Aravis's leave_control runs
    with the GIL released (a PyGObject call); the camera object's finalizer, which would make the same
    retries holding it, then finds control left already."""
    try:
        held[0].get_device().leave_control()
    except Exception:
        pass
    held.clear()


def check_roi_fits(offset: int, size: int, sensor_px: int, off_name: str, size_name: str, extent: str) -> None:
    """Refuse a region that ends past the sensor's edge (Aravis's Fake takes it, and sends frames of that
    size as if the sensor were wider), naming both ways out."""
    if offset + size > sensor_px:
        fix = f"lower {off_name} to ≤ {max(sensor_px - size, 0)}"
        if sensor_px - offset >= 1:
            fix += f" or {size_name} to ≤ {sensor_px - offset}"
        raise UnsupportedSetting(f"the region {off_name}={offset}, {size_name}={size} ends at {offset + size}, past the "
                                 f"sensor's edge ({sensor_px} px {extent}): {fix}")


def list_cameras() -> list[dict[str, Any]]:
    Aravis.update_device_list()
    return [{"id": Aravis.get_device_id(i), "model": Aravis.get_device_model(i),
             "vendor": Aravis.get_device_vendor(i), "protocol": Aravis.get_device_protocol(i),
             "address": Aravis.get_device_address(i)} for i in range(Aravis.get_n_devices())]


def frame_id_gap(last: int, cur: int) -> int:
    """Frames missing between two frame ids. GigE Vision block ids are 16-bit and skip 0."""
    if cur > last:
        return cur - last - 1
    if last <= 0xFFFF:
        return (cur + 0xFFFF - last) % 0xFFFF - 1 if cur != last else 0
    return 0  # a 64-bit id going backwards: the camera restarted its counter


class AravisCamera(DriverBase):
    """A GenICam camera by Aravis device id (``aravis-tools``: ``arv-tool-0.8`` lists them).

    Parameters
    ----------
    ident : str, optional
        Device id, e.g. ``Fake_1`` (in-process fake) or ``Aravis-Fake-GV01``; default: first found.
    n_buffers : int
        Buffers in the pool (more absorbs host hiccups at high frame rates).
    packet_size : int, optional
        GigE packet size; default: negotiate (1400 on loopback, where jumbo frames don't exist).
    stall_limit_s : float
        This long without a good frame ends the burst as a disconnect (at least two frame periods
        or exposures: a slow camera is not a lost one).
    trigger_wait_s : float, optional
        A camera triggered by a line (TriggerMode=On, TriggerSource not Software) is waited for this long
        without a frame (0: without limit), probed every ``stall_limit_s`` meanwhile (gone: a lost camera);
        default ``stall_limit_s``. Also our setting ``trigger_wait_s`` (``sssi config set trigger_wait_s=0``).
    """

    name = "aravis"
    # A GigE camera that does not answer is found out within probe_tries × probe_timeout_s (≤ 1 s): a
    # few seconds before a user gives up, and two lost datagrams on a busy network are not a dead camera.
    probe_timeout_s = 0.3
    probe_tries = 3

    def __init__(self, ident: str | None = None, n_buffers: int = 64, packet_size: int | None = None,
                 stall_limit_s: float = 5.0, trigger_wait_s: float | None = None):
        super().__init__()
        self.ident = ident
        self.n_buffers = n_buffers
        self.packet_size = packet_size
        self.stall_limit_s = stall_limit_s
        self.trigger_wait_s = stall_limit_s if trigger_wait_s is None else trigger_wait_s
        self._waiting_on: str | None = None  # the line trigger a running burst waits on (status: waiting_for)
        self.cam = None
        self._identity: dict[str, str] = {}  # read at open: at write time the camera may be gone
        self.last_stream_stats: dict[str, int] = {}
        self._silent = False  # a GigE camera that did not answer the last probe
        # What was set through this driver, in the order set (name -> (ours/native, value)): a camera
        # re-opened after it restarted has its defaults again, so these are set again at open.
        self._applied: dict[str, tuple[str, Any]] = {}

    def open(self) -> None:
        if self.ident is None or self.ident.startswith("Fake"):
            Aravis.enable_interface("Fake")
        if self._ident_is_address() and not gvcp_answers(self.ident, self.probe_timeout_s, self.probe_tries):
            # Aravis would take 2-4 s to say "Can't connect to device at address"
            raise CameraError(f"GigE camera at {self.ident} does not answer: {_CHECK_CAMERA}")
        try:
            self.cam = Aravis.Camera.new(self.ident)
        except Exception as e:  # GLib.Error
            seen = ", ".join(c["id"] for c in list_cameras()) or "none"
            raise CameraError(f"cannot open Aravis camera {self.ident or '(first)'}: {e}; cameras seen: {seen}; "
                              f"for a GigE camera, {_CHECK_CAMERA}") from None
        if self.cam.is_gv_device() and not self.cam.get_device().is_controller():
            # Aravis opens it read-only then, and every write times out (GigE Vision allows one controller).
            # Letting go of it takes Aravis seconds more (it tries to leave control): not on this thread,
            # or a daemon's reply to the command that opened it comes after the client gave up.
            denied, self.cam = [self.cam], None
            threading.Thread(target=denied.clear, name="sssi-aravis-release", daemon=True).start()
            raise CameraError(f"another program controls GigE camera {self.ident or '(first)'} (another sssi daemon, "
                              "arv-viewer-0.8, a vendor tool); stop it, or use the camera from that program")
        if self.cam.is_gv_device():
            if self.packet_size or self._is_loopback():
                self.cam.gv_set_packet_size(self.packet_size or 1400)
            else:
                try:
                    self.cam.gv_auto_packet_size()
                except Exception:
                    pass
            # The packet socket needs CAP_NET_RAW and a real interface; plain sockets work everywhere.
            self.cam.gv_set_stream_options(Aravis.GvStreamOption.PACKET_SOCKET_DISABLED)
        try:
            self._identity = {k: v for k, v in (("make", self.cam.get_vendor_name()),
                                                ("model", self.cam.get_model_name())) if v}
        except Exception:  # GLib.Error: a camera without the features; the result then says nothing of it
            self._identity = {}
        super().open()

    def _restore_settings(self) -> None:
        """Set again what was set before this camera was last closed (none at the first open)."""
        applied, self._applied = self._applied, {}
        failed = []
        # The camera as it was, not a setting of the user's or of a block: a put-back still pending (the
        # camera's own, which a lost burst could not set) is kept, to be made after, not voided by it.
        kept = set(self._touched), dict(self._pending), dict(self._not_put_back)
        try:
            for name, (kind, value) in applied.items():
                try:
                    self.configure(**{name: value}) if kind == "ours" else self.configure_native({name: value})
                except CameraError as e:
                    failed.append(f"{name}={value} ({e})")
        finally:
            self._touched, self._pending, self._not_put_back = kept
        if applied:
            log.warning("camera %s re-opened with the settings set before: %s%s", self.ident or "(first)",
                        ", ".join(f"{k}={v}" for k, (_, v) in applied.items()),
                        f"; NOT restored, set them again (`sssi config set`): {'; '.join(failed)}" if failed else "")

    def _ident_is_address(self) -> bool:
        try:
            ipaddress.IPv4Address(self.ident or "")
            return True
        except ValueError:
            return False

    def _gvcp_answers(self) -> bool:
        try:
            local = self.cam.get_device().get_interface_address().get_address().to_string()
        except Exception:
            local = None
        return gvcp_answers(self._address(), self.probe_timeout_s, self.probe_tries, local)

    def _still_there(self) -> bool:
        """The camera is still there: a GigE one answers the probe (others: no probe, taken as there)."""
        return not self.cam.is_gv_device() or self._gvcp_answers()

    def _address(self) -> str:
        try:
            return self.cam.get_device().get_device_address().get_address().to_string()  # without its :port
        except Exception:
            return "?"

    def _require_answering(self) -> None:
        """A GigE camera that went away (power, cable, network) is said at once, at its address, instead of
        after Aravis's 2.5 s of retries for each register read."""
        if self.cam is not None and self.cam.is_gv_device() and not self._gvcp_answers():
            self._silent = True
            raise CameraDisconnected(f"GigE camera {self.ident or '(first)'} at {self._address()} does not answer: "
                                     f"{_CHECK_CAMERA}")

    def _regain_control(self) -> None:
        """A GigE camera that restarted (power cycle, its process killed) no longer takes our commands
        ("Controller privilege required"; Aravis's heartbeat notices within a second): open it again."""
        self._require_answering()
        if self.cam is not None and self.cam.is_gv_device() and not self.cam.get_device().is_controller():
            log.warning("lost control of camera %s (it restarted?): opening it again", self.ident or "(first)")
            applied = self._applied
            self.close()
            self._applied = applied
            self.open()

    def _snapshot(self, names) -> dict[str, Any]:
        """As the base's, of a camera taken back first if it restarted: read before, it would be the restarted
        camera's defaults, put back after the burst over what the user had set (set again as it is taken back)."""
        self._regain_control()
        return super()._snapshot(names)

    def _is_loopback(self) -> bool:
        return self._address().startswith("127.")

    def close(self) -> None:
        if self._silent and self.cam is not None:
            # Letting go of a GigE camera that does not answer costs Aravis 5 s of retries (leaving
            # control): not on this thread, where the exposure's end would wait for it.
            threading.Thread(target=_release, args=([self.cam],), name="sssi-aravis-release", daemon=True).start()
        self.cam = None  # GObject refcounting closes the device
        self._silent = False
        super().close()

    # ------------------------------------------------------------------ settings
    def identity(self) -> dict[str, str]:
        return dict(self._identity)

    def settings(self) -> dict[str, SettingInfo]:
        self._require_open()
        self._require_answering()
        c = self.cam
        out: dict[str, SettingInfo] = {}
        try:
            lo, hi = c.get_exposure_time_bounds()
            out["exposure_s"] = SettingInfo("exposure_s", "float", c.get_exposure_time() / 1e6, lo / 1e6, hi / 1e6)
        except Exception:
            pass
        try:
            lo, hi = c.get_gain_bounds()
            out["gain_db"] = SettingInfo("gain_db", "float", c.get_gain(), lo, hi)
        except Exception:
            pass
        try:
            lo, hi = c.get_frame_rate_bounds()
            fr = c.get_frame_rate()
            out["interval_s"] = SettingInfo("interval_s", "float", 1.0 / fr if fr else None, 1.0 / hi, 1.0 / lo)
        except Exception:
            pass
        fmts = [f for f in c.dup_available_pixel_formats_as_strings() if f in PIXEL_FORMATS]
        out["pixel_format"] = SettingInfo("pixel_format", "choice", c.get_pixel_format_as_string(), choices=fmts)
        # the driver's, not the camera's: how long a line-triggered burst waits (0: without limit)
        out["trigger_wait_s"] = SettingInfo("trigger_wait_s", "float", self.trigger_wait_s, 0.0, _WEEK_S)
        x, y, w, h = c.get_region()
        wmin, wmax = c.get_width_bounds()
        hmin, hmax = c.get_height_bounds()
        out["width"] = SettingInfo("width", "int", w, wmin, wmax)
        out["height"] = SettingInfo("height", "int", h, hmin, hmax)
        out["offset_x"] = SettingInfo("offset_x", "int", x, 0, wmax - 1)
        out["offset_y"] = SettingInfo("offset_y", "int", y, 0, hmax - 1)
        return out

    def configure(self, **values: Any) -> None:
        self._require_open()
        self._regain_control()
        self.check_settings(values)
        c = self.cam
        if {"width", "height", "offset_x", "offset_y"} & set(values):  # the region as it would be, before any is set
            x, y, w, h = c.get_region()
            sensor = self._sensor_px()
            if sensor is not None:
                check_roi_fits(values.get("offset_x", x), values.get("width", w), sensor[0], "offset_x", "width", "wide")
                check_roi_fits(values.get("offset_y", y), values.get("height", h), sensor[1], "offset_y", "height", "high")
        if {"exposure_s", "interval_s"} & set(values):  # judged together, before either is set
            check_exposure_fits(values.get("exposure_s", c.get_exposure_time() / 1e6),
                                values.get("interval_s", 1.0 / c.get_frame_rate()))
        self._note_set(values)  # refused above: nothing set, nothing to note
        try:
            if "pixel_format" in values:
                c.set_pixel_format_from_string(values["pixel_format"])
            if {"width", "height", "offset_x", "offset_y"} & set(values):
                x, y, w, h = c.get_region()
                c.set_region(values.get("offset_x", x), values.get("offset_y", y), values.get("width", w),
                             values.get("height", h))
            if "exposure_s" in values:
                c.set_exposure_time(values["exposure_s"] * 1e6)  # GenICam ExposureTime is in microseconds
            if "gain_db" in values:
                c.set_gain(values["gain_db"])
            if "interval_s" in values:
                c.set_frame_rate(1.0 / values["interval_s"])
            if "trigger_wait_s" in values:
                self.trigger_wait_s = float(values["trigger_wait_s"])
        except Exception as e:  # GLib.Error from the GenICam node
            raise UnsupportedSetting(f"camera refused {values}: {e}") from None
        for name, value in values.items():
            self._applied.pop(name, None)  # to the end: the order set is the order restored
            self._applied[name] = ("ours", value)

    def _sensor_px(self) -> tuple[int, int] | None:
        """The sensor's size in the pixels Width and OffsetX count (binned), or None if it does not say."""
        try:
            sw, sh = self.cam.get_sensor_size()
            bx, by = self.cam.get_binning() if self.cam.is_binning_available() else (1, 1)
        except Exception:  # GLib.Error: a camera without SensorWidth or binning features
            return None
        return (sw // max(bx, 1), sh // max(by, 1)) if sw > 0 and sh > 0 else None

    # ------------------------------------------------------------------ the camera's own features
    native_kind = "GenICam feature"

    def _features(self) -> dict[str, Any]:
        """Every feature node under the GenICam tree's Root category, by name (``arv-tool-0.8 features``)."""
        g = self.cam.get_device().get_genicam()
        found: dict[str, Any] = {}
        stack = ["Root"]
        while stack:
            node = g.get_node(stack.pop())
            if node is None:
                continue
            if isinstance(node, Aravis.GcCategory):
                stack.extend(reversed(node.get_features()))
            elif not isinstance(node, Aravis.GcCommand):
                found.setdefault(node.get_name(), node)
        for name in self._uncategorised_names():
            node = g.get_node(name)
            if node is not None and not isinstance(node, (Aravis.GcCategory, Aravis.GcCommand)):
                found.setdefault(name, node)
        return found

    def _uncategorised_names(self) -> list[str]:
        """Standard features the XML declares but no category lists (Aravis's Fake: GainRaw, GainAuto,
        AcquisitionFrameRate), which ``arv-tool-0.8 control`` sets by name and Aravis itself uses. Its
        Custom nodes (registers, converters, the integers behind a feature) stay out. Read once a session."""
        if getattr(self, "_xml_names_for", None) is not self.cam:
            import xml.etree.ElementTree as ET

            names = []
            try:
                root = ET.fromstring(self.cam.get_device().get_genicam_xml()[0].encode())
                for el in root.iter():
                    tag = el.tag.rpartition("}")[2]
                    if (tag in ("Integer", "Float", "Enumeration", "Boolean", "String")
                            and el.get("NameSpace") != "Custom" and el.get("Name")):
                        names.append(el.get("Name"))
            except Exception:  # an XML Aravis reads but ElementTree does not: the category tree alone
                names = []
            self._xml_names, self._xml_names_for = names, self.cam
        return self._xml_names

    @staticmethod
    def _feature_info(name: str, node) -> SettingInfo | None:
        try:
            if not node.is_available():
                return None
            ro = node.get_actual_access_mode() != Aravis.GcAccessMode.RW
            if isinstance(node, Aravis.GcEnumeration):
                return SettingInfo(name, "choice", node.get_string_value(), choices=list(node.dup_available_string_values()),
                                   readonly=ro)
            if isinstance(node, Aravis.GcBoolean):
                return SettingInfo(name, "bool", bool(node.get_value()), readonly=ro)
            if isinstance(node, Aravis.GcFloat):
                return SettingInfo(name, "float", node.get_value(), node.get_min(), node.get_max(), readonly=ro)
            if isinstance(node, Aravis.GcInteger):
                return SettingInfo(name, "int", node.get_value(), node.get_min(), node.get_max(), readonly=ro)
            return SettingInfo(name, "str", node.get_value_as_string(), readonly=ro)
        except Exception:  # GLib.Error: a node that can't be read now
            return None

    def native_settings(self) -> dict[str, SettingInfo]:
        self._require_open()
        self._require_answering()
        out = {}
        for name, node in self._features().items():
            info = self._feature_info(name, node)
            if info is not None:
                out[name] = info
        return out

    def check_native(self, values: dict[str, Any]) -> None:
        """Refuse, before anything is set, a feature this camera lacks or cannot write now, or a value
        outside its range or enumeration (the daemon checks ours and these before setting either)."""
        self._require_open()
        self._regain_control()
        self._plan_native(values)

    def _plan_native(self, values: dict[str, Any]) -> list[tuple[str, Any, str]]:
        """(name, node, text) for each of ``values``, every one checked before any is set; an exposure
        and a frame rate given together are judged against each other, not against the camera's."""
        feats = self._features()
        steps, numbers = [], {}
        for name, v in values.items():
            node = feats.get(name) or feats.get(name + "Abs")
            if node is None:
                raise UnsupportedSetting(f"camera {self.ident or ''} has no GenICam feature {name!r}; its features "
                                         f"are: {names_hint(name, feats)}")
            info = self._feature_info(node.get_name(), node)
            if info is None:
                raise UnsupportedSetting(f"{name} is not available on this camera now")
            if info.readonly:
                raise UnsupportedSetting(f"{name} is read-only on this camera")
            text = str(v).strip()
            if info.kind == "choice" and text not in info.choices:
                raise UnsupportedSetting(f"{name}={text!r} is not offered; choose one of: {', '.join(info.choices)}")
            if info.kind in ("int", "float"):
                try:
                    x = float(text)
                except ValueError:
                    # GenICam's own units (SFNC: ExposureTime in microseconds); ours take the notation.
                    unit, ours = _FEATURE_UNITS.get(node.get_name().removesuffix("Abs"), ("", ""))
                    raise UnsupportedSetting(f"{name} takes a number{unit} from {info.min:g} to {info.max:g}, "
                                             f"got {text!r}{ours.format(text=text)}") from None
                if not info.min <= x <= info.max:
                    raise UnsupportedSetting(f"{name}={text} is out of range: {info.min:g} to {info.max:g}")
                numbers[node.get_name().removesuffix("Abs")] = x
            steps.append((name, node, text))
        exposure_us = numbers.get("ExposureTime", self.cam.get_exposure_time())  # SFNC: microseconds
        rate = numbers.get("AcquisitionFrameRate", self.cam.get_frame_rate())
        if {"ExposureTime", "AcquisitionFrameRate"} & set(numbers) and exposure_us > 0 and rate > 0:
            check_exposure_fits(exposure_us / 1e6, 1.0 / rate)
        return steps

    def configure_native(self, values: dict[str, Any]) -> None:
        """Set GenICam features by name, values as ``arv-tool-0.8 control Name=Value`` takes them
        (``ExposureTime=10000`` in microseconds; ``ExposureTime`` falls back to ``ExposureTimeAbs``
        on cameras of the older naming, as Aravis itself does); none is set unless all are taken."""
        self._require_open()
        self._regain_control()
        for name, node, text in self._plan_native(values):
            try:
                node.set_value_from_string(text)
            except Exception as e:  # GLib.Error
                raise UnsupportedSetting(f"camera refused {name}={text}: {e}") from None
            self._applied.pop(name, None)
            self._applied[name] = ("native", text)
            if ours := _OURS_BY_FEATURE.get(node.get_name().removesuffix("Abs")):
                self._void_put_back([ours])

    def _count_drops(self, gap: int, failed: list[str]) -> None:
        """``gap`` frames never arrived whole; name the ones whose buffer said why."""
        gap = max(gap, len(failed))
        for reason in failed:
            self.stats.drop(reason)
        if gap > len(failed):
            self.stats.drop("frame_id_gap", gap - len(failed))

    # ------------------------------------------------------------------ the burst (DriverBase.frames runs it)
    def _begin_burst(self) -> float:
        self._regain_control()  # when no setting was written for this burst (nothing asked)
        c = self.cam
        fmt_name = c.get_pixel_format_as_string()
        if fmt_name not in PIXEL_FORMATS:
            raise UnsupportedSetting(f"pixel format {fmt_name} is not handled; use one of {sorted(PIXEL_FORMATS)}")
        self._layout = PIXEL_FORMATS[fmt_name]
        self._packed = fmt_name if fmt_name in PACKED else None
        self._pixel_format = PixelFormat(*self._layout[:2])
        self._exposure_s = c.get_exposure_time() / 1e6
        period_s = 1.0 / c.get_frame_rate()
        check_exposure_fits(self._exposure_s, period_s)  # set by the camera's own name (ExposureTime) too
        self._trigger = self._trigger_source()
        self._sw_trigger = self._trigger == "Software"
        self._last_id: int | None = None
        self._failed: list[str] = []  # buffers that came incomplete since the last good one
        self._short: tuple[int, ...] | None = None  # the last too short since the last good: bytes, needed, w, h
        self._fmt_name = fmt_name
        dev = c.get_device()
        self._temp_feature = next((n for n in _TEMPERATURE_FEATURES if dev.is_feature_available(n)), None)
        self._temp_c, self._temp_read_at = self._read_temperature(), time.monotonic()
        return period_s

    def _read_temperature(self) -> float | None:
        """The sensor's temperature in °C as the camera says it now (FITS CCD-TEMP), or None: no such feature,
        or it could not be read (a frame without it rather than a burst ended for it)."""
        if self._temp_feature is None:
            return None
        try:
            return float(self.cam.get_device().get_float_feature_value(self._temp_feature))
        except Exception:  # GLib.Error
            return None

    def _trigger_source(self) -> str | None:
        """The source frames start on when TriggerMode=On (as the user set it), else None (free-running).
        ``Software``: the driver sends TriggerSoftware once a frame, or the camera would send none."""
        dev = self.cam.get_device()
        selected = None
        try:
            if dev.is_feature_available("TriggerSelector"):
                selected = dev.get_string_feature_value("TriggerSelector")
                dev.set_string_feature_value("TriggerSelector", "FrameStart")  # the trigger read below
            if dev.get_string_feature_value("TriggerMode") != "On":
                return None
            return dev.get_string_feature_value("TriggerSource")
        except Exception:  # GLib.Error: a camera without triggers
            return None
        finally:
            if selected not in (None, "FrameStart"):  # the selector as the user left it
                try:
                    dev.set_string_feature_value("TriggerSelector", selected)
                except Exception:
                    pass

    def _no_usable_frame(self, limit_s: float) -> str:
        """Why buffers came for ``limit_s`` but no frame: too short for the pixel format, or incomplete."""
        who = self.ident or "the camera"
        if self._short is not None:
            got, need, w, h = self._short
            return (f"no usable frame from {who} for {limit_s:.1f} s, though frames came: they have {got} bytes where "
                    f"{w}x{h} {self._fmt_name} takes {need} bytes, so the camera does not send what its pixel format "
                    "says; set another pixel_format (`sssi config list` offers them)")
        reasons = ", ".join(sorted(set(self._failed))) or "unusable"
        return (f"no complete frame from {who} for {limit_s:.1f} s, though frames came ({reasons}): a GigE camera's "
                "packets lost on the way (a packet size over the network's MTU, a link too slow for the frame rate); "
                "lower the frame rate or the region (width, height)")

    def waiting_for(self) -> dict[str, Any] | None:
        """What a running burst waits for (status): its line trigger once no frame came for a second, with the
        wait so far and its limit (None: without limit); else None. Read from any thread."""
        source, waited_s = self._waiting_on, time.monotonic() - getattr(self, "_last_frame_at", 0.0)
        if source is None or waited_s < 1.0:
            return None
        return {"trigger_source": source, "waited_s": round(waited_s, 1), "limit_s": self.trigger_wait_s or None}

    def frame_wait_s(self, limit_s: float) -> float:
        """The exposure's no-frame limit, ``limit_s``, during a line-triggered burst: past the driver's own trigger
        wait (which says what it waited for), or without limit as the user asked."""
        if self._waiting_on is None:
            return limit_s
        return max(limit_s, self.trigger_wait_s + 2 * self.stall_limit_s) if self.trigger_wait_s else float("inf")

    def _create_stream(self):
        """A stream with the pool of buffers pushed to it."""
        c = self.cam
        stream = c.create_stream(None, None)
        if stream is None:
            raise CameraError("could not create a stream; is another program streaming from this camera?")
        payload = c.get_payload()
        if c.is_gv_device():
            # At least 1 MiB, else one payload (Aravis's AUTO): the kernel charges each datagram far more
            # than its bytes, so a small ROI's (64x48: 3 KB) buffer overflowed and most frames came as
            # missing-packets. (The kernel caps it at net.core.rmem_max.)
            stream.set_property("socket-buffer", Aravis.GvStreamSocketBuffer.FIXED)
            stream.set_property("socket-buffer-size", max(payload, 1 << 20))
        for _ in range(self.n_buffers):
            stream.push_buffer(Aravis.Buffer.new_allocate(payload))
        return stream

    @contextmanager
    def _popped(self, stream, wait_s: float | None = None) -> Iterator[Any]:
        """The next filled buffer (None if none came within ``wait_s``, at most one wait slice), pushed
        back to the stream on exit however the block ends."""
        wait_s = self.wait_slice_s if wait_s is None else min(max(wait_s, 0.0), self.wait_slice_s)
        buf = stream.timeout_pop_buffer(max(int(wait_s * 1e6), 1))
        try:
            yield buf
        finally:
            if buf is not None:
                stream.push_buffer(buf)

    def _raw_frames(self, burst: Burst) -> Iterator[Any]:
        c = self.cam
        stream = self._create_stream()
        self._last_frame_at = time.monotonic()
        c.start_acquisition()
        gone = False
        limit_s = no_frame_limit_s(self.stall_limit_s, burst.period_s, self._exposure_s)  # a slow camera is not lost
        next_trigger_at = time.monotonic() if self._sw_trigger else None
        self._waiting_on = self._trigger if self._trigger is not None and not self._sw_trigger else None
        probed_at = time.monotonic()
        try:
            while not self.interrupted:
                if next_trigger_at is not None and time.monotonic() >= next_trigger_at:
                    # Host-timed, one frame period apart whether or not the last frame came (a lost one
                    # is a frame-id gap, counted); the camera's timestamps still date each frame.
                    try:
                        c.software_trigger()
                    except Exception as e:  # GLib.Error
                        gone = True  # (no AcquisitionStop for a camera gone: seconds more of retries)
                        self._require_answering()  # a camera gone is a lost camera, not a refusal
                        gone = False
                        raise CameraError(f"camera {self.ident or ''} refused TriggerSoftware: {e}; set "
                                          "TriggerMode=Off for free-running frames") from None
                    next_trigger_at = max(next_trigger_at + burst.period_s, time.monotonic() - burst.period_s)
                wait_s = None if next_trigger_at is None else next_trigger_at - time.monotonic()
                with self._popped(stream, wait_s) as buf:
                    if buf is not None:
                        yield buf
                        if time.monotonic() - self._last_frame_at > limit_s:  # frames come, none of them usable
                            raise CameraError(self._no_usable_frame(limit_s))
                    elif self._waiting_on is not None:
                        # Waiting as told, for a line (or an action): as long as the user said, the camera
                        # probed meanwhile (one that went away is a lost camera, not a trigger not fired).
                        quiet_s, now = time.monotonic() - self._last_frame_at, time.monotonic()
                        waited_out = self.trigger_wait_s and quiet_s > max(self.trigger_wait_s, 2 * self._exposure_s)
                        if waited_out or (quiet_s > limit_s and now - probed_at >= limit_s):
                            probed_at = now
                            if not self._still_there():
                                self._silent = gone = True  # (let go of on a thread of its own: close)
                                raise CameraDisconnected(f"no frame from {self.ident or 'the camera'} for "
                                                         f"{quiet_s:.1f} s, and it does not answer; cable or "
                                                         "network down?")
                        if waited_out:
                            raise CameraError(f"no frame from {self.ident or 'the camera'} for {quiet_s:.1f} s: it "
                                              f"waits for a trigger on {self._trigger} (TriggerMode=On); fire it, "
                                              f"wait longer (trigger_wait_s={self.trigger_wait_s:g} now; 0: without "
                                              "limit), or set TriggerMode=Off for free-running frames "
                                              "(TriggerSource=Software: the driver triggers each frame)")
                    elif time.monotonic() - self._last_frame_at > limit_s:
                        gone = True
                        raise CameraDisconnected(f"no frame from {self.ident or 'the camera'} for "
                                                 f"{limit_s:.1f} s; cable or network down?")
        finally:
            self._waiting_on = None
            self._count_drops(len(self._failed), self._failed)  # failures after the last good frame
            try:
                # A camera that is gone would not answer AcquisitionStop: a GigE one costs 2.9 s of
                # retries, before the exposure learns that its camera is lost. (A camera that comes back
                # is taken back at the next burst: _regain_control.)
                if not gone:
                    c.stop_acquisition()
            except Exception:
                pass
            try:
                self.last_stream_stats = {stream.get_info_name(i): int(stream.get_info_uint64(i))
                                          for i in range(stream.get_n_infos())}
            except Exception:
                self.last_stream_stats = {}
            # Frames the camera had but no free buffer could take (we were too slow): these are
            # ours to count too, even when the camera's frame ids don't show the gap.
            # (GigE counts underruns per packet, and its block ids already show the gap.)
            under = 0 if c.is_gv_device() else self.last_stream_stats.get("n_underruns", 0)
            if under:
                self.stats.drop("stream_underrun", under)

    def _to_frame(self, buf) -> Frame | None:
        status = buf.get_status()
        if status != Aravis.BufferStatus.SUCCESS:
            # Its frame id may be garbage; the gap at the next good frame counts it.
            self._failed.append(getattr(status, "value_nick", str(status)))
            return None
        fid = buf.get_frame_id()
        if self._last_id is not None:
            self._count_drops(frame_id_gap(self._last_id, fid), self._failed)
        self._failed = []
        self._last_id = fid
        _, _, dtype, ch = self._layout
        w, h = buf.get_image_width(), buf.get_image_height()
        data = buf.get_data()  # a copy: the buffer can go back to the pool
        need = packed_size(self._packed, w * h) if self._packed else w * h * ch * np.dtype(dtype).itemsize
        if len(data) < need:
            self.stats.drop("size_mismatch")
            self._short = (len(data), need, w, h)
            return None
        self._short = None
        arr = unpack(data, self._packed, w * h) if self._packed else np.frombuffer(data, dtype, count=w * h * ch)
        ts = buf.get_timestamp()
        self._last_frame_at = time.monotonic()
        if self._temp_feature and self._last_frame_at - self._temp_read_at >= _TEMPERATURE_EVERY_S:
            self._temp_c, self._temp_read_at = self._read_temperature(), self._last_frame_at
        return Frame(pixels=arr.reshape((h, w, ch) if ch > 1 else (h, w)), seq=0, t_start_s=ts / 1e9,
                     exposure_s=self._exposure_s, pixel_format=self._pixel_format, encoding=Encoding.LINEAR,
                     metadata={"frame_id": fid, "camera_timestamp_ns": ts,
                               "system_timestamp_ns": buf.get_system_timestamp(),
                               **({"trigger": "software"} if self._sw_trigger else {}),
                               **({"camera_meta": {"ccd_temp_c": self._temp_c}} if self._temp_c is not None else {})})
