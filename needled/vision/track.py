"""Marker trackers behind one interface, chosen by ``[vision.track] tracker``.

- ``roi_kalman``: detection inside a region of interest around each marker's prediction, with a
  constant-velocity Kalman filter per marker on the image centre (u, v), and a filter on
  the plane the marker moves in for its depth. The ROI crop is what makes it fast (a few
  thousand pixels per marker instead of the 1280 x 720 frame); the depth filter is what
  makes it accurate (one frame's depth over a 10 px marker has ~0.2 mm noise, but the
  marker stays in its plane, so its depth follows from its pixel position).
- ``kcf``, ``csrt``, ``mosse``, ``medianflow``: OpenCV trackers with the thesis policy:
  whole-frame detection initialises one tracker per marker; all are re-detected when any
  fails and every ``redetect_every_frames`` frames; the centre is the box centre.

Every tracker returns, per marker name, an ``Observation`` in full-image pixels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from needled.vision.detect import (
    ColourBands,
    Detection,
    MarkerClass,
    detect_all,
    detect_colour,
)
from needled.vision.frame import Frame
from needled.vision.settings import DetectConfig, MeasureConfig, TrackConfig


@dataclass(frozen=True)
class Observation:
    """A tracked marker in this frame: centre (px) and depth (mm) with 1-sigma values.
    ``status`` is "ok" (measured now), "coast" (predicted: missed or occluded)."""

    name: str
    u_px: float
    v_px: float
    sigma_px: float
    radius_px: float
    depth_mm: float | None
    depth_sigma_mm: float | None
    status: str


class FalseBlobs:
    """Where tracks were dropped as held on the wrong disc (vision/wrongblob.py): a search
    takes no blob there for ``hold_s``, or a static disc would be found again at once."""

    def __init__(self, hold_s: float) -> None:
        self.hold_s = hold_s
        self._blobs: list[tuple[float, float, float, float]] = []  # u, v, radius px, until s

    def add(self, u_px: float, v_px: float, radius_px: float, now_s: float) -> None:
        self._blobs.append((u_px, v_px, radius_px, now_s + self.hold_s))

    def active(self, now_s: float) -> list[tuple[float, float, float]]:
        """(u, v, radius px) of the blobs still held at ``now_s``."""
        self._blobs = [b for b in self._blobs if b[3] > now_s]
        return [(u, v, r) for u, v, r, _ in self._blobs]

    def clear(self) -> None:
        self._blobs.clear()


class _Kalman1D2:
    """Constant-velocity Kalman filter on one coordinate (state: value, rate).

    In plain floats: two states a filter, two filters a marker, seven markers a frame at 30
    fps, and numpy's per-call cost on 2 x 2 arrays was most of the tracker's own time.
    """

    def __init__(self, x0: float, r: float, accel: float, v_sigma: float) -> None:
        self.value, self.rate = float(x0), 0.0
        # Covariance [[p00, p01], [p01, p11]] (symmetric).
        self.p00, self.p01, self.p11 = r * r, 0.0, v_sigma * v_sigma
        self.accel = accel

    def predict(self, dt: float) -> None:
        # x <- F x, P <- F P F' + Q with F = [[1, dt], [0, 1]] and the white-acceleration
        # Q = a^2 [[dt^4/4, dt^3/2], [dt^3/2, dt^2]].
        a2 = self.accel * self.accel
        p00, p01, p11 = self.p00, self.p01, self.p11
        self.value += dt * self.rate
        self.p00 = p00 + 2.0 * dt * p01 + dt * dt * p11 + a2 * dt**4 / 4.0
        self.p01 = p01 + dt * p11 + a2 * dt**3 / 2.0
        self.p11 = p11 + a2 * dt * dt

    def update(self, z: float, r: float) -> None:
        p00, p01 = self.p00, self.p01
        s = p00 + r * r
        k0, k1 = p00 / s, p01 / s
        innovation = z - self.value
        self.value += k0 * innovation
        self.rate += k1 * innovation
        # P <- (I - K H) P with H = [1, 0].
        self.p00 = p00 - k0 * p00
        self.p01 = p01 - k0 * p01
        self.p11 = self.p11 - k1 * p01


class _DepthPlane:
    """Depth of a marker that moves within one plane (every joint here moves its markers
    horizontally). For points of a plane, 1/z is exactly linear in the pixel position, so
    a Kalman filter on (c, a, b) in 1/z = c + a du + b dv averages depth over the whole
    history whether the marker moves or not; a random walk on c (``drift_mm_s``) lets it
    follow the whole robot rising and falling."""

    SLOPE_PRIOR = 1e-6  # 1/(mm px): a plane tilted ~20 deg to the image at 0.4 m

    def __init__(self, u: float, v: float, z: float, sz: float, drift_mm_s: float) -> None:
        self.u0, self.v0 = u, v
        # In plain floats, as _Kalman1D2: 3 x 3 numpy products cost more than the filter.
        self.theta = [1.0 / z, 0.0, 0.0]
        s0, s1 = (sz / z**2) ** 2, self.SLOPE_PRIOR**2
        self.P = [[s0, 0.0, 0.0], [0.0, s1, 0.0], [0.0, 0.0, s1]]
        self.drift = drift_mm_s

    def _predicted(self, u: float, v: float) -> tuple[float, list[float], float]:
        """At pixel (u, v), with phi = [1, du, dv]: phi' theta, P phi and phi' P phi."""
        du, dv = u - self.u0, v - self.v0
        t = self.theta
        pph = [row[0] + row[1] * du + row[2] * dv for row in self.P]
        return t[0] + t[1] * du + t[2] * dv, pph, pph[0] + pph[1] * du + pph[2] * dv

    def predict(self, dt: float) -> None:
        z = 1.0 / self.theta[0]
        self.P[0][0] += (self.drift * dt / z**2) ** 2

    def at(self, u: float, v: float) -> tuple[float, float]:
        """(depth mm, 1-sigma mm) at pixel (u, v)."""
        y, _, var = self._predicted(u, v)
        z = 1.0 / y
        return z, z * z * math.sqrt(max(var, 0.0))

    def gate(self, u: float, v: float, z: float, sz: float) -> float:
        zp, sp = self.at(u, v)
        return abs(z - zp) / math.hypot(sz, sp)

    def update(self, u: float, v: float, z: float, sz: float) -> None:
        y, pph, var = self._predicted(u, v)
        s = var + (sz / z**2) ** 2
        k = [a / s for a in pph]
        innovation = 1.0 / z - y
        self.theta = [t + ki * innovation for t, ki in zip(self.theta, k, strict=True)]
        # P <- P - k (P phi)'
        self.P = [
            [p - ki * a for p, a in zip(row, pph, strict=True)]
            for row, ki in zip(self.P, k, strict=True)
        ]


@dataclass
class _Track:
    cls: MarkerClass
    ku: _Kalman1D2
    kv: _Kalman1D2
    kz: _DepthPlane | None
    radius_px: float
    area_px: float
    t_s: float
    shape: float = 1.0  # minor / major axis ratio while unhidden, at rest ...
    shape_at: tuple[float, float] = (math.nan, math.nan)  # ... learned here (px)
    held: int = 0  # frames in a row its visible blob was judged cut
    misses: int = 0
    dt_s: float = 0.0  # time since the frame before


# How far (px) a disc may move before the shape learned for it no longer applies.
SHAPE_LOCAL_PX = 3.0


def _axis_ratio(det: Detection) -> float:
    return det.minor_px / det.major_px if det.major_px > 0 else 0.0


def _at_rest(tr: _Track) -> bool:
    """Moving less than 0.3 px a frame by the filter's velocity: too little to blur."""
    return math.hypot(tr.ku.rate, tr.kv.rate) * tr.dt_s <= 0.3


