"""UVC and other V4L2 cameras, through linuxpy.

Two layers, as in linuxpy itself: linuxpy's function layer (``set_format``,
``request_and_query_buffers``, ``dequeue_buffer`` ...) sends every request through one
function, ``linuxpy.video.device.ioctl``; this module adds the device layer on top
(settings in our words, mmap streaming with each buffer queued back in a ``with`` block,
decoding, drop counting). The tests replace that one function (and ``select`` for the
device) with a fake device (``tests/fake_v4l2.py``), because these machines have no
/dev/video and cannot load vivid or v4l2loopback.
"""
from __future__ import annotations

import errno
import os
import select
import time
from contextlib import contextmanager
from typing import Any, Iterator

import cv2
import numpy as np

try:
    import linuxpy.video.device as lvd
    from linuxpy.video import raw
except ImportError as e:  # pragma: no cover
    from ..install import extra_install

    raise ImportError(f"the v4l2 driver needs linuxpy: {extra_install('v4l2')}") from e

from ..frames import Encoding, Frame, Layout, PixelFormat
from .frame_period import check_exposure_fits
from .base import Burst, CameraDisconnected, CameraError, DriverBase, SettingInfo, UnsupportedSetting, no_frame_limit_s

CAPTURE = raw.BufType.VIDEO_CAPTURE
MMAP = raw.Memory.MMAP

# fourcc -> (our layout, bits, encoding); decoding is in _decode.
FORMATS: dict[str, tuple[Layout, int, Encoding]] = {
    "GREY": (Layout.MONO, 8, Encoding.LINEAR),
    "Y16 ": (Layout.MONO, 16, Encoding.LINEAR),
    "YUYV": (Layout.RGB, 8, Encoding.SRGB),  # webcams deliver display-encoded YUV
    "MJPG": (Layout.RGB, 8, Encoding.SRGB),
    "BGR3": (Layout.RGB, 8, Encoding.SRGB),
    "RGB3": (Layout.RGB, 8, Encoding.SRGB),
    "BA81": (Layout.BAYER_BGGR, 8, Encoding.LINEAR),
    "GBRG": (Layout.BAYER_GBRG, 8, Encoding.LINEAR),
    "GRBG": (Layout.BAYER_GRBG, 8, Encoding.LINEAR),
    "RGGB": (Layout.BAYER_RGGB, 8, Encoding.LINEAR),
}
CID_EXPOSURE_AUTO = raw.ControlID.EXPOSURE_AUTO
CID_EXPOSURE_ABSOLUTE = raw.ControlID.EXPOSURE_ABSOLUTE  # units of 100 us
CID_GAIN = raw.ControlID.GAIN
EXPOSURE_MANUAL = 1


def fourcc_str(code: int) -> str:
    return "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4))


def fourcc(s: str) -> int:
    return raw.v4l2_fourcc(*s)


def list_cameras() -> list[dict[str, Any]]:
    out = []
    for p in sorted(os.listdir("/dev")) if os.path.isdir("/dev") else []:
        if p.startswith("video"):
            out.append({"id": f"/dev/{p}", "model": "V4L2 device"})
    return out


