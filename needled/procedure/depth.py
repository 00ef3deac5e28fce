"""The hand's push, measured live by the camera from the optional needle-hub marker.

The marker rides the needle, so the camera reads the top chain's insertion joint from it as
it reads any other joint (a configured marker pair, ``[vision.pairs]``). This keeps the
last frames' readings and answers with their median: a single frame's reading jitters by a
few tenths of a millimetre, a hand pushes steadily. No reading means either that the
camera measures no insertion joint (the URDF or the pairs have no hub marker) or that the
hub is not in view (no needle in the guides, or hidden).
"""

from __future__ import annotations

import math
import statistics
import time
from collections import deque
from dataclasses import dataclass

from needled.events import EventBus
from needled.procedure.hubcheck import HubWitness
from needled.vision.pipeline import VISION_JOINTS, VISION_REJECT, JointMeasurement

#: Readings older than this (monotonic s) are history, not where the needle is now.
MAX_AGE_S = 0.5
#: The median spans this many seconds of frames (about 9 at 30 fps).
WINDOW_S = 0.3
#: Frames in a row the other markers refute before the camera is told to let that disc
#: go (vision/wrongblob.py): half a second, so one bad frame does not.
REFUTED_FRAMES = 15


@dataclass(frozen=True)
class DepthReading:
    """The insertion joint as the camera last measured it (m along its axis)."""

    q_m: float
    sigma_m: float  # one frame's 1 sigma, as the camera's solver states it
    frames: int


class LiveDepth:
    """Follows ``vision.joints`` for one joint: the top chain's insertion."""

    def __init__(self, bus: EventBus, joint: str, witness: HubWitness | None = None) -> None:
        """``witness`` checks each reading against the other markers while ``pose`` (the
        robot's joints, at rest at a plan) is set."""
        self._bus = bus
        self.joint = joint
        self.witness = witness
        self.pose: dict[str, float] | None = None
        self._refuted_s = -math.inf  # capture time (monotonic s) of the last refuted frame
        self._refuted_run = 0
        # Whether the camera measures this joint at all (a hub marker configured), known
        # from its first frame.
        self.frames = 0
        self.configured = False
        self._recent: deque[tuple[float, float, float]] = deque(maxlen=64)

    async def follow(self) -> None:
        sub = self._bus.subscribe(VISION_JOINTS.name, maxsize=8)
        async for event in sub:
            self.take(event.payload)

    def take(self, m: JointMeasurement) -> None:
        self.frames += 1
        r = m.reading(self.joint)
        if r is None:
            return
        self.configured = True
        # The hub seen this frame (the joint's marker is named after it). Its reference, the
        # Joint_3_1 marker, may be a prediction: the robot is at rest while the hand pushes,
        # and that disc coasts a moment whenever the needle going in tilts its holder.
        if not (r.valid and math.isfinite(r.q) and self.joint not in m.markers_hidden):
            return
        if self.witness is not None and self.pose is not None:
            if self.witness.refutes(m, r.q, self.pose):
                # A disc of the hub's colour within the push's range reads as a push: the
                # camera's own checks cannot tell it, the other markers can.
                self._refuted_s = m.capture_s
                self._refuted_run += 1
                if self._refuted_run >= REFUTED_FRAMES:
                    self._refuted_run = 0
                    self._bus.publish(VISION_REJECT, self.joint)
                return
            self._refuted_run = 0
        self._recent.append((m.capture_s, r.q, r.q_sigma))

    def refuted(self, now_s: float | None = None) -> bool:
        """Whether the hub's disc was refuted by the other markers in the last MAX_AGE_S."""
        now = time.monotonic() if now_s is None else now_s
        return now - self._refuted_s <= MAX_AGE_S

    def latest(self, now_s: float | None = None) -> DepthReading | None:
        """The median of the readings over the last ``WINDOW_S`` before the newest; None
        when the newest is older than ``MAX_AGE_S``."""
        now = time.monotonic() if now_s is None else now_s
        if not self._recent or now - self._recent[-1][0] > MAX_AGE_S:
            return None
        newest = self._recent[-1][0]
        window = [(q, s) for t, q, s in self._recent if newest - t <= WINDOW_S]
        return DepthReading(
            statistics.median(q for q, _ in window),
            statistics.median(s for _, s in window),
            len(window),
        )
