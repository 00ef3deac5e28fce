"""Frame sources and the reconnecting camera wrapper."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from needled.sim.camera import CameraSpec, SimCamera, TruthShare
from needled.sim.settings import SimCameraConfig
from needled.vision.camera import (
    Camera,
    CameraError,
    CameraStatus,
    FrameSource,
    ReplaySource,
    source_factory,
)
from needled.vision.frame import Frame, Intrinsics
from needled.vision.record import Recorder
from needled.vision.settings import CameraConfig
from needled.vision.shm import FrameRingWriter, ShmSource

INTR = Intrinsics(8, 6, 10.0, 10.0, 4.0, 3.0)
# The simulated robot at rest, as the simulator's truth share tells its camera.
REST = {"Joint_0": 0.0, "Joint_1_1": 0.01, "Joint_3_1": 0.0, "Joint_1_2": 0.0}


@contextlib.contextmanager
def _sim_camera(
    markers: Any, ring: Path, cfg: SimCameraConfig
) -> Iterator[tuple[SimCamera, TruthShare, ShmSource]]:
    """The simulator's camera process writing ``ring`` (the robot at rest), and a reader of
    the ring opened on the daemon's side; the reader closed, then the process stopped."""
    truth = TruthShare(list(REST))
    truth.write(REST)
    cam = SimCamera(CameraSpec(cfg, markers.urdf_text, 4), truth, ring)
    cam.start()
    try:
        assert cam.wait_ready(30.0) and cam.error is None
        src = ShmSource(ring)
        src.open()
        try:
            yield cam, truth, src
        finally:
            src.close()
    finally:
        cam.stop()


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


def test_the_sim_camera_reaches_vision_through_shared_memory(markers, tmp_path) -> None:
    """The simulator's camera process side writes the ring; the daemon's side reads it as a
    device: its own intrinsics from the header, paced frames, drops leaving seq gaps."""
    ring = tmp_path / "frames"
    missing = ShmSource(ring)
    with pytest.raises(CameraError, match="no camera"):
        missing.open()  # no camera process yet: a device that is not plugged in
    cfg = SimCameraConfig(fps_hz=60.0, drop_probability=0.3, latency_ms=5.0)
    with _sim_camera(markers, ring, cfg) as (_cam, _truth, src):
        assert src.intrinsics is not None and src.intrinsics.fx_px == cfg.fx_px
        seqs, stamps = [], []
        for _ in range(12):
            f = src.read(1.0)
            assert f is not None and f.colour_bgr.shape == (cfg.height_px, cfg.width_px, 3)
            assert f.depth is not None and f.depth.any()
            seqs.append(f.seq)
            stamps.append(f.capture_s)
    gaps = np.diff(seqs)
    assert (gaps >= 1).all() and (gaps > 1).any()  # dropped frames leave sequence gaps
    assert (np.diff(stamps) > 0).all()
    assert not ring.exists()  # the camera process removes its ring when it stops


def test_a_frame_overwritten_while_copied_is_never_returned(tmp_path) -> None:
    """The ring's sequence lock: a slot rewritten under the reader is dropped, not mixed."""
    intr = Intrinsics(8, 6, 10.0, 10.0, 4.0, 3.0)
    w = FrameRingWriter(tmp_path / "ring", intr, 1.0)
    src = ShmSource(tmp_path / "ring")
    src.open()
    w.publish(0, 1.0, np.full((6, 8, 3), 7, np.uint8), None)
    f = src.read(0.1)
    assert f is not None and f.seq == 0 and (f.colour_bgr == 7).all()
    # Seq 3 shares slot 0: stamp its start only, as a writer caught mid-frame would.
    import struct

    from needled.vision import shm

    struct.pack_into("<q", w._mm, shm._HEADER_BYTES, 3)
    struct.pack_into("<q", w._mm, shm._LATEST_OFFSET, 3)
    assert src.read(0.01) is None
    w.close()


