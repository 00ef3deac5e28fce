"""Recordings in librealsense's own file format, through pyrealsense2 (the ``[realsense]``
extra): what the RealSense Viewer and every librealsense tool open.

- :class:`RealSenseFileSource` plays a recording as a camera (``[vision.camera] type =
  "replay"`` with a ``.db3`` or ``.bag`` ``replay_path``): paced as it was recorded,
  colour + depth (colour only where the file has no depth), the intrinsics, distortion
  and depth unit stored in the file. A
  recording made by a camera itself (depth at its own resolution) is aligned to colour.
- :class:`RealSenseRecorder` writes one (``needled record OUT.db3``) from any source, the
  simulator's camera included: librealsense's software device carries each frame, its
  intrinsics and depth unit, and the SDK's recorder writes them.

librealsense >= 2.57 writes rosbag2 (``.db3``, SQLite) and reads it and the older ROS 1
``.bag``. It compresses frames losslessly: a simulated 1280 x 720 colour + depth pair took
1.8 MB (random pixels, which do not compress, 4.4 MB), about what the folder of PNGs
(needled/vision/record.py) takes at its default level.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Any

import numpy as np

from needled.vision.camera import (
    CameraError,
    RealSensePipelineSource,
    realsense_intrinsics,
    realsense_sdk,
)
from needled.vision.frame import Frame, Intrinsics

#: The suffixes librealsense plays; it writes only the first.
PLAYS = (".db3", ".bag")
WRITES = ".db3"


def is_realsense_file(path: str | Path) -> bool:
    return Path(path).suffix.lower() in PLAYS


class RealSenseFileSource(RealSensePipelineSource):
    """A librealsense recording played back as the camera, at the rate it was recorded."""

    def __init__(self, path: str | Path, loop: bool = True) -> None:
        super().__init__()
        self.path = Path(path)
        self.loop = loop
        self._has_depth = True
        self._half_period_ms = 0.0
        self._last_number = -1

    def open(self) -> None:
        rs = realsense_sdk()
        if not self.path.is_file():
            raise CameraError(f"replay {self.path}: no such file")
        pipe, conf = rs.pipeline(), rs.config()
        conf.enable_device_from_file(str(self.path), repeat_playback=self.loop)
        try:
            profile = pipe.start(conf)
            colour = profile.get_stream(rs.stream.color).as_video_stream_profile()
        except RuntimeError as exc:
            with contextlib.suppress(RuntimeError):
                pipe.stop()
            raise CameraError(f"replay {self.path}: {exc} (needs a colour stream)") from exc
        # Paced like the camera it stands for, not as fast as it decodes.
        profile.get_device().as_playback().set_real_time(True)
        ci = colour.get_intrinsics()
        self.intrinsics = realsense_intrinsics(ci)
        self._has_depth = any(s.stream_type() == rs.stream.depth for s in profile.get_streams())
        if self._has_depth:  # a colour-only source's recording (a webcam's) has none
            di = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
            self._unit_mm = profile.get_device().first_depth_sensor().get_depth_scale() * 1000.0
            aligned = (di.width, di.height, di.fx, di.ppx) == (ci.width, ci.height, ci.fx, ci.ppx)
            self._align = None if aligned else rs.align(rs.stream.color)
        self._half_period_ms = 500.0 / max(colour.fps(), 1)
        self._last_number = -1
        self._pipe = pipe

    def read(self, timeout_s: float) -> Frame | None:
        if self._pipe is None:
            raise CameraError("not open")
        deadline = time.monotonic() + timeout_s
        while True:
            wait_ms = int(max(deadline - time.monotonic(), 0.0) * 1000)
            try:
                ok, frames = self._pipe.try_wait_for_frames(wait_ms)
            except RuntimeError as exc:
                raise CameraError(f"replay {self.path}: {exc}") from exc
            if not ok:  # the end of a recording played once, or a gap in it
                return None
            frame = self._pair(frames)
            if frame is not None:
                return frame

    def _pair(self, frames: Any) -> Frame | None:
        """The frame set's colour and depth, once each colour frame, with the depth exposed
        with it: played in real time, the SDK's syncer also hands over a new colour frame
        with the previous depth, then the same colour frame with its own."""
        if self._align is not None:
            frames = self._align.process(frames)
        colour = frames.get_color_frame()
        depth = frames.get_depth_frame() if self._has_depth else None
        if not colour or (self._has_depth and not depth):
            return None
        number = int(colour.get_frame_number())
        if number == self._last_number:
            return None
        if depth and abs(colour.get_timestamp() - depth.get_timestamp()) > self._half_period_ms:
            return None
        self._last_number = number
        # Played in real time: the frame is as old as its transfer, as from the camera.
        return self._frame(number, time.monotonic(), colour, depth)


class RealSenseRecorder:
    """Writes frames to a new librealsense recording (``.db3``), colour + depth (colour
    only for a colour-only source). The same use as :class:`~needled.vision.record.Recorder`:
    a context manager, ``write(frame)``, ``count`` and ``bytes_written``."""

    def __init__(self, path: str | Path, source_type: str) -> None:
        self.path = Path(path)
        if self.path.suffix.lower() != WRITES:
            raise ValueError(f"librealsense writes {WRITES} files, not {self.path.name!r}")
        self.source_type = source_type
        self.count = 0
        self.bytes_written = 0
        self._rs: Any = None
        self._device: Any = None
        self._sensor: Any = None
        self._recorder: Any = None
        self._profiles: dict[str, Any] = {}
        self._shape: tuple[Intrinsics, float, bool] | None = None

    def __enter__(self) -> RealSenseRecorder:
        if self.path.exists():
            raise FileExistsError(f"{self.path} already holds a recording")
        self._rs = realsense_sdk()
        return self

    def _start(self, frame: Frame) -> None:
        rs, intr = self._rs, frame.intrinsics
        device = rs.software_device()
        device.register_info(rs.camera_info.name, f"needled recording ({self.source_type})")
        sensor = device.add_sensor("Stereo Module")
        ri = rs.intrinsics()
        ri.width, ri.height = intr.width_px, intr.height_px
        ri.fx, ri.fy, ri.ppx, ri.ppy = intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px
        ri.model = getattr(rs.distortion, intr.distortion_model)  # the names are the SDK's
        ri.coeffs = list(intr.distortion)
        streams = [("colour", rs.stream.color, rs.format.bgr8, 3)]
        if frame.depth is not None:
            streams.append(("depth", rs.stream.depth, rs.format.z16, 2))
        for uid, (name, kind, fmt, bpp) in enumerate(streams):
            vs = rs.video_stream()
            vs.type, vs.index, vs.uid, vs.fmt, vs.bpp = kind, 0, uid, fmt, bpp
            vs.width, vs.height, vs.fps, vs.intrinsics = intr.width_px, intr.height_px, 30, ri
            self._profiles[name] = sensor.add_video_stream(vs)
        sensor.add_read_only_option(rs.option.depth_units, frame.depth_unit_mm / 1000.0)
        self._recorder = rs.recorder(str(self.path), device)
        sensor.open(list(self._profiles.values()))
        # The recorder takes frames as the sensor produces them; nobody reads this queue.
        sensor.start(rs.frame_queue(1))
        self._device, self._sensor = device, sensor
        self._shape = (intr, frame.depth_unit_mm, frame.depth is not None)

    def write(self, frame: Frame) -> None:
        assert self._rs is not None, "use RealSenseRecorder as a context manager"
        if self._shape is None:
            self._start(frame)
        elif self._shape != (frame.intrinsics, frame.depth_unit_mm, frame.depth is not None):
            raise ValueError("a recording holds one stream shape: this frame's differs")
        images = [("colour", frame.colour_bgr, 3)]
        if frame.depth is not None:
            images.append(("depth", frame.depth, 2))
        for name, image, bpp in images:
            f = self._rs.software_video_frame()
            f.pixels = np.ascontiguousarray(image)
            f.bpp, f.stride = bpp, image.shape[1] * bpp
            # The capture time on this host's monotonic clock: a clock of its own, as a
            # camera's hardware counter is (never read as wall time on playback).
            f.timestamp = frame.capture_s * 1000.0
            f.domain = self._rs.timestamp_domain.hardware_clock
            f.frame_number = frame.seq
            f.profile = self._profiles[name].as_video_stream_profile()
            self._sensor.on_video_frame(f)
        self.count += 1

    def __exit__(self, *exc: object) -> None:
        if self._sensor is not None:
            with contextlib.suppress(RuntimeError):
                self._sensor.stop()
                self._sensor.close()
        # The file is complete once the recorder is released.
        self._recorder = self._sensor = self._device = None
        if self.path.exists():
            self.bytes_written = self.path.stat().st_size
