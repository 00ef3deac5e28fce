"""Frame sources behind one interface, chosen by ``[vision.camera] type``.

``FrameSource`` implementations are blocking and used from the vision thread only:
``shm`` (frames a camera process writes to shared memory: the simulator's camera),
``realsense``
(pyrealsense2, colour + depth aligned to colour), ``uvc`` (OpenCV VideoCapture, colour
only) and ``replay`` (a folder written by ``needled record``, or a librealsense recording:
needled/vision/rsfile.py).

``Camera`` wraps a source: it distinguishes the *latest* frame (whatever arrived last, may
have been seen) from a *fresh* one (never returned before), reports a status, and closes
and reopens a source that fails or goes quiet instead of raising.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from needled.vision.calibration import CameraCalibration
from needled.vision.frame import Frame, Intrinsics
from needled.vision.settings import CameraConfig, VisionConfig

log = logging.getLogger("needled.vision")


class CameraError(Exception):
    """The source is gone (unplugged, closed, unreadable)."""


class CameraStatus(StrEnum):
    STARTING = "starting"
    STREAMING = "streaming"
    STALLED = "stalled"  # open, but no frame for stall_after_ms
    DISCONNECTED = "disconnected"  # failed; reopening every reconnect_interval_ms
    STOPPED = "stopped"


class FrameSource(ABC):
    """A blocking frame source. ``read`` returns the next frame, None on timeout, and
    raises ``CameraError`` when the device is gone."""

    intrinsics: Intrinsics | None = None

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def read(self, timeout_s: float) -> Frame | None: ...

    @abstractmethod
    def close(self) -> None: ...


class UvcSource(FrameSource):
    """A UVC camera through OpenCV: colour only, intrinsics from config."""

    def __init__(self, cfg: CameraConfig) -> None:
        self.cfg = cfg
        self.intrinsics = Intrinsics(
            cfg.width_px, cfg.height_px, cfg.uvc_fx_px, cfg.uvc_fy_px, cfg.uvc_cx_px, cfg.uvc_cy_px
        )
        self._cap: Any = None
        self._seq = 0

    def open(self) -> None:
        cap = cv2.VideoCapture(self.cfg.uvc_device_index)
        if not cap.isOpened():
            raise CameraError(f"UVC device {self.cfg.uvc_device_index} cannot be opened")
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.cfg.width_px)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.cfg.height_px)
        cap.set(cv2.CAP_PROP_FPS, self.cfg.fps_hz)
        self._cap = cap

    def read(self, timeout_s: float) -> Frame | None:
        if self._cap is None:
            raise CameraError("not open")
        ok, img = self._cap.read()
        if not ok or img is None:
            raise CameraError("UVC read failed (device gone?)")
        t = time.monotonic()
        if img.shape[1] != self.intrinsics.width_px:  # type: ignore[union-attr]
            raise CameraError(f"UVC gives {img.shape[1]}x{img.shape[0]}, config says otherwise")
        self._seq += 1
        return Frame(self._seq, t, img, None, self.intrinsics)  # type: ignore[arg-type]

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self._cap = None


def capture_monotonic_s(stamp_ms: float, domain: str, wall_s: float, mono_s: float) -> float:
    """A RealSense frame's capture time on our monotonic clock. The SDK stamps a frame in
    one of three clock domains: ``system_time`` and ``global_time`` are the host's wall
    clock (ms), so the frame's age is wall minus stamp; ``hardware_clock`` is the camera's
    own counter since it started, which says nothing about the host's clock: taken as wall
    time it made every frame look about its uptime old (freshness checks then fault). Such
    a frame is stamped at arrival: its true age (a frame time and the transfer, ~35 ms at
    30 fps) is not known, and a stamp that is too fresh is the safe side of no stamp."""
    if domain.rsplit(".", 1)[-1] not in ("system_time", "global_time"):
        return mono_s
    age_s = wall_s - stamp_ms / 1000.0
    # A clock step on the host (NTP) must not make a frame look seconds old or from the
    # future: clamped to [0, 1] s.
    return mono_s - min(max(age_s, 0.0), 1.0)


def realsense_sdk() -> Any:
    """pyrealsense2, or CameraError saying how to install it."""
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise CameraError("pyrealsense2 missing: pip install needled[realsense]") from exc
    return rs


def realsense_intrinsics(ci: Any) -> Intrinsics:
    """Our intrinsics from a pyrealsense2 ``intrinsics``, in the lens model it names (see
    frame.DISTORTION_MODELS). CameraError for a model we cannot undo (F-theta, a T265's
    fisheye): read as none, every marker off the centre would be measured where it is not."""
    import pyrealsense2 as rs

    models = {
        rs.distortion.brown_conrady: "brown_conrady",
        rs.distortion.inverse_brown_conrady: "inverse_brown_conrady",
        # The SDK projects both with one map (librealsense 2.59, tests/vision/test_lens_models.py).
        rs.distortion.modified_brown_conrady: "inverse_brown_conrady",
        rs.distortion.kannala_brandt4: "kannala_brandt4",
    }
    k = tuple(float(c) for c in ci.coeffs)
    if len(k) != 5:
        raise CameraError(f"the camera reports {len(k)} distortion coefficients, not 5")
    model = models.get(ci.model)
    if model is None and any(k) and ci.model != rs.distortion.none:
        raise CameraError(
            f"the camera reports its lens in the {ci.model} model, which needled cannot undo"
            " (a D400's colour stream reports inverse_brown_conrady)"
        )
    return Intrinsics(
        ci.width,
        ci.height,
        ci.fx,
        ci.fy,
        ci.ppx,
        ci.ppy,
        (k[0], k[1], k[2], k[3], k[4]) if model is not None else (0.0,) * 5,
        model or "brown_conrady",
    )


class RealSensePipelineSource(FrameSource):
    """What a live RealSense and a recording's playback share: a pyrealsense2 pipeline,
    and frames built from its colour and depth frames."""

    def __init__(self) -> None:
        self._pipe: Any = None
        self._align: Any = None  # rs.align to colour, where depth needs it
        self._unit_mm = 1.0

    def _frame(self, number: int, capture_s: float, colour: Any, depth: Any | None) -> Frame:
        assert self.intrinsics is not None  # set by open()
        return Frame(
            number,
            capture_s,
            np.asanyarray(colour.get_data()).copy(),
            np.asanyarray(depth.get_data()).copy() if depth else None,
            self.intrinsics,
            self._unit_mm,
        )

    def close(self) -> None:
        if self._pipe is not None:
            with contextlib.suppress(RuntimeError):
                self._pipe.stop()
        self._pipe = None


class RealSenseSource(RealSensePipelineSource):
    """Intel RealSense (pyrealsense2, the ``[realsense]`` extra): colour + depth aligned to
    colour, intrinsics and depth unit from the SDK."""

    def __init__(self, cfg: CameraConfig) -> None:
        super().__init__()
        self.cfg = cfg

    def open(self) -> None:
        rs = realsense_sdk()
        pipe, conf = rs.pipeline(), rs.config()
        if self.cfg.realsense_serial:
            conf.enable_device(self.cfg.realsense_serial)
        w, h, fps = self.cfg.width_px, self.cfg.height_px, int(self.cfg.fps_hz)
        conf.enable_stream(rs.stream.color, w, h, rs.format.bgr8, fps)
        conf.enable_stream(rs.stream.depth, w, h, rs.format.z16, fps)
        try:
            profile = pipe.start(conf)
        except RuntimeError as exc:
            raise CameraError(f"RealSense start failed: {exc}") from exc
        self._unit_mm = profile.get_device().first_depth_sensor().get_depth_scale() * 1000.0
        ci = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.intrinsics = realsense_intrinsics(ci)
        self._align = rs.align(rs.stream.color)
        self._pipe = pipe

    def read(self, timeout_s: float) -> Frame | None:
        if self._pipe is None:
            raise CameraError("not open")
        try:
            ok, frames = self._pipe.try_wait_for_frames(int(timeout_s * 1000))
        except RuntimeError as exc:
            raise CameraError(f"RealSense: {exc}") from exc
        if not ok:
            return None
        frames = self._align.process(frames)
        colour, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not colour or not depth:
            return None
        assert self.intrinsics is not None  # set by open()
        t = capture_monotonic_s(
            colour.get_timestamp(),
            str(colour.get_frame_timestamp_domain()),
            time.time(),
            time.monotonic(),
        )
        return self._frame(int(colour.get_frame_number()), t, colour, depth)


class ReplaySource(FrameSource):
    """Frames recorded by ``needled record``: ``meta.json`` (intrinsics, depth unit) and
    ``frames.jsonl`` (one line per frame: seq, capture_s, colour png, depth png)."""

    def __init__(self, path: str | Path, loop: bool = True) -> None:
        self.path = Path(path)
        self.loop = loop
        self._index: list[dict[str, Any]] = []
        self._i = 0
        self._unit_mm = 1.0
        self._t0_rec = 0.0
        self._t0 = 0.0

    def open(self) -> None:
        try:
            meta = json.loads((self.path / "meta.json").read_text())
            lines = (self.path / "frames.jsonl").read_text().splitlines()
        except (OSError, ValueError) as exc:
            raise CameraError(f"replay {self.path}: {exc}") from exc
        self.intrinsics = Intrinsics.from_dict(meta["intrinsics"])
        self._unit_mm = float(meta.get("depth_unit_mm", 1.0))
        self._index = [json.loads(s) for s in lines if s.strip()]
        if not self._index:
            raise CameraError(f"replay {self.path}: no frames")
        self._i = 0
        self._t0_rec, self._t0 = float(self._index[0]["capture_s"]), time.monotonic()

    def read(self, timeout_s: float) -> Frame | None:
        if self._i >= len(self._index):
            if not self.loop:
                time.sleep(timeout_s)
                return None
            self._i = 0
            self._t0 = time.monotonic()
        rec = self._index[self._i]
        due = self._t0 + float(rec["capture_s"]) - self._t0_rec
        if due - time.monotonic() > timeout_s:
            time.sleep(timeout_s)
            return None
        time.sleep(max(due - time.monotonic(), 0.0))
        self._i += 1
        colour = cv2.imread(str(self.path / rec["colour"]), cv2.IMREAD_COLOR)
        depth = None
        if rec.get("depth"):
            depth = cv2.imread(str(self.path / rec["depth"]), cv2.IMREAD_UNCHANGED)
        if colour is None:
            raise CameraError(f"replay {self.path}: cannot read {rec['colour']}")
        return Frame(
            int(rec["seq"]),
            due,
            colour,
            depth,
            self.intrinsics,  # type: ignore[arg-type]
            self._unit_mm,
        )

    def close(self) -> None:
        self._index = []


class Camera:
    """A source kept open: status, reconnection, latest vs fresh frames.

    ``read_fresh`` is called from the vision thread only; ``latest``, ``status`` and the
    counters may be read from anywhere (single attribute reads).
    """

    def __init__(
        self,
        factory: Callable[[], FrameSource],
        cfg: CameraConfig,
        clock: Callable[[], float] = time.monotonic,
        calibration: CameraCalibration | None = None,
    ) -> None:
        """``calibration``: this camera's own (``needled calibrate-camera``); its frames then
        carry its intrinsics, distortion and depth scale instead of the device's."""
        self._factory = factory
        self.calibration = calibration
        self.cfg = cfg
        self._clock = clock
        self._src: FrameSource | None = None
        self._last_frame_s = 0.0
        self._retry_at = 0.0
        self._returned_seq: int | None = None
        self.latest: Frame | None = None
        self.status = CameraStatus.STARTING
        self.detail = ""
        self.reconnects = 0
        self.frames = 0
        self._lock = threading.Lock()

    def _fail(self, why: str) -> None:
        if self.status != CameraStatus.DISCONNECTED:
            log.warning("camera disconnected", extra={"reason": why})
        self.status, self.detail = CameraStatus.DISCONNECTED, why
        if self._src is not None:
            # Closing a dead device may fail too; it is gone either way.
            with contextlib.suppress(Exception):
                self._src.close()
        self._src = None
        self._retry_at = self._clock() + self.cfg.reconnect_interval_ms / 1000.0

    def read_fresh(self, timeout_s: float) -> Frame | None:
        """A frame not returned before, or None (timeout, or source down: see status)."""
        now = self._clock()
        if self._src is None:
            if now < self._retry_at:
                time.sleep(min(self._retry_at - now, timeout_s))
                return None
            try:
                src = self._factory()
                src.open()
            except Exception as exc:  # any failure to open is a status, never a crash
                self._fail(f"open failed: {exc}")
                return None
            cal = self.calibration
            size = (src.intrinsics.width_px, src.intrinsics.height_px) if src.intrinsics else None
            if cal is not None and size != (cal.intrinsics.width_px, cal.intrinsics.height_px):
                with contextlib.suppress(Exception):
                    src.close()
                self._fail(f"calibration file is for another image size than {size}")
                return None
            if self.status == CameraStatus.DISCONNECTED:
                self.reconnects += 1
            self._src, self._last_frame_s = src, now
            self.status, self.detail = CameraStatus.STALLED, "opened, waiting for frames"
        try:
            frame = self._src.read(timeout_s)
        except Exception as exc:
            self._fail(str(exc))
            return None
        now = self._clock()
        if frame is None or frame.seq == self._returned_seq:
            quiet_ms = (now - self._last_frame_s) * 1000.0
            if quiet_ms > self.cfg.reconnect_after_ms:
                self._fail(f"no frame for {quiet_ms:.0f} ms")
            elif quiet_ms > self.cfg.stall_after_ms:
                self.status, self.detail = CameraStatus.STALLED, f"no frame for {quiet_ms:.0f} ms"
            return None
        self._last_frame_s = now
        self._returned_seq = frame.seq
        if self.calibration is not None:
            frame = self.calibration.apply(frame)
        self.latest = frame
        self.frames += 1
        self.status, self.detail = CameraStatus.STREAMING, ""
        return frame

    @property
    def intrinsics(self) -> Intrinsics | None:
        if self._src is None:
            return None
        return self.calibration.intrinsics if self.calibration else self._src.intrinsics

    def close(self) -> None:
        if self._src is not None:
            self._src.close()
        self._src = None
        self.status = CameraStatus.STOPPED