def test_record_then_replay_gives_the_same_frames(tmp_path, renderer_factory) -> None:
    r = renderer_factory()
    frames = [r.render(k / 30.0, lambda t: {}, k) for k in range(6)]
    sizes = {}
    for level in (0, 6):
        folder = tmp_path / f"rec{level}"
        # Encoded on worker threads, at most 2 waiting: the index keeps the frames' order.
        with Recorder(folder, "sim", png_compression=level, workers=3, max_pending=2) as rec:
            for f in frames:
                rec.write(f)
        sizes[level] = rec.bytes_written
        src = ReplaySource(folder, loop=False)
        src.open()
        assert src.intrinsics == frames[0].intrinsics
        for f in frames:  # lossless at any level
            g = src.read(1.0)
            assert g is not None and g.seq == f.seq
            assert np.array_equal(g.colour_bgr, f.colour_bgr)
            assert np.array_equal(g.depth, f.depth)
        assert src.read(0.01) is None
    assert sizes[6] < 0.8 * sizes[0], sizes
    with pytest.raises(FileExistsError), Recorder(tmp_path / "rec0", "sim"):
        pass
    with pytest.raises(ValueError, match="not 0-9"):
        Recorder(tmp_path / "x", "sim", png_compression=10)


def test_factory_needs_what_each_type_needs() -> None:
    with pytest.raises(ValueError):
        source_factory(CameraConfig(type="replay"))
    with pytest.raises(ValueError):
        source_factory(CameraConfig(type="shm"))
    missing = source_factory(CameraConfig(type="replay", replay_path="/nonexistent"))()
    with pytest.raises(CameraError):
        missing.open()


def test_needled_record_writes_a_replayable_folder(tmp_path, record_config) -> None:
    """In simulation ``needled record`` switches the simulator on, records its camera and
    switches it off again."""
    from needled.tools import record

    conf = record_config
    out = tmp_path / "rec"
    assert record.main([str(out), "--frames", "3", "--config", str(conf)]) == 0
    assert not (tmp_path / "sim" / "sim.json").exists()  # switched off again
    src = ReplaySource(out, loop=False)
    src.open()
    frames = [src.read(1.0) for _ in range(3)]
    assert all(f is not None and f.depth is not None for f in frames)
    assert src.intrinsics is not None and src.intrinsics.width_px == 1280
    # Never overwrites a recording.
    assert record.main([str(out), "--frames", "1", "--config", str(conf)]) == 2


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


def test_realsense_stamps_follow_their_clock_domain() -> None:
    """A hardware-clock stamp (the camera's own ms counter) is not a wall time: read as one
    it made every frame look ~its uptime old."""
    from needled.vision.camera import capture_monotonic_s

    wall, mono = 1_765_000_000.0, 5_000.0
    # The host's wall clock, 40 ms ago: 40 ms old on the monotonic clock.
    t = capture_monotonic_s((wall - 0.040) * 1000.0, "timestamp_domain.system_time", wall, mono)
    assert t == pytest.approx(mono - 0.040)
    t = capture_monotonic_s((wall - 0.040) * 1000.0, "timestamp_domain.global_time", wall, mono)
    assert t == pytest.approx(mono - 0.040)
    # The camera's counter at 123 s after its start: stamped at arrival, not 56 years old.
    assert capture_monotonic_s(123_000.0, "timestamp_domain.hardware_clock", wall, mono) == mono
    # A host clock step never makes a frame older than 1 s or newer than now.
    assert capture_monotonic_s((wall + 5.0) * 1000.0, "system_time", wall, mono) == mono
    assert capture_monotonic_s((wall - 9.0) * 1000.0, "system_time", wall, mono) == mono - 1.0


def test_the_ring_reader_sleeps_until_the_writer_s_next_frame_is_due(tmp_path) -> None:
    """The reader learns the writer's schedule from its stamps (per sequence number, so a
    reader that skips frames still expects the next one a period on), and falls back to
    polling where the stamps are not on its clock."""
    from needled.vision import shm

    src = ShmSource(tmp_path / "ring")
    assert src.next_due_s() is None  # nothing seen yet: poll
    # Frames 10, 11, 13, 14 exposed every 33 ms (12 skipped), each seen 8-12 ms later.
    for seq, seen_after in ((10, 0.012), (11, 0.009), (13, 0.008), (14, 0.010)):
        capture = 50.0 + 0.033 * seq
        src._seen.append((seq, capture, capture + seen_after))
    due = src.next_due_s()
    assert due == pytest.approx(50.0 + 0.033 * 15 + 0.008)
    # Stamps from another clock (seen before they were exposed): no schedule.
    src._seen.clear()
    for seq in range(4):
        src._seen.append((seq, 1e6 + 0.033 * seq, 10.0 + 0.033 * seq))
    assert src.next_due_s() is None
    # A live writer: every frame is still read, in order, with the schedule in use.
    w = FrameRingWriter(tmp_path / "live", INTR, 1.0)
    live = ShmSource(tmp_path / "live")
    live.open()

    def write() -> None:
        for k in range(12):
            time.sleep(0.02)
            w.publish(k, time.monotonic(), np.full((6, 8, 3), k, np.uint8), None)

    writer = threading.Thread(target=write)
    writer.start()
    got: list[int] = []
    while not got or got[-1] < 11:
        f = live.read(1.0)
        assert f is not None, f"no frame after {got}"
        got.append(f.seq)
    writer.join()
    # In order, none twice; a reader that overslept its schedule would skip frames (one
    # is allowed for a loaded machine descheduling this thread past two periods).
    assert got == sorted(set(got)) and len(got) >= 11, got
    assert live.next_due_s() is not None
    assert shm._EARLY_S < 0.02  # wakes before a frame of this writer is due
    w.close()


