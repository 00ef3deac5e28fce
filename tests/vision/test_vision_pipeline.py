"""The vision thread hands measurements to the event loop and survives bad input."""

from __future__ import annotations

import asyncio

import cv2
import numpy as np
import pytest

from needled.events import EventBus
from needled.vision.camera import Camera, FrameSource
from needled.vision.frame import Frame
from needled.vision.pipeline import VISION_JOINTS, VISION_STATUS, VisionPipeline
from needled.vision.settings import CameraConfig, VisionConfig


class ListSource(FrameSource):
    def __init__(self, frames: list[Frame]) -> None:
        self.frames = frames
        self.i = 0
        self.intrinsics = frames[0].intrinsics

    def open(self) -> None:
        pass

    def read(self, timeout_s: float) -> Frame | None:
        if self.i >= len(self.frames):
            return None
        f = self.frames[self.i]
        self.i += 1
        return f

    def close(self) -> None:
        pass


@pytest.mark.asyncio
async def test_pipeline_publishes_joint_measurements(renderer_factory, markers) -> None:
    r = renderer_factory(seed=31, occlusion_probability=0.0)
    q = {"Joint_0": 0.1, "Joint_1_1": -0.01, "Joint_3_1": 0.02, "Joint_1_2": 0.005}
    frames = [r.render(k / 30.0, lambda t: q, k) for k in (0, 1, 2, 4, 5, 6)]  # 3 dropped
    bus = EventBus()
    sub = bus.subscribe("vision")
    cfg = VisionConfig(jpeg_max_hz=100.0)
    cam = Camera(lambda: ListSource(frames), CameraConfig())
    pipe = VisionPipeline(cfg, cam, markers, bus)
    await pipe.start()
    got = []
    status = None
    async with asyncio.timeout(20):
        while len(got) < len(frames) or status is None or status.frames < len(frames):
            ev = await sub.get()
            if ev.topic == VISION_JOINTS.name:
                got.append(ev.payload)
            elif ev.topic == VISION_STATUS.name:
                status = ev.payload
    await pipe.stop()
    assert [m.seq for m in got] == [0, 1, 2, 4, 5, 6]
    last = got[-1]
    for joint, value in q.items():
        r_ = last.reading(joint)
        assert r_ is not None and r_.valid
        tol = 0.002 if r_.revolute else 0.0003  # rad, m
        assert abs(r_.q - value) < tol, joint
    assert status.dropped_frames == 1 and status.errors == 0
    jpeg = pipe.latest_jpeg
    assert jpeg is not None and jpeg[:2] == b"\xff\xd8"
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (360, 640, 3)


@pytest.mark.asyncio
async def test_a_bad_frame_is_counted_not_fatal(renderer_factory, markers) -> None:
    r = renderer_factory(seed=32, occlusion_probability=0.0)
    good = r.render(0.0, lambda t: {}, 0)
    # float64 pixels: OpenCV refuses them, so processing this frame raises.
    bad = Frame(1, 0.1, np.zeros((720, 1280, 3), np.float64), None, good.intrinsics)
    later = r.render(0.2, lambda t: {}, 2)
    bus = EventBus()
    sub = bus.subscribe("vision.joints")
    pipe = VisionPipeline(
        VisionConfig(jpeg_max_hz=0.0),
        Camera(lambda: ListSource([good, bad, later]), CameraConfig()),
        markers,
        bus,
    )
    await pipe.start()
    async with asyncio.timeout(20):
        seqs = [(await sub.get()).payload.seq for _ in range(2)]
    await pipe.stop()
    assert seqs == [0, 2] and pipe.error is None


@pytest.mark.asyncio
async def test_a_config_that_cannot_work_is_reported_not_silent(renderer_factory, markers) -> None:
    good = renderer_factory(seed=33).render(0.0, lambda t: {}, 0)
    cfg = VisionConfig.model_validate({"colours": {"red": {"hue_min_deg": 340, "hue_max_deg": 16}}})
    bus = EventBus()
    sub = bus.subscribe("vision.status")
    pipe = VisionPipeline(cfg, Camera(lambda: ListSource([good]), CameraConfig()), markers, bus)
    await pipe.start()
    async with asyncio.timeout(20):
        status = (await sub.get()).payload
    await pipe.stop()
    # No band for the green/blue/yellow markers: the thread stops and says why.
    assert status.camera == "error" and "colour" in status.detail
    assert pipe.error is not None


@pytest.mark.asyncio
async def test_simulated_camera_end_to_end_in_real_time(markers, tmp_path) -> None:
    """The simulator's camera (its renderer process and frame ring) into the pipeline, read
    as a device through shared memory."""
    from needled.sim.camera import CameraSpec, SimCamera, TruthShare
    from needled.sim.settings import SimCameraConfig
    from needled.vision.camera import build_camera

    sim = SimCameraConfig(latency_ms=40.0, drop_probability=0.0)
    truth = {"Joint_0": -0.2, "Joint_1_1": 0.012, "Joint_3_1": -0.008, "Joint_1_2": 0.01}
    ring = tmp_path / "frames"
    share = TruthShare(list(truth))
    share.write(truth)
    device = SimCamera(CameraSpec(sim, markers.urdf_text, 5), share, ring)
    device.start()
    vcfg = VisionConfig()
    vcfg = vcfg.model_copy(
        update={"camera": vcfg.camera.model_copy(update={"type": "shm", "shm_path": str(ring)})}
    )
    camera = build_camera(vcfg)
    bus = EventBus()
    sub = bus.subscribe("vision.joints")
    pipe = VisionPipeline(vcfg, camera, markers, bus)
    await pipe.start()
    try:
        async with asyncio.timeout(30):
            got = [(await sub.get()).payload for _ in range(8)]
    finally:
        await pipe.stop()
        device.stop()
    assert camera.status.value == "stopped"
    last = got[-1]
    assert last.latency_ms >= 40.0  # delivered after the simulated transport delay
    assert [m.seq for m in got] == sorted(m.seq for m in got)
    for joint, value in truth.items():
        r = last.reading(joint)
        assert r is not None and r.valid
        assert abs(r.q - value) < (0.003 if r.revolute else 0.0003), joint


@pytest.mark.asyncio
async def test_depth_images_are_handed_over_as_asked(renderer_factory, markers) -> None:
    """Identification asks the vision thread for depth images (the base plate's plane): it
    gets copies of the next ones; from a camera with no depth, none at once."""
    r = renderer_factory(seed=33, occlusion_probability=0.0)
    frames = [r.render(k / 30.0, lambda t: {}, k) for k in range(40)]
    pipe = VisionPipeline(
        VisionConfig(), Camera(lambda: ListSource(frames), CameraConfig()), markers, EventBus()
    )
    await pipe.start()
    try:
        views = await pipe.depth_views(3, timeout_s=10.0)
    finally:
        await pipe.stop()
    assert len(views) == 3
    for v in views:
        match = [f for f in frames if f.depth is not None and np.array_equal(f.depth, v.depth)]
        assert match and all(v.depth is not f.depth for f in match)
        assert v.intrinsics == frames[0].intrinsics
    colour_only = [
        Frame(k, k / 30.0, f.colour_bgr, None, f.intrinsics) for k, f in enumerate(frames)
    ]
    pipe = VisionPipeline(
        VisionConfig(), Camera(lambda: ListSource(colour_only), CameraConfig()), markers, EventBus()
    )
    await pipe.start()
    try:
        assert await pipe.depth_views(2, timeout_s=5.0) == []
    finally:
        await pipe.stop()