def source_factory(cfg: CameraConfig) -> Callable[[], FrameSource]:
    """Build the configured source type."""
    if cfg.type == "shm":
        from needled.vision.shm import ShmSource  # beside this module: it subclasses FrameSource

        if not cfg.shm_path:
            raise ValueError("camera type 'shm' needs [vision.camera] shm_path")
        path = cfg.shm_path
        return lambda: ShmSource(path)
    if cfg.type == "uvc":
        return lambda: UvcSource(cfg)
    if cfg.type == "realsense":
        return lambda: RealSenseSource(cfg)
    if not cfg.replay_path:
        raise ValueError("camera type 'replay' needs [vision.camera] replay_path")
    from needled.vision.rsfile import RealSenseFileSource, is_realsense_file

    if is_realsense_file(cfg.replay_path):
        return lambda: RealSenseFileSource(cfg.replay_path, cfg.replay_loop)
    return lambda: ReplaySource(cfg.replay_path, cfg.replay_loop)


def build_camera(vcfg: VisionConfig) -> Camera:
    """The configured camera, ready for ``VisionPipeline`` (the daemon's one call), with its
    calibration file when the config names one (CalibrationFileError if it is unusable)."""
    path = vcfg.camera.calibration_path
    cal = CameraCalibration.load(Path(path)) if path else None
    if cal is not None:
        log.info(
            "camera calibration loaded", extra={"path": path, "rms_px": cal.reprojection_rms_px}
        )
    return Camera(source_factory(vcfg.camera), vcfg.camera, calibration=cal)
