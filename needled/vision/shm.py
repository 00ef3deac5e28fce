"""A camera behind shared memory: the frame ring a separate camera process writes, and the
frame source that reads it (``[vision.camera] type = "shm"``).

The simulator's camera is such a process; a RealSense capture process on a cart could be
too. The file (under /dev/shm, so frames never touch a disk) holds a header, then ``SLOTS``
slots of colour (HxWx3 uint8) and depth (HxW uint16). The header carries what a device
reports of itself: size, intrinsics, depth unit, the writer's pid. Each slot is guarded by a
sequence lock: the writer stamps ``seq`` before and after the pixels, the reader copies and
keeps the frame only if both stamps still match, so a frame is never half old, half new.

Layout (little-endian)::

    header  magic u32 | version u32 | width u32 | height u32 | slots u32 | pid u32
            fx f64 | fy f64 | cx f64 | cy f64 | depth_unit_mm f64 | latest_seq i64
            k1 f64 | k2 f64 | p1 f64 | p2 f64 | k3 f64   (the lens distortion it reports)
    slot i  seq_begin i64 | seq_end i64 | capture_s f64 | pad 8 | colour | depth
"""

from __future__ import annotations

import contextlib
import itertools
import mmap
import os
import struct
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needled.vision.camera import CameraError, FrameSource
from needled.vision.frame import Frame, Intrinsics

MAGIC = 0x4E44_4C46  # "NDLF"
VERSION = 2
SLOTS = 3
_HEADER = struct.Struct("<6I5dq5d")
_HEADER_BYTES = 128
_SLOT_HEAD = struct.Struct("<qqd8x")
_LATEST_OFFSET = struct.calcsize("<6I5d")
# How often a reader looks for the next frame: well under a frame period, cheap (one read).
_POLL_S = 0.001
# The reader sleeps until this long before the next frame is due, then polls: a frame
# period of 1 ms polls (~600 wake-ups a second at 30 fps, each taking the GIL from the
# daemon's loop) became ~4. Due = the last frame's exposure + the writer's period + its
# least exposure-to-ring delay, from the last ``_SCHEDULE_FRAMES`` frames.
_EARLY_S = 0.003
_SCHEDULE_FRAMES = 16


def slot_bytes(width_px: int, height_px: int) -> int:
    return _SLOT_HEAD.size + width_px * height_px * 5


def file_bytes(width_px: int, height_px: int) -> int:
    return _HEADER_BYTES + SLOTS * slot_bytes(width_px, height_px)


def _slot_views(
    buf: Any, width_px: int, height_px: int, slot: int
) -> tuple[int, NDArray[Any], NDArray[Any]]:
    """(slot header offset, colour view, depth view) of ``slot`` in ``buf``."""
    base = _HEADER_BYTES + slot * slot_bytes(width_px, height_px)
    n = width_px * height_px
    colour = np.frombuffer(buf, np.uint8, n * 3, base + _SLOT_HEAD.size).reshape(
        height_px, width_px, 3
    )
    depth = np.frombuffer(buf, np.uint16, n, base + _SLOT_HEAD.size + n * 3).reshape(
        height_px, width_px
    )
    return base, colour, depth


class FrameRingWriter:
    """The camera process's side: creates the file and publishes frames into it."""

    def __init__(self, path: Path, intrinsics: Intrinsics, depth_unit_mm: float) -> None:
        if intrinsics.distortion_model != "brown_conrady":
            # The header carries five coefficients and no model: a reader takes OpenCV's.
            raise ValueError(
                "the frame ring carries Brown-Conrady lenses only, not "
                f"{intrinsics.distortion_model}"
            )
        self.path = path
        self._w, self._h = intrinsics.width_px, intrinsics.height_px
        size = file_bytes(self._w, self._h)
        tmp = path.with_name(path.name + ".new")
        fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.ftruncate(fd, size)
            self._mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        _HEADER.pack_into(
            self._mm,
            0,
            MAGIC,
            VERSION,
            self._w,
            self._h,
            SLOTS,
            os.getpid(),
            intrinsics.fx_px,
            intrinsics.fy_px,
            intrinsics.cx_px,
            intrinsics.cy_px,
            depth_unit_mm,
            -1,
            *intrinsics.distortion,
        )
        # Readers open the final name only once the header is complete.
        os.replace(tmp, path)

    def publish(
        self, seq: int, capture_s: float, colour: NDArray[Any], depth: NDArray[Any] | None
    ) -> None:
        base, c_view, d_view = _slot_views(self._mm, self._w, self._h, seq % SLOTS)
        struct.pack_into("<q", self._mm, base, seq)
        c_view[...] = colour
        if depth is None:
            d_view[...] = 0
        else:
            d_view[...] = depth
        struct.pack_into("<qd", self._mm, base + 8, seq, capture_s)
        struct.pack_into("<q", self._mm, _LATEST_OFFSET, seq)

    def close(self, unlink: bool = True) -> None:
        self._mm.close()
        if unlink:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)


