"""A fake V4L2 capture device at the ioctl boundary.

linuxpy sends every request through ``linuxpy.video.device.ioctl``; this fake replaces
that one function for one "device node" (a regular file, so that mmap works) and
answers like a driver would: capabilities, formats, controls, REQBUFS/QUERYBUF/QBUF/
DQBUF/STREAMON/STREAMOFF, frames written into the mmapped buffers with sequence
numbers and timestamps. ``select`` on the node is answered like a driver's poll too: readable
only when a frame is ready (a regular file would always be). Faults: skipped sequence
numbers, a device that goes away, a camera that stops delivering, a DQBUF that fails once (EINTR), a device
with only some frame sizes and rates (the nearest is picked), frames paced in real time.
This stands in for vivid/v4l2loopback, which need kernel modules these machines lack.
"""
from __future__ import annotations

import errno
import mmap
import os
import select
import time
from pathlib import Path
from typing import Callable

import numpy as np

import linuxpy.video.device as lvd
from linuxpy.video import raw

PAGE = mmap.PAGESIZE


def _fourcc_str(code: int) -> str:
    return "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4))


BYTES_PER_PIXEL = {"GREY": 1, "Y16 ": 2, "YUYV": 2, "BGR3": 3, "RGB3": 3, "BA81": 1, "RGGB": 1, "GBRG": 1, "GRBG": 1,
                   "MJPG": 3}


