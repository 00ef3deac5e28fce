"""Whether the disc read as the needle's hub is where the robot's other markers put it.

The hub's push is read from one pair, its distance to the Joint_3_1 marker: any disc of the
hub's colour and size at a distance within the push's range reads as a push, a wrong one
(a cap on the drape taken for the hub while a finger hid it: tests/vision/
test_vision_wrongblob.py). While the clinician pushes, the robot stands at its plan, so the
model, at the plan's joints with the push read, puts the hub at a known distance from every
other marker the camera sees; a disc that is not the hub is off by centimetres from most of
them. The model's own error (an as-built robot, before identification) is a few mm at most.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from needled.vision.markers import MarkerModel
from needled.vision.pipeline import JointMeasurement


class HubWitness:
    def __init__(
        self,
        robot_model: Callable[[], Any],
        hub: str,
        partner: str | None,
        tolerance_mm: float,
    ) -> None:
        """``robot_model`` gives the kinematics' current model (identification replaces
        it); ``partner`` is the hub pair's other marker, which the reading itself fits."""
        self._robot_model = robot_model
        self._hub = hub
        self._skip = {hub} | ({partner} if partner else set())
        self.tolerance_mm = tolerance_mm
        self._markers: MarkerModel | None = None
        self._built_from: object = None

    def _model(self) -> MarkerModel | None:
        robot = self._robot_model()
        if robot is None:
            return None
        if robot is not self._built_from:
            self._markers, self._built_from = MarkerModel.from_robot_model(robot), robot
        return self._markers

    def refutes(self, m: JointMeasurement, push_m: float, pose: Mapping[str, float]) -> bool:
        """More of the markers seen this frame disagree with the hub's place than agree."""
        markers = self._model()
        if markers is None:
            return False
        hidden = set(m.markers_hidden)
        seen = {n: (x, y, z) for n, x, y, z in m.marker_points_mm if n not in hidden}
        hub = seen.get(self._hub)
        if hub is None:
            return False
        model = markers.centres_m({**pose, self._hub: push_m})
        hub_model = model[self._hub] * 1000.0
        agree = disagree = 0
        for name, p in seen.items():
            if name in self._skip or name not in model:
                continue
            d_seen = math.dist(hub, p)
            d_model = math.dist(hub_model.tolist(), (model[name] * 1000.0).tolist())
            if abs(d_seen - d_model) > self.tolerance_mm:
                disagree += 1
            else:
                agree += 1
        return disagree > agree