class ShmSource(FrameSource):
    """Frames from a :class:`FrameRingWriter`'s file, with the device's own intrinsics.

    ``open`` fails (CameraError) while no camera process has made the file, so the
    :class:`~needled.vision.camera.Camera` wrapper retries as it does for an unplugged
    device; a writer that stops publishing reads as a stalled camera."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._mm: mmap.mmap | None = None
        self._w = self._h = 0
        self._unit_mm = 1.0
        self._last_seq = -1
        # (seq, exposure, seen) of the latest frames taken, on the monotonic clock the
        # writer stamps.
        self._seen: deque[tuple[int, float, float]] = deque(maxlen=_SCHEDULE_FRAMES)

    def open(self) -> None:
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except OSError as exc:
            raise CameraError(f"no camera at {self.path}: {exc.strerror}") from None
        try:
            size = os.fstat(fd).st_size
            if size < _HEADER_BYTES:
                raise CameraError(f"{self.path}: not a frame ring ({size} bytes)")
            mm = mmap.mmap(fd, size, prot=mmap.PROT_READ)
        finally:
            os.close(fd)
        head = _HEADER.unpack_from(mm, 0)
        magic, version, w, h, slots, _pid, fx, fy, cx, cy, unit, latest = head[:12]
        if magic != MAGIC or version != VERSION or slots != SLOTS or size != file_bytes(w, h):
            mm.close()
            raise CameraError(f"{self.path}: unknown frame-ring layout")
        self._mm, self._w, self._h, self._unit_mm = mm, w, h, unit
        k1, k2, p1, p2, k3 = head[12:]
        self.intrinsics = Intrinsics(w, h, fx, fy, cx, cy, (k1, k2, p1, p2, k3))
        # Start at the newest frame, as a camera that was just opened does.
        self._last_seq = latest - 1 if latest >= 0 else -1
        self._seen.clear()

    def read(self, timeout_s: float) -> Frame | None:
        mm = self._mm
        if mm is None or self.intrinsics is None:
            raise CameraError("camera not open")
        if mm.closed:
            raise CameraError("camera closed")
        now = time.monotonic()
        deadline = now + timeout_s
        due = self.next_due_s()
        first = True
        while True:
            (latest,) = struct.unpack_from("<q", mm, _LATEST_OFFSET)
            if latest > self._last_seq:
                frame = self._copy(mm, latest)
                if frame is not None:
                    self._last_seq = latest
                    self._seen.append((latest, frame.capture_s, time.monotonic()))
                    return frame
            now = time.monotonic()
            if now >= deadline:
                return None
            if first and due is not None and due - _EARLY_S > now:
                time.sleep(min(due - _EARLY_S, deadline) - now)
            else:
                time.sleep(_POLL_S)
            first = False

    def next_due_s(self) -> float | None:
        """When the next frame should be in the ring (monotonic s), from the writer's own
        schedule: None until it is known, or where its stamps are not on this clock (then
        the reader polls every ``_POLL_S``)."""
        if len(self._seen) < 4:
            return None
        # Per sequence number, not per frame taken: a reader slower than the writer skips
        # frames, and the next one is still a period after the last exposure.
        periods = sorted(
            (cb - ca) / (sb - sa) for (sa, ca, _), (sb, cb, _) in itertools.pairwise(self._seen)
        )
        period = periods[len(periods) // 2]
        delay = min(seen - c for _, c, seen in self._seen)
        if not (0.002 < period < 0.25 and 0.0 <= delay < 0.5):
            return None
        return self._seen[-1][1] + period + delay

    def _copy(self, mm: mmap.mmap, seq: int) -> Frame | None:
        assert self.intrinsics is not None
        base, c_view, d_view = _slot_views(mm, self._w, self._h, seq % SLOTS)
        (begin,) = struct.unpack_from("<q", mm, base)
        colour, depth = c_view.copy(), d_view.copy()
        end, capture_s = struct.unpack_from("<qd", mm, base + 8)
        (begin_after,) = struct.unpack_from("<q", mm, base)
        if not begin == end == begin_after == seq:
            return None  # overwritten while copied: the next poll takes a newer frame
        return Frame(seq, capture_s, colour, depth, self.intrinsics, self._unit_mm)

    def close(self) -> None:
        if self._mm is not None:
            self._mm.close()
        self._mm = None