class FakeV4L2Device:
    def __init__(self, path: Path, formats=("GREY", "Y16 ", "YUYV", "MJPG", "BGR3", "RGGB"),
                 render: Callable[[int, str, int, int], bytes] | None = None, period_s: float = 1 / 60,
                 skip_sequences: set[int] | None = None, vanish_after: int | None = None,
                 stall_after: int | None = None, exposure_range=(1, 10000), dqbuf_errors: dict[int, int] | None = None,
                 sizes: list[tuple[int, int]] | None = None, rates: list[float] | None = None, paced: bool = False):
        self.path = Path(path)
        self.path.write_bytes(b"")
        self.ino = os.stat(self.path).st_ino
        self.formats = [f.ljust(4) for f in formats]
        self.render = render or self._pattern
        self.period_s = period_s
        self.skip = skip_sequences or set()
        self.vanish_after = vanish_after
        self.stall_after = stall_after  # after this many frames no more come (the device stays)
        # DQBUF call number (from 0) -> errno it fails with, once (EINTR: a signal came in the call)
        self.dqbuf_errors = dict(dqbuf_errors or {})
        self.dqbuf_calls = 0
        # A real device's frame sizes and rates: S_FMT and S_PARM pick the nearest, as V4L2 drivers do
        # (None: any size, any rate).
        self.sizes, self.rates = sizes, rates
        self.paced = paced  # frames come period_s apart in real time (else as fast as they are asked for)
        self._next_at = 0.0
        self.width, self.height, self.pixfmt = 640, 480, self.formats[0]
        self.controls = {raw.ControlID.EXPOSURE_AUTO: [0, 3, 3], raw.ControlID.EXPOSURE_ABSOLUTE:
                         [exposure_range[0], exposure_range[1], 100], raw.ControlID.GAIN: [0, 255, 16]}
        self.n_bufs = 0
        self.queued: list[int] = []
        self.streaming = False
        self.frame_no = 0
        self.sequence = 0
        self.log: list[str] = []
        self.dequeued = 0  # buffers handed out by DQBUF
        self.requeued = 0  # buffers given back by QBUF after the first queueing of each
        self._fd = os.open(self.path, os.O_RDWR)
        self._real = lvd.ioctl
        self._real_select = select.select

    # -------------------------------------------------------------- install
    def __enter__(self):
        lvd.ioctl = self.ioctl
        select.select = self.select
        return self

    def __exit__(self, *exc):
        lvd.ioctl = self._real
        select.select = self._real_select
        os.close(self._fd)

    def _mine(self, fd) -> bool:
        try:
            return os.fstat(fd if isinstance(fd, int) else fd.fileno()).st_ino == self.ino
        except OSError:
            return False

    # -------------------------------------------------------------- helpers
    @property
    def bpl(self) -> int:
        return self.width * BYTES_PER_PIXEL[self.pixfmt]

    @property
    def sizeimage(self) -> int:
        return self.bpl * self.height

    @property
    def slot(self) -> int:
        return -(-self.sizeimage // PAGE) * PAGE

    @staticmethod
    def _pattern(k: int, fmt: str, w: int, h: int) -> bytes:
        yy, xx = np.mgrid[0:h, 0:w]
        img = ((xx * 3 + yy * 5 + k * 7) % 256).astype(np.uint8)
        if fmt == "Y16 ":
            return (img.astype("<u2") * 257).tobytes()
        if fmt in ("BGR3", "RGB3"):
            return np.dstack([img] * 3).tobytes()
        if fmt == "YUYV":
            out = np.empty((h, w, 2), np.uint8)
            out[..., 0] = img
            out[..., 1] = 128
            return out.tobytes()
        return img.tobytes()

    @staticmethod
    def _einval():
        return OSError(errno.EINVAL, os.strerror(errno.EINVAL))

    @property
    def frame_ready(self) -> bool:
        if self.vanish_after is not None and self.frame_no >= self.vanish_after:
            return True  # a vanished device polls readable; DQBUF then says ENODEV
        stalled = self.stall_after is not None and self.frame_no >= self.stall_after
        due = not self.paced or time.monotonic() >= self._next_at
        return self.streaming and bool(self.queued) and not stalled and due

    # -------------------------------------------------------------- select and the ioctl
    def select(self, rlist, wlist, xlist, timeout=None):
        if not any(self._mine(f) for f in rlist):
            return self._real_select(rlist, wlist, xlist, timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.frame_ready:
            if deadline is not None and time.monotonic() >= deadline:
                return [], [], []
            time.sleep(0.005)
        return [f for f in rlist if self._mine(f)], [], []

    def ioctl(self, fd, request, *args):
        if not self._mine(fd):
            return self._real(fd, request, *args)
        name = request.name if hasattr(request, "name") else str(request)
        self.log.append(name)
        arg = args[0] if args else None
        handler = getattr(self, f"_do_{name}", None)
        if handler is None:
            raise OSError(errno.ENOTTY, f"fake device: {name} not supported")
        handler(arg)
        return arg

    def _do_QUERYCAP(self, c):
        c.driver = b"sssi-fake"
        c.card = b"sssi fake V4L2 camera"
        c.bus_info = b"platform:fake"
        c.capabilities = int(raw.Capability.VIDEO_CAPTURE | raw.Capability.STREAMING | raw.Capability.DEVICE_CAPS)
        c.device_caps = int(raw.Capability.VIDEO_CAPTURE | raw.Capability.STREAMING)

    def _do_ENUM_FMT(self, d):
        if d.index >= len(self.formats):
            raise self._einval()
        d.pixelformat = raw.v4l2_fourcc(*self.formats[d.index])

    def _do_QUERY_EXT_CTRL(self, q):
        if q.id not in self.controls:
            raise self._einval()
        lo, hi, default = self.controls[q.id]
        q.minimum, q.maximum, q.default_value, q.step = lo, hi, default, 1

    def _do_G_CTRL(self, c):
        if c.id not in self.controls:
            raise self._einval()
        c.value = self.controls[c.id][2]

    def _do_S_CTRL(self, c):
        if c.id not in self.controls:
            raise self._einval()
        lo, hi, _ = self.controls[c.id]
        if not lo <= c.value <= hi:
            raise OSError(errno.ERANGE, "value out of range")
        self.controls[c.id][2] = c.value

    def _do_S_FMT(self, f):
        if self.streaming:
            raise OSError(errno.EBUSY, "streaming")
        pf = _fourcc_str(f.fmt.pix.pixelformat)
        self.pixfmt = pf if pf in self.formats else self.formats[0]  # drivers pick one they have
        self.width, self.height = max(16, f.fmt.pix.width), max(16, f.fmt.pix.height)
        if self.sizes:
            self.width, self.height = min(self.sizes, key=lambda wh: abs(wh[0] - self.width) + abs(wh[1] - self.height))
        self._do_G_FMT(f)

    def _do_G_FMT(self, f):
        f.fmt.pix.pixelformat = raw.v4l2_fourcc(*self.pixfmt)
        f.fmt.pix.width, f.fmt.pix.height = self.width, self.height
        f.fmt.pix.bytesperline = 0 if self.pixfmt == "MJPG" else self.bpl
        f.fmt.pix.sizeimage = self.sizeimage

    def _do_G_PARM(self, p):
        p.parm.capture.timeperframe.numerator = 1
        p.parm.capture.timeperframe.denominator = int(round(1 / self.period_s))

    def _do_S_PARM(self, p):
        tpf = p.parm.capture.timeperframe
        self.period_s = tpf.numerator / tpf.denominator
        if self.rates:
            self.period_s = 1 / min(self.rates, key=lambda r: abs(r - 1 / self.period_s))
        tpf.numerator, tpf.denominator = 1, int(round(1 / self.period_s))  # what the driver chose

    def _do_REQBUFS(self, r):
        if self.streaming and r.count:  # another file handle's stream owns the queue
            raise OSError(errno.EBUSY, os.strerror(errno.EBUSY))
        if r.count == 0:
            self.n_bufs, self.queued = 0, []
            return
        self.n_bufs = r.count
        os.ftruncate(self._fd, self.n_bufs * self.slot)

    def _do_QUERYBUF(self, b):
        if b.index >= self.n_bufs:
            raise self._einval()
        b.length = self.sizeimage
        b.m.offset = b.index * self.slot

    def _do_QBUF(self, b):
        if b.index >= self.n_bufs or b.index in self.queued:
            raise self._einval()
        if self.streaming:
            self.requeued += 1
        self.queued.append(b.index)

    def _do_STREAMON(self, _):
        self.streaming = True
        self._next_at = time.monotonic() + self.period_s

    def _do_STREAMOFF(self, _):
        self.streaming = False
        self.queued = []

    def _do_DQBUF(self, b):
        if not self.streaming:
            raise self._einval()
        call, self.dqbuf_calls = self.dqbuf_calls, self.dqbuf_calls + 1
        if call in self.dqbuf_errors:
            e = self.dqbuf_errors.pop(call)
            raise OSError(e, os.strerror(e))
        if self.vanish_after is not None and self.frame_no >= self.vanish_after:
            raise OSError(errno.ENODEV, os.strerror(errno.ENODEV))
        if not self.queued or self.stall_after is not None and self.frame_no >= self.stall_after or \
                self.paced and time.monotonic() < self._next_at:
            raise OSError(errno.EAGAIN, os.strerror(errno.EAGAIN))
        self._next_at = time.monotonic() + self.period_s
        while self.sequence in self.skip:  # the sensor produced it, nobody got it
            self.sequence += 1
        idx = self.queued.pop(0)
        data = self.render(self.frame_no, self.pixfmt, self.width, self.height)
        os.pwrite(self._fd, data, idx * self.slot)
        t = self.sequence * self.period_s
        b.index, b.bytesused, b.sequence = idx, len(data), self.sequence
        b.flags = int(raw.BufferFlag.DONE | raw.BufferFlag.MAPPED)
        b.timestamp.secs, b.timestamp.usecs = int(t), int(round((t % 1) * 1e6))
        self.dequeued += 1
        self.frame_no += 1
        self.sequence += 1
