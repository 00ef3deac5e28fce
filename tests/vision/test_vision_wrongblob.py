"""A tracker held on the wrong disc is dropped once the geometry keeps refusing it."""

from __future__ import annotations

import dataclasses
import math

import pytest

from needled.vision.measure import JointReading
from needled.vision.track import Observation, RoiKalmanTracker
from needled.vision.wrongblob import WrongBlobWatch

PAIRS = {"Joint_3_1": [("Joint_3_1", "Ref_2")], "Joint_4_1": [("Joint_4_1", "Joint_3_1")]}


def _reading(joint: str, valid: bool, residual_mm: float = 89.0) -> JointReading:
    return JointReading(joint, 0.0, 1e-4, False, 50.0, 0.1, 1, valid, residual_mm=residual_mm)


def _obs(*coasting: str) -> dict[str, Observation]:
    names = ("Joint_3_1", "Ref_2", "Joint_4_1")
    return {
        n: Observation(n, 0.0, 0.0, 0.1, 5.0, 400.0, 0.5, "coast" if n in coasting else "ok")
        for n in names
    }


def test_the_marker_no_accepted_reading_vouches_for_is_dropped_after_its_frames() -> None:
    watch = WrongBlobWatch(PAIRS, frames=3, residual_mm=10.0)
    frame = [_reading("Joint_3_1", True), _reading("Joint_4_1", False)]
    assert watch.update(frame, _obs()) == []
    assert watch.update(frame, _obs()) == []
    assert watch.update(frame, _obs()) == ["Joint_4_1"]  # the hub: Joint_3_1 is vouched for
    assert watch.update(frame, _obs()) == []  # counted afresh: 1
    # Its reference coasting (at rest it often does) while its own reading stays valid.
    assert watch.update(frame, _obs("Joint_3_1")) == []
    assert watch.update(frame, _obs("Joint_3_1")) == ["Joint_4_1"]


def test_no_verdict_where_it_is_predicted_unvouched_near_the_model_or_recovers() -> None:
    watch = WrongBlobWatch(PAIRS, frames=2, residual_mm=10.0)
    refused = [_reading("Joint_3_1", True), _reading("Joint_4_1", False)]
    both_refused = [_reading("Joint_3_1", False), _reading("Joint_4_1", False)]
    # The suspect itself predicted this frame: its track holds no disc to leave alone.
    assert watch.update(refused, _obs("Joint_4_1")) == []
    assert watch.update(refused, _obs("Joint_4_1")) == []
    # Nobody vouches for Joint_3_1 either: which disc is wrong is not known.
    assert watch.update(both_refused, _obs()) == []
    assert watch.update(both_refused, _obs()) == []
    # Refused by a model error's few millimetres (identification must see those markers).
    small = [_reading("Joint_3_1", True), _reading("Joint_4_1", False, residual_mm=2.0)]
    assert watch.update(small, _obs()) == []
    assert watch.update(small, _obs()) == []
    # One refused frame, then accepted: the count starts again.
    assert watch.update(refused, _obs()) == []
    assert watch.update([_reading("Joint_3_1", True), _reading("Joint_4_1", True)], _obs()) == []
    assert watch.update(refused, _obs()) == []


def test_a_dropped_blob_is_not_taken_again_until_its_hold_ends(
    renderer_factory, classes, bands, vcfg
) -> None:
    r = renderer_factory(seed=26, occlusion_probability=0.0)
    tcfg = vcfg.track.model_copy(update={"search_every_frames": 1, "false_blob_hold_s": 0.5})
    tracker = RoiKalmanTracker(classes, bands, vcfg.detect, vcfg.measure, tcfg)
    first = tracker.update(r.render(0.0, lambda t: {}, 0))["Ref_2"]
    tracker.reject("Ref_2", 0.0)
    assert "Ref_2" not in tracker.tracks and tracker.rejected == 1
    held = [tracker.update(r.render(k / 30.0, lambda t: {}, k)) for k in range(1, 10)]
    assert all("Ref_2" not in seen for seen in held)  # searched for, that blob left out
    back = tracker.update(r.render(0.6, lambda t: {}, 18))["Ref_2"]
    assert math.hypot(back.u_px - first.u_px, back.v_px - first.v_px) < 0.5


def _hub_box(frame, bands, vcfg, markers) -> tuple[int, int, int, int]:
    from needled.vision.detect import detect_colour

    spec = next(s for s in markers.specs if s.name == "Joint_4_1")
    (det,) = detect_colour(frame, bands.classify_rgba(spec.rgba), bands, vcfg.detect, vcfg.measure)
    x, y, w, h = det.bbox
    return x - 3, y - 3, w + 6, h + 6


