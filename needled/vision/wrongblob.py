"""Markers whose blob the robot's geometry keeps refusing: a tracker holding the wrong disc.

A lost marker is searched for in the whole frame and named by colour and size; a disc of
its colour and size elsewhere (a cap, a sticker, clutter on the drape) can be taken for it
while the marker itself is out of sight. The joint solver then refuses every reading
through that marker, but a tracker that holds the blob well never searches again: seen in
bench targets (robot 2001), the hub's track sat on such a disc for the rest of the run.

Here a marker is suspect in a frame when a joint reading that uses it is refused, a
pair's distance off the model by ``residual_mm`` or more (a wrong
disc is tens of millimetres off; a model error, which identification is there to learn and
must see the markers to, a few tenths to a few), and it is the one of those markers that no
accepted reading vouches for, seen on a disc this frame. Suspect
for ``frames`` frames in a row, it is handed back to the tracker to drop (and not take that
blob again for a while); the geometry alone then decides, so nothing here can make a wrong
reading valid, only let a right one come back.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from needled.vision.measure import JointReading
from needled.vision.track import Observation


class WrongBlobWatch:
    def __init__(
        self, pairs: Mapping[str, list[tuple[str, str]]], frames: int, residual_mm: float
    ) -> None:
        self._markers = {j: {m for p in ps for m in p} for j, ps in pairs.items()}
        self._frames = frames
        self._residual_mm = residual_mm
        self._suspect: dict[str, int] = {}

    def update(self, readings: Iterable[JointReading], obs: Mapping[str, Observation]) -> list[str]:
        """This frame's verdicts; the markers to drop now."""
        seen = {n for n, o in obs.items() if o.status == "ok"}
        refused: list[set[str]] = []
        vouched: set[str] = set()
        for r in readings:
            markers = self._markers.get(r.joint, set())
            if r.valid:
                vouched |= markers
            elif markers and markers <= set(obs) and r.residual_mm >= self._residual_mm:
                refused.append(markers)
        suspects = set()
        for markers in refused:
            alone = markers - vouched
            # Held on a disc this frame: a coasting track's prediction holds none. Its
            # partners may coast (a reference disc at rest often does, its reading valid).
            if len(alone) == 1 and alone <= seen:
                suspects |= alone
        self._suspect = {n: self._suspect.get(n, 0) + 1 for n in suspects}
        drop = [n for n, k in self._suspect.items() if k >= self._frames]
        for n in drop:
            del self._suspect[n]
        return sorted(drop)