def _sigma_px(tr: _Track) -> float:
    return math.sqrt(max(tr.ku.p00, tr.kv.p00))


class RoiKalmanTracker:
    """ROI detection around the prediction + per-marker Kalman filters."""

    name = "roi_kalman"

    def __init__(
        self,
        markers: Sequence[MarkerClass],
        bands: ColourBands,
        dcfg: DetectConfig,
        mcfg: MeasureConfig,
        tcfg: TrackConfig,
    ) -> None:
        self.markers = list(markers)
        self.bands, self.dcfg, self.mcfg, self.tcfg = bands, dcfg, mcfg, tcfg
        self.tracks: dict[str, _Track] = {}
        self.failures = 0  # markers lost (needed a whole-frame search)
        self.redetections = 0
        self.rejected = 0  # tracks dropped as held on the wrong disc (vision/wrongblob.py)
        self._since_search = 0
        self._false = FalseBlobs(tcfg.false_blob_hold_s)

    def reset(self) -> None:
        self.tracks.clear()
        self._false.clear()
        self._since_search = 0

    def reject(self, name: str, now_s: float) -> None:
        """The geometry refuses what ``name``'s track holds: drop it, and take no blob
        there for ``false_blob_hold_s`` (a static disc would be found again at once)."""
        tr = self.tracks.pop(name, None)
        if tr is None:
            return
        self.rejected += 1
        self._false.add(tr.ku.value, tr.kv.value, 2.0 * tr.radius_px, now_s)

    def _start(self, det: Detection, cls: MarkerClass, t_s: float) -> _Track:
        r = self.tcfg.kalman_measurement_px
        a = self.tcfg.kalman_accel_px_s2
        kz = None
        if det.depth_mm is not None and det.depth_sigma_mm is not None:
            kz = _DepthPlane(
                det.u_px, det.v_px, det.depth_mm, det.depth_sigma_mm, self.tcfg.depth_drift_mm_s
            )
        return _Track(
            cls,
            _Kalman1D2(det.u_px, r, a, 200.0),
            _Kalman1D2(det.v_px, r, a, 200.0),
            kz,
            det.major_px,
            det.area_px,
            t_s,
            _axis_ratio(det),
            (det.u_px, det.v_px),
        )

    def _whole_frame(self, frame: Frame, names: set[str]) -> None:
        self.redetections += 1
        tracked = [(t.ku.value, t.kv.value, 2.0 * t.radius_px) for t in self.tracks.values()]
        tracked += self._false.active(frame.capture_s)
        wanted = [m for m in self.markers if m.name in names]
        found = detect_all(frame, wanted, self.bands, self.dcfg, self.mcfg, exclude_px=tracked)
        for name, det in found.items():
            cls = next(m for m in self.markers if m.name == name)
            self.tracks[name] = self._start(det, cls, frame.capture_s)

    def update(self, frame: Frame) -> dict[str, Observation]:
        missing = {m.name for m in self.markers} - set(self.tracks)
        self._since_search += 1
        if missing and (not self.tracks or self._since_search >= self.tcfg.search_every_frames):
            self._since_search = 0
            self._whole_frame(frame, missing)
            found = [t for n, t in self.tracks.items() if n in missing]
            out = {t.cls.name: self._observation(t, "ok") for t in found}
            stepped = [t for n, t in self.tracks.items() if n not in missing]
            claimed = [(t.ku.value, t.kv.value, t.radius_px) for t in found]
            claimed += self._false.active(frame.capture_s)
            return {**out, **self._step_all(frame, stepped, claimed)}
        # Nor may a coasting track's growing ROI take a blob a track was dropped from.
        return self._step_all(
            frame, list(self.tracks.values()), self._false.active(frame.capture_s)
        )

    def _step_all(
        self, frame: Frame, tracks: list[_Track], claimed: list[tuple[float, float, float]]
    ) -> dict[str, Observation]:
        """Step every track with each blob going to one marker at most.

        Two markers of one colour and similar size (Joint_1_1 and Joint_3_1 are both red)
        would otherwise both lock onto one blob: a coasting track's ROI grows until it
        takes its neighbour's, and from then on reads that marker's joint as its own. The
        surest tracks (smallest predicted sigma) choose first; a blob already taken, or
        where another sure track is predicted, is not a candidate for the rest.
        """
        for tr in tracks:
            self._predict(tr, frame.capture_s)
        tracks = sorted(tracks, key=_sigma_px)
        sure = [(t, t.ku.value, t.kv.value, t.radius_px) for t in tracks if _sigma_px(t) < 2.0]
        out: dict[str, Observation] = {}
        for tr in tracks:
            others = claimed + [(u, v, r) for t, u, v, r in sure if t is not tr]
            obs, det = self._step(frame, tr, others)
            out[tr.cls.name] = obs
            if det is not None:
                claimed.append((det.u_px, det.v_px, det.major_px))
        return out

    def _predict(self, tr: _Track, t_s: float) -> None:
        dt = max(t_s - tr.t_s, 1e-4)
        tr.t_s, tr.dt_s = t_s, dt
        tr.ku.predict(dt)
        tr.kv.predict(dt)
        if tr.kz is not None:
            tr.kz.predict(dt)

    def _step(
        self, frame: Frame, tr: _Track, others: list[tuple[float, float, float]]
    ) -> tuple[Observation, Detection | None]:
        """Measure one predicted track; ``others`` are (u, v, radius) of blobs it must not
        take. Returns the observation and the detection it used, if any."""
        tc = self.tcfg
        u, v = tr.ku.value, tr.kv.value
        sig = _sigma_px(tr)
        half = tr.radius_px * 1.3 + tc.roi_margin_px + tc.roi_sigma_gain * sig
        roi = (int(u - half), int(v - half), int(u + half) + 2, int(v + half) + 2)
        cands = detect_colour(frame, tr.cls.colour, self.bands, self.dcfg, self.mcfg, roi)
        best: Detection | None = None
        best_d = math.inf
        for d in cands:
            # Same marker: similar size (blur only grows it), nearest to the prediction.
            if not 0.5 * tr.radius_px < d.major_px < 2.5 * tr.radius_px:
                continue
            if any(math.hypot(d.u_px - ou, d.v_px - ov) < max(r, 1.0) for ou, ov, r in others):
                continue  # another marker's blob
            dist = math.hypot(d.u_px - u, d.v_px - v)
            if dist < best_d:
                best, best_d = d, dist
        if best is None:
            tr.misses += 1
            if tr.misses >= tc.lost_after_frames:
                self.failures += 1
                del self.tracks[tr.cls.name]
            return self._observation(tr, "coast"), None
        tr.misses = 0
        expected = tr.area_px
        z_now = (
            best.depth_mm
            if best.depth_mm is not None
            else (tr.kz.at(best.u_px, best.v_px)[0] if tr.kz is not None else None)
        )
        if z_now is not None and z_now > 0:
            # The URDF radius and the depth give the disc's true image area (the markers
            # face the camera within a few degrees), also when it was hidden from the start.
            f = 0.5 * (frame.intrinsics.fx_px + frame.intrinsics.fy_px)
            expected = math.pi * (f * tr.cls.radius_m * 1000.0 / z_now) ** 2
        # At rest only: blur stretches a moving disc, which is not a cut. And only where
        # the shape was learned: the same disc seen from elsewhere (the robot has moved)
        # looks different, so its shape is learned afresh at the first frame at rest.
        still = _at_rest(tr)
        ratio = _axis_ratio(best)
        here = math.dist(tr.shape_at, (best.u_px, best.v_px)) <= SHAPE_LOCAL_PX
        occluded = best.area_px < tc.occlusion_area_frac * expected or (
            still and here and ratio < tr.shape - tc.occlusion_shape_drop
        )
        if occluded and tr.held < tc.occlusion_max_frames:
            # A partly hidden disc pulls the centroid off centre: keep the prediction (the
            # blob is still this marker's, so no other track may take it).
            tr.held += 1
            return self._observation(tr, "coast"), best
        if occluded:
            # Judged cut for too long: more likely the disc itself looks different now
            # (seen at another angle). Take it as it is and learn its shape again.
            tr.shape, tr.area_px = ratio, best.area_px
        tr.held = 0
        r = tc.kalman_measurement_px
        tr.ku.update(best.u_px, r)
        tr.kv.update(best.v_px, r)
        if _at_rest(tr):  # judged again with the velocity this frame updated
            # Only learn size and area at rest: blur stretches a moving marker.
            tr.radius_px += 0.2 * (best.major_px - tr.radius_px)
            tr.area_px += 0.2 * (best.area_px - tr.area_px)
            # Averaged where it was learned; learned afresh where the disc has moved to.
            tr.shape = tr.shape + 0.2 * (ratio - tr.shape) if here else ratio
            tr.shape_at = (best.u_px, best.v_px)
        if best.depth_mm is not None and best.depth_sigma_mm is not None:
            u, v, z, sz = best.u_px, best.v_px, best.depth_mm, best.depth_sigma_mm
            if tr.kz is None:
                tr.kz = _DepthPlane(u, v, z, sz, tc.depth_drift_mm_s)
            elif tr.kz.gate(u, v, z, sz) < 5.0:
                tr.kz.update(u, v, z, sz)
            else:  # a jump (the marker was re-found elsewhere): restart depth
                tr.kz = _DepthPlane(u, v, z, sz, tc.depth_drift_mm_s)
        return self._observation(tr, "ok"), best

    @staticmethod
    def _observation(tr: _Track, status: str) -> Observation:
        z, zs = tr.kz.at(tr.ku.value, tr.kv.value) if tr.kz is not None else (None, None)
        sig = _sigma_px(tr)
        return Observation(tr.cls.name, tr.ku.value, tr.kv.value, sig, tr.radius_px, z, zs, status)
