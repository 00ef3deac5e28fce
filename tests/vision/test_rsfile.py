"""librealsense recordings: written through the SDK's software device and recorder, played
back through its pipeline, as the RealSense Viewer would write and read them."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from needled.vision.camera import Camera, CameraError, source_factory
from needled.vision.frame import Frame
from needled.vision.settings import CameraConfig

pytest.importorskip("pyrealsense2")

from needled.vision.rsfile import RealSenseFileSource, RealSenseRecorder


def _frames(renderer_factory, n: int) -> list[Frame]:
    r = renderer_factory()  # the simulated D435i: 1280 x 720, lens distortion, 0.1 mm depth
    return [r.render(k / 30.0, lambda t: {}, 40 + k) for k in range(n)]


def _play(
    path: Path, n: int, end_s: float | None = None
) -> tuple[list[Frame | None], RealSenseFileSource, Frame | None]:
    """``n`` frames of a recording played once, and (with ``end_s``) what one more read
    in that time gives; the source is closed again."""
    src = RealSenseFileSource(path, loop=False)
    src.open()
    try:
        got = [src.read(2.0) for _ in range(n)]
        after = src.read(end_s) if end_s is not None else None
    finally:
        src.close()
    return got, src, after


def _record(path: Path, frames: list[Frame]) -> RealSenseRecorder:
    with RealSenseRecorder(path, "sim") as rec:
        for f in frames:
            rec.write(f)
    return rec


def test_a_recording_plays_back_every_frame_exactly(tmp_path, renderer_factory) -> None:
    frames = _frames(renderer_factory, 8)
    path = tmp_path / "rec.db3"
    rec = _record(path, frames)
    assert rec.count == 8
    # Compressed losslessly: less than the raw 1280 * 720 * 5 bytes a colour + depth pair.
    assert 0 < rec.bytes_written < 8 * 1280 * 720 * 5
    got, src, after = _play(path, 8, end_s=0.5)
    assert after is None  # played once: the end is no frame, not an error
    want, intr = frames[0].intrinsics, src.intrinsics
    assert intr is not None and (intr.width_px, intr.height_px) == (1280, 720)
    # librealsense stores intrinsics as float32.
    assert np.allclose(
        [intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px, *intr.distortion],
        [want.fx_px, want.fy_px, want.cx_px, want.cy_px, *want.distortion],
        rtol=1e-6,
        atol=1e-7,
    )
    assert any(intr.distortion)
    for f, g in zip(frames, got, strict=True):
        assert g is not None and g.seq == f.seq
        assert np.array_equal(g.colour_bgr, f.colour_bgr)
        assert np.array_equal(g.depth, f.depth)
        assert g.depth_unit_mm == pytest.approx(f.depth_unit_mm, rel=1e-6)


def test_playback_is_paced_like_the_camera_and_loops(tmp_path, renderer_factory) -> None:
    frames = _frames(renderer_factory, 6)
    path = tmp_path / "paced.db3"
    _record(path, frames)
    cam_cfg = CameraConfig(type="replay", replay_path=str(path), replay_loop=True)
    cam = Camera(source_factory(cam_cfg), cam_cfg)
    try:
        seqs, arrived = [], []
        deadline = time.monotonic() + 10.0
        while len(seqs) < 12 and time.monotonic() < deadline:
            frame = cam.read_fresh(1.0)
            if frame is not None:
                seqs.append(frame.seq)
                arrived.append(time.monotonic())
    finally:
        cam.close()
    assert len(seqs) == 12, seqs
    assert seqs[:6] == [f.seq for f in frames]
    assert set(seqs[6:]) <= set(seqs[:6])  # looped: the same frames again
    # Recorded 1/30 s apart: eleven intervals take ~370 ms, not the decoder's few ms. Over
    # the whole run, not five intervals: the first frame's hand-over jitters by tens of ms
    # on a busy machine (five took 99.2 ms once, under a full suite).
    assert arrived[-1] - arrived[0] > 0.2


def test_bad_recordings_are_camera_errors(tmp_path, renderer_factory) -> None:
    with pytest.raises(CameraError, match="no such file"):
        RealSenseFileSource(tmp_path / "none.db3").open()
    junk = tmp_path / "junk.db3"
    junk.write_bytes(b"not a recording" * 100)
    with pytest.raises(CameraError):
        RealSenseFileSource(junk).open()
    with pytest.raises(ValueError, match=r"\.db3"):
        RealSenseRecorder(tmp_path / "x.bag", "sim")
    with pytest.raises(FileExistsError), RealSenseRecorder(junk, "sim"):
        pass
    frames = _frames(renderer_factory, 1)
    other = Frame(1, 0.0, frames[0].colour_bgr[:360, :640].copy(), None, frames[0].intrinsics)
    with RealSenseRecorder(tmp_path / "one.db3", "sim") as rec:
        rec.write(frames[0])
        with pytest.raises(ValueError, match="one stream shape"):
            rec.write(other)


def test_needled_record_writes_a_librealsense_file(tmp_path, record_config) -> None:
    from needled.tools import record

    conf = record_config

    out = tmp_path / "sim.db3"
    assert record.main([str(out), "--frames", "3", "--config", str(conf)]) == 0
    frames, _src, _ = _play(out, 3)
    assert all(f is not None and f.depth is not None and f.depth.any() for f in frames)
    assert record.main([str(out), "--frames", "1", "--config", str(conf)]) == 2


def _camera_shaped_recording(path: Path, frames: int) -> None:
    """What a D435 writes itself: colour and depth sensors apart, depth at 848 x 480 with
    its own intrinsics, 15 mm beside the colour camera, frames 1/30 s apart."""
    import pyrealsense2 as rs

    dev = rs.software_device()
    sensors, profiles = [], []
    for uid, (kind, fmt, bpp, (w, h, f)) in enumerate(
        [
            (rs.stream.color, rs.format.bgr8, 3, (1280, 720, 920.0)),
            (rs.stream.depth, rs.format.z16, 2, (848, 480, 430.0)),
        ]
    ):
        sensor = dev.add_sensor(f"sensor {uid}")
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy = w, h, f, f
        intr.ppx, intr.ppy, intr.model, intr.coeffs = w / 2, h / 2, rs.distortion.none, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.fmt, vs.bpp = kind, 0, uid, fmt, bpp
        vs.width, vs.height, vs.fps, vs.intrinsics = w, h, 30, intr
        sensors.append(sensor)
        profiles.append(sensor.add_video_stream(vs))
    sensors[1].add_read_only_option(rs.option.depth_units, 0.001)
    beside = rs.extrinsics()
    beside.rotation, beside.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0.015, 0.0, 0.0]
    profiles[1].register_extrinsics_to(profiles[0], beside)
    recorder = rs.recorder(str(path), dev)
    for sensor, profile in zip(sensors, profiles, strict=True):
        sensor.open(profile)
        sensor.start(rs.frame_queue(1))
    images = [np.full((720, 1280, 3), 90, np.uint8), np.full((480, 848), 400, np.uint16)]
    for k in range(frames):
        for sensor, profile, image in zip(sensors, profiles, images, strict=True):
            frame = rs.software_video_frame()
            frame.pixels, frame.bpp = image, image.itemsize * (3 if image.ndim == 3 else 1)
            frame.stride = image.shape[1] * frame.bpp
            frame.timestamp, frame.domain = 1000.0 + k * 33.3, rs.timestamp_domain.hardware_clock
            frame.frame_number, frame.profile = 10 + k, profile.as_video_stream_profile()
            sensor.on_video_frame(frame)
        time.sleep(1 / 30)
    for sensor in sensors:
        sensor.stop()
        sensor.close()
    del recorder  # the file is complete once the SDK's recorder is released


def test_a_cameras_own_recording_is_aligned_to_colour(tmp_path) -> None:
    path = tmp_path / "d435.db3"
    _camera_shaped_recording(path, 5)
    got, src, _ = _play(path, 5)
    assert src.intrinsics is not None and src.intrinsics.fx_px == pytest.approx(920.0)
    assert [g.seq for g in got if g is not None] == [10, 11, 12, 13, 14]
    for g in got:
        assert g is not None and g.depth is not None and g.depth.shape == (720, 1280)
        assert g.depth_unit_mm == pytest.approx(1.0)
        # A wall at 400 mm seen by the depth camera lands on most of the colour image.
        assert np.median(g.depth[g.depth > 0]) == 400 and (g.depth > 0).mean() > 0.5


def test_a_colour_only_recording_plays_back_without_depth(tmp_path, renderer_factory) -> None:
    """What a colour-only camera (a UVC webcam) records is played back as it was."""
    frames = [
        Frame(f.seq, f.capture_s, f.colour_bgr, None, f.intrinsics)
        for f in _frames(renderer_factory, 3)
    ]
    path = tmp_path / "colour.db3"
    _record(path, frames)
    got, _src, after = _play(path, 3, end_s=0.5)
    assert after is None
    for f, g in zip(frames, got, strict=True):
        assert g is not None and g.seq == f.seq and g.depth is None
        assert np.array_equal(g.colour_bgr, f.colour_bgr)
