"""The thesis's trackers as a baseline: OpenCV's KCF, CSRT, MOSSE and MedianFlow, one per
marker, initialised from whole-frame detection and re-detected when any fails and every
``redetect_every_frames`` frames; the centre is the box centre."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import cv2

from needled.vision.detect import ColourBands, MarkerClass, detect_all
from needled.vision.frame import Frame
from needled.vision.measure import marker_depth_mm
from needled.vision.settings import DetectConfig, MeasureConfig, TrackConfig
from needled.vision.track import FalseBlobs, Observation

_CV_FACTORIES: dict[str, str] = {
    "kcf": "TrackerKCF_create",
    "csrt": "TrackerCSRT_create",
    "mosse": "TrackerMOSSE_create",
    "medianflow": "TrackerMedianFlow_create",
}


# Box side / marker diameter handed to each OpenCV tracker: the best of 1.0, 1.2, 1.6, 2.5
# on a simulated translation sweep, so every baseline runs at its own best. MedianFlow
# wants the tight thesis box (context points are static and hold it back); MOSSE cannot
# initialise on a bare disc and needs context.
BOX_SCALE = {"kcf": 1.2, "csrt": 1.2, "mosse": 2.5, "medianflow": 1.0}


def _cv_factory(kind: str) -> Callable[[], object]:
    # cv2.legacy has all four (MOSSE and MedianFlow exist only there), as the thesis used.
    factory: Callable[[], object] = getattr(cv2.legacy, _CV_FACTORIES[kind])
    return factory


class CvTracker:
    """An OpenCV multi-tracker with the thesis's re-detection policy."""

    def __init__(
        self,
        kind: str,
        markers: Sequence[MarkerClass],
        bands: ColourBands,
        dcfg: DetectConfig,
        mcfg: MeasureConfig,
        tcfg: TrackConfig,
        box_scale: float | None = None,
    ) -> None:
        if kind not in _CV_FACTORIES:
            raise ValueError(f"unknown tracker {kind!r}")
        self.name = kind
        self.box_scale = BOX_SCALE[kind] if box_scale is None else box_scale
        self._factory = _cv_factory(kind)
        self.markers = list(markers)
        self.bands, self.dcfg, self.mcfg, self.tcfg = bands, dcfg, mcfg, tcfg
        self._trackers: dict[str, object] = {}
        self._radius: dict[str, float] = {}
        self._since_detect = 0
        self.failures = 0  # tracker-reported failures (each forces a re-detection)
        self.redetections = 0
        self.rejected = 0  # dropped as held on the wrong disc (vision/wrongblob.py)
        self._false = FalseBlobs(tcfg.false_blob_hold_s)
        self._last: dict[str, tuple[float, float]] = {}

    def reset(self) -> None:
        self._trackers.clear()
        self._false.clear()

    def reject(self, name: str, now_s: float) -> None:
        """The geometry refuses what ``name``'s tracker holds: re-detect every marker at the
        next frame (the thesis's policy on a failure), not taking that blob again."""
        if name not in self._trackers:
            return
        self.rejected += 1
        u, v = self._last[name]
        self._false.add(u, v, 2.0 * self._radius[name], now_s)
        self._trackers.clear()

    def _detect(self, frame: Frame) -> dict[str, Observation]:
        self.redetections += 1
        self._trackers.clear()
        self._since_detect = 0
        out = {}
        held = self._false.active(frame.capture_s)
        found = detect_all(frame, self.markers, self.bands, self.dcfg, self.mcfg, exclude_px=held)
        for name, det in found.items():
            # A square box around the detected disc, box_scale x its diameter.
            s = self.box_scale * 2.0 * det.major_px
            box = (det.u_px + 0.5 - s / 2, det.v_px + 0.5 - s / 2, s, s)
            t = self._factory()
            t.init(frame.colour_bgr, box)  # type: ignore[attr-defined]
            self._trackers[name] = t
            self._radius[name] = det.major_px
            self._last[name] = (det.u_px, det.v_px)
            out[name] = Observation(
                name,
                det.u_px,
                det.v_px,
                self.tcfg.kalman_measurement_px,
                det.major_px,
                det.depth_mm,
                det.depth_sigma_mm,
                "ok",
            )
        return out

    def update(self, frame: Frame) -> dict[str, Observation]:
        self._since_detect += 1
        # Markers not found are retried at the next periodic re-detection (the thesis
        # re-initialised on failure and every 200 frames, nothing more).
        if not self._trackers or self._since_detect >= self.tcfg.redetect_every_frames:
            return self._detect(frame)
        out: dict[str, Observation] = {}
        for name, t in self._trackers.items():
            ok, box = t.update(frame.colour_bgr)  # type: ignore[attr-defined]
            if not ok:
                self.failures += 1
                return self._detect(frame)
            x, y, w, h = box
            # Box centre in pixel-centre coordinates (pixel i spans i-0.5 .. i+0.5).
            u, v = x + w / 2.0 - 0.5, y + h / 2.0 - 0.5
            self._last[name] = (u, v)
            dz = marker_depth_mm(frame, u, v, self._radius[name], self.mcfg)
            z, zs = dz if dz is not None else (None, None)
            out[name] = Observation(name, u, v, 1.0, self._radius[name], z, zs, "ok")
        return out
