"""A tracker held on the wrong disc is dropped once the geometry keeps refusing it."""

from __future__ import annotations

import math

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
