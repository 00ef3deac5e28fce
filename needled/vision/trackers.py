"""Marker trackers behind one interface, chosen by ``[vision.track] tracker``: ours by its
method (``roi_kalman``, vision/track.py) or an OpenCV baseline (vision/cvtrack.py)."""

from __future__ import annotations

from collections.abc import Sequence

from needled.vision.cvtrack import CvTracker
from needled.vision.detect import ColourBands, MarkerClass
from needled.vision.settings import DetectConfig, MeasureConfig, TrackConfig
from needled.vision.track import RoiKalmanTracker

Tracker = RoiKalmanTracker | CvTracker


def make_tracker(
    kind: str,
    markers: Sequence[MarkerClass],
    bands: ColourBands,
    dcfg: DetectConfig,
    mcfg: MeasureConfig,
    tcfg: TrackConfig,
) -> Tracker:
    if kind == "roi_kalman":
        return RoiKalmanTracker(markers, bands, dcfg, mcfg, tcfg)
    return CvTracker(kind, markers, bands, dcfg, mcfg, tcfg)