def test_a_renderer_woken_late_stamps_the_exposure_it_made(markers, tmp_path) -> None:
    """A starved camera process (stopped 400 ms, as a loaded PC holds it) renders the joints
    of when it woke, and stamps its frame then: stamped with the slot it missed, the frame
    showed joints newer than its stamp (in motion, off by the motion meanwhile) and looked
    400 ms staler than it was."""
    cfg = SimCameraConfig(fps_hz=30.0, drop_probability=0.0)
    after: list[Frame] = []
    with _sim_camera(markers, tmp_path / "frames", cfg) as (cam, truth, src):
        assert cam.pid is not None
        first, second = src.read(1.0), src.read(1.0)
        assert first is not None and second is not None
        os.kill(cam.pid, signal.SIGSTOP)
        time.sleep(0.1)
        # The robot moves while the camera cannot look: the next frame shows the new pose.
        moved_s = time.monotonic()
        truth.write({**REST, "Joint_1_1": 0.03})
        time.sleep(0.3)
        resumed_s = time.monotonic()
        os.kill(cam.pid, signal.SIGCONT)
        until = resumed_s + 0.6
        while time.monotonic() < until:
            f = src.read(0.2)
            if f is not None and f.seq > second.seq:
                after.append(f)

    def changed(f: Frame) -> float:
        """The fraction of pixels far from the first frame's (beyond the sensor's noise)."""
        diff = np.abs(f.colour_bgr.astype(np.int16) - first.colour_bgr).max(axis=2)
        return float((diff > 40).mean())

    noise = changed(second)  # the same pose, two exposures: the sensor's noise
    # The new pose moves ~2 % of the pixels; two exposures of one pose: none (seen 0.0).
    moved = [f for f in after if changed(f) > max(3.0 * noise, 0.002)]
    assert moved, ([changed(f) for f in after], noise)
    # Every frame that shows the new pose was exposed after the pose changed (its stamp is
    # the exposure's middle), and the camera carried on once woken.
    exposed = [round(f.capture_s + cfg.exposure_ms / 2000.0 - moved_s, 3) for f in moved]
    assert min(exposed) >= 0.0, exposed
    assert all(f.capture_s + cfg.exposure_ms / 2000.0 >= resumed_s for f in moved), exposed


def test_the_sim_camera_keeps_its_rate_through_a_latency_longer_than_its_period(
    markers, tmp_path
) -> None:
    """Frames wait out the transport's latency (45 ms) without holding back the next
    exposure (every 33 ms at 30 fps): waited for in line, the camera ran at 22 fps."""
    cfg = SimCameraConfig(fps_hz=30.0, drop_probability=0.0, latency_ms=45.0)
    assert cfg.latency_ms > 1000.0 / cfg.fps_hz
    seqs: list[int] = []
    waited_s: list[float] = []
    with _sim_camera(markers, tmp_path / "frames", cfg) as (_cam, _truth, src):
        assert src.read(1.0) is not None
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:
            f = src.read(0.5)
            if f is not None:
                seqs.append(f.seq)
                # From the exposure's end (its truth read) to this reader.
                waited_s.append(time.monotonic() - f.capture_s - cfg.exposure_ms / 2000.0)
    rate_hz = (seqs[-1] - seqs[0]) / 3.0
    assert rate_hz >= 0.9 * cfg.fps_hz, rate_hz
    # ... and no frame arrived before its latency was out (a millisecond of clock reading).
    assert min(waited_s) >= cfg.latency_ms / 1000.0 - 0.001, min(waited_s)