def _frames_with_a_false_hub(r, bands, vcfg, markers, push_m: float, shift_px: int):
    """90 frames at rest, the needle pushed ``push_m``: from frame 10 a copy of the hub's
    disc (its pixels and depth: a cap on a box) ``shift_px`` to the left of it, and the hub
    itself hidden (a finger over it) in frames 10-29."""
    from needled.sim.needle import NEEDLE_IN_GUIDES

    q = {"Joint_1_1": 0.005, "Joint_4_1": push_m, NEEDLE_IN_GUIDES: 1.0}
    frames = []
    for k in range(90):
        f = r.render(k / 30.0, lambda t: q, k)
        if k == 0:
            x, y, w, h = _hub_box(f, bands, vcfg, markers)
            hub_bgr = f.colour_bgr[y : y + h, x : x + w].copy()
            hub_depth = f.depth[y : y + h, x : x + w].copy()
            cx = x - shift_px
            assert cx >= 0
        colour, depth = f.colour_bgr.copy(), f.depth.copy()
        if k >= 10:
            colour[y : y + h, cx : cx + w] = hub_bgr
            depth[y : y + h, cx : cx + w] = hub_depth
        if 10 <= k < 30:
            colour[y : y + h, x : x + w] = (90, 90, 90)
        frames.append(dataclasses.replace(f, colour_bgr=colour, depth=depth))
    return frames


async def _run_pipeline(frames, markers, vcfg, on_reading=None):
    import asyncio

    from needled.events import EventBus
    from needled.vision.camera import Camera
    from needled.vision.pipeline import VISION_JOINTS, VisionPipeline
    from needled.vision.settings import CameraConfig

    from .test_vision_pipeline import ListSource

    bus = EventBus()
    sub = bus.subscribe(VISION_JOINTS.name, maxsize=200)
    pipe = VisionPipeline(vcfg, Camera(lambda: ListSource(frames), CameraConfig()), markers, bus)
    await pipe.start()
    got = []
    try:
        async with asyncio.timeout(60):
            for _ in frames:
                m = (await sub.get()).payload
                got.append(m)
                if on_reading is not None:
                    on_reading(bus, m.reading("Joint_4_1"))
    finally:
        await pipe.stop()
    return [m.reading("Joint_4_1") for m in got]


@pytest.mark.asyncio
async def test_the_camera_drops_a_disc_its_geometry_refutes_and_finds_the_hub_again(
    renderer_factory, markers, bands, vcfg, caplog: pytest.LogCaptureFixture
) -> None:
    """As in bench targets (robot 2001): the hub hidden a moment, a disc of its colour and
    size taken for it, farther from the Joint_3_1 disc than any push puts the hub. No
    reading of the push is valid there, the track is dropped, the hub read again."""
    import logging

    push_m = 0.03
    frames = _frames_with_a_false_hub(
        renderer_factory(seed=34, occlusion_probability=0.0), bands, vcfg, markers, push_m, 420
    )
    with caplog.at_level(logging.WARNING, logger="needled.vision"):
        readings = await _run_pipeline(frames, markers, vcfg)
    wrong = [x for x in readings if x is not None and x.valid and abs(x.q - push_m) > 0.002]
    assert not wrong, [(x.q, x.residual_mm) for x in wrong]
    dropped = [rec for rec in caplog.records if "track dropped" in rec.getMessage()]
    assert dropped and all(getattr(rec, "marker", None) == "Joint_4_1" for rec in dropped)
    last = readings[-1]
    assert last is not None and last.measured and abs(last.q - push_m) < 0.001


@pytest.mark.asyncio
async def test_a_disc_the_procedure_refutes_is_dropped_when_it_says_so(
    renderer_factory, markers, bands, vcfg
) -> None:
    """The same disc where a push would put the hub (a valid reading of a 5 mm push, the
    camera's geometry cannot tell): the procedure's witnesses can (hubcheck.py) and say so
    on the bus; the tracker lets the disc go and finds the hub."""
    from needled.vision.pipeline import VISION_REJECT

    push_m = 0.03
    frames = _frames_with_a_false_hub(
        renderer_factory(seed=34, occlusion_probability=0.0), bands, vcfg, markers, push_m, 240
    )
    told = []

    def judge(bus, reading) -> None:
        if reading is not None and reading.valid and abs(reading.q - push_m) > 0.002 and not told:
            told.append(reading.q)
            bus.publish(VISION_REJECT, "Joint_4_1")

    readings = await _run_pipeline(frames, markers, vcfg, judge)
    assert told  # the disc was taken for the hub, and read as a push within its range
    last = readings[-1]
    assert last is not None and last.measured and abs(last.q - push_m) < 0.001