class V4L2Camera(DriverBase):
    """A V4L2 capture device (``/dev/videoN``), streamed with mmap buffers.

    Parameters
    ----------
    path : str
        Device node.
    n_buffers : int
        Driver buffers to request.
    pixel_format : str
        fourcc to ask for (GREY, Y16, YUYV, MJPG, BGR3, RGB3, BA81/GBRG/GRBG/RGGB).
    timeout_s : float
        No frame for this long (and two frame periods or exposures) ends the burst as a disconnect.
    """

    name = "v4l2"

    def __init__(self, path: str = "/dev/video0", n_buffers: int = 8, pixel_format: str = "GREY",
                 width: int = 640, height: int = 480, timeout_s: float = 2.0):
        super().__init__()
        self.path = path
        self.n_buffers = n_buffers
        self.want = {"pixel_format": pixel_format, "width": width, "height": height}
        self.timeout_s = timeout_s
        self.fd: int | None = None
        self.fmt: raw.v4l2_format | None = None
        self.controls: dict[int, raw.v4l2_query_ext_ctrl] = {}
        self.card = ""  # the device's own name (VIDIOC_QUERYCAP), once open
        self._maps: list = []  # the burst's mmapped buffers, by index

    # ------------------------------------------------------------------ open/close
    def open(self) -> None:
        try:
            self.fd = os.open(self.path, os.O_RDWR | os.O_NONBLOCK)
        except FileNotFoundError:
            raise CameraError(f"{self.path} does not exist; is the camera plugged in (ls /dev/video*)?") from None
        except PermissionError:
            raise CameraError(f"no permission to open {self.path}; add the user to the 'video' group") from None
        try:
            caps = lvd.read_capabilities(self.fd)
            dev_caps = caps.device_caps or caps.capabilities
            if not dev_caps & raw.Capability.VIDEO_CAPTURE or not dev_caps & raw.Capability.STREAMING:
                raise CameraError(f"{self.path} ({caps.card.decode(errors='replace')}) is not a streaming capture "
                                  "device; try another /dev/videoN (UVC cameras expose a metadata node too)")
            self.card = caps.card.decode(errors="replace")
            self.controls = {cid: q for cid in (CID_EXPOSURE_AUTO, CID_EXPOSURE_ABSOLUTE, CID_GAIN)
                             if (q := self._query_control(cid)) is not None}
            try:
                self._set_format(**self.want)
            except OSError as e:
                if e.errno != errno.EBUSY:
                    raise
                raise CameraError(self._busy()) from None
        except BaseException:
            os.close(self.fd)
            self.fd = None
            raise
        super().open()

    def _busy(self) -> str:
        return (f"{self.path} is busy: another program is streaming from it (a video call, OBS, another sssi "
                f"daemon; `fuser {self.path}` names it); close it first")

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
        super().close()

    def _query_control(self, cid: int):
        q = raw.v4l2_query_ext_ctrl()
        q.id = cid
        try:
            lvd.ioctl(self.fd, raw.IOC.QUERY_EXT_CTRL, q)
        except OSError as e:
            if e.errno == errno.EINVAL:
                return None
            raise
        return q

    def formats(self) -> list[str]:
        out = []
        for i in range(64):
            d = raw.v4l2_fmtdesc()
            d.index, d.type = i, CAPTURE
            try:
                lvd.ioctl(self.fd, raw.IOC.ENUM_FMT, d)
            except OSError:
                break
            out.append(fourcc_str(d.pixelformat))
        return out

    def _set_format(self, pixel_format: str, width: int, height: int) -> None:
        pf = pixel_format.ljust(4)
        if pf not in FORMATS:
            raise UnsupportedSetting(f"pixel format {pixel_format!r} not handled; use one of {sorted(FORMATS)}")
        offered = self.formats()
        if offered and pf not in offered:
            raise UnsupportedSetting(f"{self.path} does not offer {pixel_format!r}; it offers {offered}")
        self.fmt = lvd.set_format(self.fd, CAPTURE, width, height, pf)
        got = fourcc_str(self.fmt.fmt.pix.pixelformat)
        if got != pf:
            raise UnsupportedSetting(f"{self.path} gave {got!r} instead of {pixel_format!r}")

    # ------------------------------------------------------------------ settings
    def identity(self) -> dict[str, str]:
        return {"model": self.card} if self.card else {}

    def settings(self) -> dict[str, SettingInfo]:
        self._require_open()
        pix = self.fmt.fmt.pix
        out = {"pixel_format": SettingInfo("pixel_format", "choice", fourcc_str(pix.pixelformat).strip(),
                                           choices=[f.strip() for f in self.formats() if f in FORMATS]),
               "width": SettingInfo("width", "int", pix.width, 16, 16384),
               "height": SettingInfo("height", "int", pix.height, 16, 16384)}
        if CID_EXPOSURE_ABSOLUTE in self.controls:
            q = self.controls[CID_EXPOSURE_ABSOLUTE]
            cur = lvd.get_control(self.fd, CID_EXPOSURE_ABSOLUTE)
            out["exposure_s"] = SettingInfo("exposure_s", "float", cur * 1e-4, q.minimum * 1e-4, q.maximum * 1e-4)
        if CID_GAIN in self.controls:
            q = self.controls[CID_GAIN]
            # V4L2 gain has no unit: the driver's raw value is offered as gain, never as gain_db.
            out["gain"] = SettingInfo("gain", "int", lvd.get_control(self.fd, CID_GAIN), q.minimum, q.maximum)
        try:
            fps = lvd.get_fps(self.fd, CAPTURE)
            out["interval_s"] = SettingInfo("interval_s", "float", float(1 / fps) if fps else None, 1e-4, 10.0)
        except OSError:
            pass
        return out

    def configure(self, **values: Any) -> None:
        self._require_open()
        if "gain_db" in values and CID_GAIN in self.controls:
            q = self.controls[CID_GAIN]
            raise UnsupportedSetting(f"V4L2 gain has no unit, so {self.path} has no gain_db; set gain instead "
                                     f"(the driver's raw value, {q.minimum}..{q.maximum})")
        self.check_settings(values)
        if {"exposure_s", "interval_s"} & set(values):  # judged together, before either is set
            now = self.settings()
            period = values.get("interval_s", now["interval_s"].value if "interval_s" in now else None)
            exposure = values.get("exposure_s", now["exposure_s"].value if "exposure_s" in now else None)
            if period and exposure and (self._manual_exposure() or "exposure_s" in values):
                check_exposure_fits(exposure, period)
        self._note_set([*values, *(["exposure_auto"] if "exposure_s" in values else [])])  # it turns auto off
        try:
            self._apply(values)
        except OSError as e:  # the driver's own refusal (EACCES: inactive in an auto mode; ERANGE: off its step)
            if e.errno in (errno.ENODEV, errno.EIO):
                raise CameraDisconnected(f"{self.path} went away ({os.strerror(e.errno)})") from None
            said = ", ".join(f"{k}={v}" for k, v in values.items())
            raise UnsupportedSetting(f"{self.path} refused {said}: {e.strerror or e}") from None

    def _apply(self, values: dict[str, Any]) -> None:
        """Set checked values on the device (its ioctls may still refuse them: OSError)."""
        if {"pixel_format", "width", "height"} & set(values):
            pix = self.fmt.fmt.pix
            before = (fourcc_str(pix.pixelformat), pix.width, pix.height)
            w, h = values.get("width", pix.width), values.get("height", pix.height)
            self._set_format(values.get("pixel_format", before[0]), w, h)
            got = (self.fmt.fmt.pix.width, self.fmt.fmt.pix.height)
            if got != (w, h):  # the driver picked the nearest size it has
                self._set_format(*before)
                raise UnsupportedSetting(f"{self.path} has no {w}x{h} frames (it gave {got[0]}x{got[1]}, the nearest it "
                                         f"has); ask for width={got[0]} height={got[1]}")
        if "exposure_s" in values:
            auto = lvd.get_control(self.fd, CID_EXPOSURE_AUTO) if CID_EXPOSURE_AUTO in self.controls else None
            if auto is not None and auto != EXPOSURE_MANUAL:
                lvd.set_control(self.fd, CID_EXPOSURE_AUTO, EXPOSURE_MANUAL)
            try:
                lvd.set_control(self.fd, CID_EXPOSURE_ABSOLUTE, int(round(values["exposure_s"] * 1e4)))
            except OSError:
                if auto is not None and auto != EXPOSURE_MANUAL:  # refused: the mode as it was
                    lvd.set_control(self.fd, CID_EXPOSURE_AUTO, auto)
                raise
        if "gain" in values:
            lvd.set_control(self.fd, CID_GAIN, int(values["gain"]))
        if "interval_s" in values:
            try:
                before = lvd.get_fps(self.fd, CAPTURE)
            except OSError:  # a device that can't say its rate: nothing to check against
                before = None
            lvd.set_fps(self.fd, CAPTURE, 1.0 / values["interval_s"])
            want = 1.0 / values["interval_s"]
            got = float(lvd.get_fps(self.fd, CAPTURE)) if before is not None else want
            if abs(got - want) > 0.01 * want:  # the driver picked the nearest rate it has
                lvd.set_fps(self.fd, CAPTURE, before)
                raise UnsupportedSetting(f"{self.path} does not run at {want:g} fps at this size (it gave {got:g} fps, "
                                         f"the nearest it has); ask for fps={got:g}")

    def _snapshot(self, names) -> dict[str, Any]:
        saved = super()._snapshot(names)
        if "exposure_s" in saved and CID_EXPOSURE_AUTO in self.controls:  # the mode setting the exposure turns off
            saved["exposure_auto"] = lvd.get_control(self.fd, CID_EXPOSURE_AUTO)
        return saved

    def _restore(self, values: dict[str, Any]) -> None:
        ours = {k: v for k, v in values.items() if k != "exposure_auto"}
        refused = None
        try:
            super()._restore(ours)
        except CameraDisconnected as e:
            e.not_put_back = getattr(e, "not_put_back", set(ours)) | {"exposure_auto"}
            raise
        except CameraError as e:  # some of ours: the auto exposure is put back all the same
            refused = e
        if "exposure_auto" in values:  # after the exposure, which turns it off
            try:
                lvd.set_control(self.fd, CID_EXPOSURE_AUTO, values["exposure_auto"])
            except OSError as e:
                left = getattr(refused, "not_put_back", set(ours)) if refused else set()
                refused = UnsupportedSetting(f"{self.path} refused exposure_auto={values['exposure_auto']}: "
                                             f"{e.strerror or e}")
                refused.not_put_back = left | {"exposure_auto"}
        if refused is not None:
            raise refused

    # ------------------------------------------------------------------ streaming
    def _decode(self, data: memoryview, nbytes: int) -> np.ndarray | None:
        pix = self.fmt.fmt.pix
        w, h, bpl = pix.width, pix.height, pix.bytesperline or pix.width
        f = fourcc_str(pix.pixelformat)
        buf = np.frombuffer(data, np.uint8, count=nbytes)
        if f == "MJPG":
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        if nbytes < bpl * h:
            return None  # short frame: never passed on
        rows = buf[:bpl * h].reshape(h, bpl)
        if f in ("GREY", "BA81", "GBRG", "GRBG", "RGGB"):
            return rows[:, :w].copy()
        if f == "Y16 ":
            return rows[:, :2 * w].copy().view("<u2").reshape(h, w)
        if f == "YUYV":
            return cv2.cvtColor(rows[:, :2 * w].reshape(h, w, 2), cv2.COLOR_YUV2RGB_YUYV)
        if f == "BGR3":
            return cv2.cvtColor(rows[:, :3 * w].reshape(h, w, 3), cv2.COLOR_BGR2RGB)
        if f == "RGB3":
            return rows[:, :3 * w].reshape(h, w, 3).copy()
        return None

    # ------------------------------------------------------------------ the burst (DriverBase.frames runs it)
    def _begin_burst(self) -> float:
        info = self.settings()
        self._exposure_s = info["exposure_s"].value if "exposure_s" in info else 0.0
        layout, bits, self._encoding = FORMATS[fourcc_str(self.fmt.fmt.pix.pixelformat)]
        self._pixel_format = PixelFormat(layout, bits)
        self._last_seq: int | None = None
        self._usable, self._unusable = False, set()  # the last buffer made a frame; why those since the last did not
        period = info.get("interval_s")
        period_s = period.value if period and period.value else 1 / 30
        if self._exposure_s and self._manual_exposure():  # in an auto mode the device picks one that fits
            check_exposure_fits(self._exposure_s, period_s)
        return period_s

    def _manual_exposure(self) -> bool:
        try:
            return CID_EXPOSURE_AUTO not in self.controls or lvd.get_control(self.fd, CID_EXPOSURE_AUTO) == EXPOSURE_MANUAL
        except OSError:
            return True

    @contextmanager
    def _dequeued(self) -> Iterator[raw.v4l2_buffer | None]:
        """The next filled buffer (None if the driver had none after all), queued back on exit
        however the block ends, as linuxpy's BufferQueue does."""
        try:
            b = lvd.dequeue_buffer(self.fd, CAPTURE, MMAP)
        except OSError as e:
            if e.errno in (errno.ENODEV, errno.EIO):
                raise CameraDisconnected(f"{self.path} went away ({os.strerror(e.errno)})") from None
            # EAGAIN: select said ready but the driver had none after all; EINTR: a signal came in the
            # call (fcntl.ioctl is not retried, unlike select). Either way: wait again.
            if e.errno not in (errno.EAGAIN, errno.EINTR):
                raise
            b = None
        if b is None:
            yield None
            return
        try:
            yield b
        finally:
            try:
                lvd.enqueue_buffer(self.fd, CAPTURE, MMAP, 0, b.index)
            except OSError as e:
                # Gone with the buffer out: nothing to give it back to, and the next wait says so.
                if e.errno not in (errno.ENODEV, errno.EIO):
                    raise

    def _raw_frames(self, burst: Burst) -> Iterator[raw.v4l2_buffer]:
        try:
            bufs = lvd.request_and_query_buffers(self.fd, CAPTURE, MMAP, self.n_buffers)
        except OSError as e:
            if e.errno != errno.EBUSY:
                raise
            raise CameraError(self._busy()) from None
        self._maps = [lvd.mmap_from_buffer(self.fd, b) for b in bufs]
        try:
            for b in bufs:
                lvd.enqueue_buffer(self.fd, CAPTURE, MMAP, 0, b.index)
            lvd.stream_on(self.fd, CAPTURE)
            last_frame_at = time.monotonic()
            limit_s = no_frame_limit_s(self.timeout_s, burst.period_s, self._exposure_s)  # slow is not vanished
            while not self.interrupted:
                # Short waits, so that interrupt() is seen; limit_s without a frame is a disconnect.
                ready, _, _ = select.select([self.fd], [], [], self.wait_slice_s)
                if not ready:
                    if time.monotonic() - last_frame_at > limit_s:
                        raise CameraDisconnected(f"no frame from {self.path} for {limit_s:.1f} s")
                    continue
                with self._dequeued() as b:
                    if b is not None:
                        yield b
                        if self._usable:
                            last_frame_at = time.monotonic()
                        elif time.monotonic() - last_frame_at > limit_s:  # frames come, none of them usable
                            raise CameraError(f"no usable frame from {self.path} for {limit_s:.1f} s, though "
                                              f"frames came ({', '.join(sorted(self._unusable))}) in "
                                              f"{fourcc_str(self.fmt.fmt.pix.pixelformat).strip()}: set another "
                                              "pixel_format (`sssi config list` offers them)")
        finally:
            try:
                lvd.stream_off(self.fd, CAPTURE)
            except OSError:
                pass
            for m in self._maps:
                try:
                    m.close()
                except BufferError:
                    pass  # an error's traceback still holds a view of it: unmapped when that goes
            self._maps = []
            try:
                lvd.free_buffers(self.fd, CAPTURE, MMAP)
            except OSError:
                pass

    def _to_frame(self, b: raw.v4l2_buffer) -> Frame | None:
        if self._last_seq is not None and b.sequence > self._last_seq + 1:
            self.stats.drop("sequence_gap", b.sequence - self._last_seq - 1)
        self._last_seq = b.sequence
        self._usable = False  # until it is decoded (the no-frame limit counts usable frames only)
        if b.flags & raw.BufferFlag.ERROR:
            self.stats.drop("buffer_error")
            self._unusable.add("buffer_error")
            return None
        pixels = self._decode(memoryview(self._maps[b.index]), b.bytesused)
        if pixels is None:
            self.stats.drop("undecodable")
            self._unusable.add("undecodable")
            return None
        self._usable, self._unusable = True, set()
        return Frame(pixels=pixels, seq=0, t_start_s=b.timestamp.secs + b.timestamp.usecs * 1e-6,
                     exposure_s=self._exposure_s, pixel_format=self._pixel_format, encoding=self._encoding,
                     metadata={"sequence": b.sequence, "card": self.card})
