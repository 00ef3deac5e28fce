"""Frame sources and the reconnecting camera wrapper."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from needled.vision.camera import (
    Camera,
    CameraError,
    CameraStatus,
    FrameSource,
    ReplaySource,
    SimSource,
    source_factory,
)
from needled.vision.frame import Frame, Intrinsics
from needled.vision.record import Recorder
from needled.vision.settings import CameraConfig, SimCameraConfig

INTR = Intrinsics(8, 6, 10.0, 10.0, 4.0, 3.0)


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class ScriptedSource(FrameSource):
    """Returns frames from a script: a Frame, None (timeout) or an exception to raise."""

    opened = 0

    def __init__(self, script: list[object], clock: FakeClock) -> None:
        self.script = script
        self.clock = clock
        self.intrinsics = INTR

    def open(self) -> None:
        ScriptedSource.opened += 1
        if self.script and isinstance(self.script[0], OSError):
            raise self.script.pop(0)  # type: ignore[misc]

    def read(self, timeout_s: float) -> Frame | None:
        self.clock.t += 0.1
        item = self.script.pop(0) if self.script else None
        if isinstance(item, Exception):
            raise item
        return item  # type: ignore[return-value]

    def close(self) -> None:
        pass


def _frame(seq: int) -> Frame:
    return Frame(seq, float(seq), np.zeros((6, 8, 3), np.uint8), None, INTR)


def test_fresh_frames_are_returned_once_latest_stays() -> None:
    clock = FakeClock()
    script: list[object] = [_frame(1), _frame(1), _frame(2)]
    cam = Camera(lambda: ScriptedSource(script, clock), CameraConfig(), clock)
    assert cam.read_fresh(0.1).seq == 1  # type: ignore[union-attr]
    assert cam.read_fresh(0.1) is None  # the same frame again is not fresh
    assert cam.latest is not None and cam.latest.seq == 1
    assert cam.read_fresh(0.1).seq == 2  # type: ignore[union-attr]
    assert cam.status == CameraStatus.STREAMING


def test_a_vanishing_camera_is_a_status_then_reconnects() -> None:
    clock = FakeClock()
    script: list[object] = [_frame(1), CameraError("unplugged"), OSError("no device"), _frame(5)]
    cfg = CameraConfig(reconnect_interval_ms=500.0)
    cam = Camera(lambda: ScriptedSource(script, clock), cfg, clock)
    assert cam.read_fresh(0.0) is not None
    assert cam.read_fresh(0.0) is None and cam.status == CameraStatus.DISCONNECTED
    assert "unplugged" in cam.detail
    clock.t += 0.6
    assert cam.read_fresh(0.0) is None and "open failed" in cam.detail  # still gone
    clock.t += 0.6
    frame = cam.read_fresh(0.0)
    assert frame is not None and frame.seq == 5
    assert cam.status == CameraStatus.STREAMING and cam.reconnects == 1


def test_a_quiet_camera_stalls_then_is_reopened() -> None:
    clock = FakeClock()
    script: list[object] = [_frame(1)] + [None] * 30
    cfg = CameraConfig(stall_after_ms=250.0, reconnect_after_ms=1000.0)
    cam = Camera(lambda: ScriptedSource(script, clock), cfg, clock)
    cam.read_fresh(0.0)
    statuses = [cam.read_fresh(0.0) or cam.status for _ in range(12)]
    assert CameraStatus.STALLED in statuses and CameraStatus.DISCONNECTED in statuses


def test_sim_source_paces_drops_and_delays(renderer_factory) -> None:
    r = renderer_factory()
    cfg = SimCameraConfig(fps_hz=60.0, drop_probability=0.3, latency_ms=5.0)
    src = SimSource(r, cfg, lambda: {"Joint_1_1": 0.01}, seed=4)
    src.open()
    seqs = []
    for _ in range(12):
        f = src.read(1.0)
        assert f is not None
        seqs.append(f.seq)
    gaps = np.diff(seqs)
    assert (gaps >= 1).all() and (gaps > 1).any()  # dropped frames leave sequence gaps


def test_record_then_replay_gives_the_same_frames(tmp_path, renderer_factory) -> None:
    r = renderer_factory()
    frames = [r.render(k / 30.0, lambda t: {}, k) for k in range(3)]
    with Recorder(tmp_path / "rec", "sim") as rec:
        for f in frames:
            rec.write(f)
    src = ReplaySource(tmp_path / "rec", loop=False)
    src.open()
    assert src.intrinsics == frames[0].intrinsics
    for f in frames:
        g = src.read(1.0)
        assert g is not None and g.seq == f.seq
        assert np.array_equal(g.colour_bgr, f.colour_bgr)
        assert np.array_equal(g.depth, f.depth)
    assert src.read(0.01) is None
    with pytest.raises(FileExistsError), Recorder(tmp_path / "rec", "sim"):
        pass


def test_factory_needs_what_each_type_needs() -> None:
    with pytest.raises(ValueError):
        source_factory(CameraConfig(type="replay"))
    with pytest.raises(ValueError):
        source_factory(CameraConfig(type="sim"))
    missing = source_factory(CameraConfig(type="replay", replay_path="/nonexistent"))()
    with pytest.raises(CameraError):
        missing.open()


def test_needled_record_writes_a_replayable_folder(tmp_path) -> None:
    from needled.vision import record

    out = tmp_path / "rec"
    assert (
        record.main(
            [
                str(out),
                "--frames",
                "3",
                "--config",
                str(Path(__file__).resolve().parents[2] / "config.toml"),
            ]
        )
        == 0
    )
    src = ReplaySource(out, loop=False)
    src.open()
    frames = [src.read(1.0) for _ in range(3)]
    assert all(f is not None and f.depth is not None for f in frames)
    assert src.intrinsics is not None and src.intrinsics.width_px == 1280
    assert record.main([str(out), "--frames", "1"]) == 2  # never overwrites a recording


def test_missing_hardware_is_a_camera_error_not_a_crash() -> None:
    from needled.vision.camera import RealSenseSource, UvcSource

    cam = Camera(
        lambda: UvcSource(CameraConfig(type="uvc", uvc_device_index=63)), CameraConfig(type="uvc")
    )
    assert cam.read_fresh(0.0) is None and cam.status == CameraStatus.DISCONNECTED
    try:
        import pyrealsense2  # noqa: F401
    except ImportError:
        with pytest.raises(CameraError, match="pyrealsense2"):
            RealSenseSource(CameraConfig(type="realsense")).open()
