"""Trackers on rendered sequences: roi_kalman (ROI detection + Kalman) and the OpenCV baselines."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needled.vision.cvtrack import CvTracker
from needled.vision.measure import JointSolver, points_from_observations
from needled.vision.track import RoiKalmanTracker, _DepthPlane, _Kalman1D2
from needled.vision.trackers import make_tracker


def _sequence(r, n: int, speed_m_s: float = 0.01):
    def q(t: float) -> dict[str, float]:
        return {"Joint_1_1": -0.02 + speed_m_s * t, "Joint_3_1": 0.01 - speed_m_s * t}

    return [r.render(k / 30.0, q, k) for k in range(n)], q


def test_roi_kalman_follows_moving_joints_accurately(
    renderer_factory, markers, classes, bands, vcfg
) -> None:
    r = renderer_factory(seed=21, occlusion_probability=0.0)
    frames, q = _sequence(r, 30)
    tracker = RoiKalmanTracker(classes, bands, vcfg.detect, vcfg.measure, vcfg.track)
    solver = JointSolver(markers, vcfg.pairs, vcfg.measure)
    radius = {s.name: s.radius_m for s in markers.specs}
    errors = []
    for f in frames:
        obs = tracker.update(f)
        assert set(obs) == set(markers.names) - {"Joint_4_1"}  # no needle in the guides
        got = solver.solve(points_from_observations(obs, f.intrinsics, radius))
        errors += [(got[j].q - q(f.capture_s)[j]) * 1000 for j in ("Joint_1_1", "Joint_3_1")]
    # One whole-frame search finds the robot's markers; the needle hub's (no needle in the
    # guides) is searched for again every search_every_frames.
    searches = 1 + (len(frames) - 1) // vcfg.track.search_every_frames
    assert tracker.failures == 0 and tracker.redetections == searches
    assert math.sqrt(np.mean(np.square(errors[4:]))) < 0.15  # mm


@pytest.mark.parametrize("frac", [0.35, 0.2])
def test_roi_kalman_coasts_through_a_partial_occlusion(
    renderer_factory, classes, bands, vcfg, frac: float
) -> None:
    # 0.35 of the diameter hides a quarter of the disc. 0.2 hides only 7 % (the area test
    # lets it through) yet drags the centroid by 0.7 px (~0.3 mm): the shape test holds.
    r = renderer_factory(seed=22, occlusion_probability=0.0)
    tracker = RoiKalmanTracker(classes, bands, vcfg.detect, vcfg.measure, vcfg.track)
    first = tracker.update(r.render(0.0, lambda t: {}, 0))["Joint_3_1"]
    r.occlude("Joint_3_1", angle_rad=0.5, frac=frac, until_s=0.2)
    hidden = [tracker.update(r.render(k / 30.0, lambda t: {}, k))["Joint_3_1"] for k in range(1, 5)]
    # A third of the disc covered would drag a centroid ~3 px: the filter holds instead.
    assert all(o.status == "coast" for o in hidden)
    assert all(math.hypot(o.u_px - first.u_px, o.v_px - first.v_px) < 0.2 for o in hidden)
    back = tracker.update(r.render(0.3, lambda t: {}, 9))["Joint_3_1"]
    assert back.status == "ok" and tracker.failures == 0


@pytest.mark.parametrize("kind", ["kcf", "mosse", "medianflow"])
def test_opencv_trackers_run_with_the_thesis_policy(
    renderer_factory, classes, bands, vcfg, kind
) -> None:
    r = renderer_factory(seed=23, occlusion_probability=0.0)
    frames, _ = _sequence(r, 6)
    cfg = vcfg.track.model_copy(update={"redetect_every_frames": 3})
    tracker = make_tracker(kind, classes, bands, vcfg.detect, vcfg.measure, cfg)
    assert isinstance(tracker, CvTracker)
    seen = [tracker.update(f) for f in frames]
    # Every marker but the needle hub's (no needle in the guides: none drawn).
    assert all(set(s) == {c.name for c in classes} - {"Joint_4_1"} for s in seen)
    assert tracker.redetections >= 2  # the first frame and every 3rd


def test_unknown_tracker_is_refused(classes, bands, vcfg) -> None:
    with pytest.raises(ValueError):
        make_tracker("goturn", classes, bands, vcfg.detect, vcfg.measure, vcfg.track)


def test_a_lost_marker_is_not_replaced_by_a_similar_neighbour(
    renderer_factory, classes, bands, vcfg
) -> None:
    # Ref_1 and Ref_2 are both blue and only 9 % apart in size.
    r = renderer_factory(seed=24, occlusion_probability=0.0)
    tcfg = vcfg.track.model_copy(update={"search_every_frames": 1})
    tracker = RoiKalmanTracker(classes, bands, vcfg.detect, vcfg.measure, tcfg)
    first = tracker.update(r.render(0.0, lambda t: {}, 0))
    del tracker.tracks["Ref_2"]  # as if it had been lost
    again = tracker.update(r.render(1 / 30, lambda t: {}, 1))
    assert (
        math.hypot(
            again["Ref_2"].u_px - first["Ref_2"].u_px, again["Ref_2"].v_px - first["Ref_2"].v_px
        )
        < 0.5
    )
    assert (
        math.hypot(
            again["Ref_1"].u_px - first["Ref_1"].u_px, again["Ref_1"].v_px - first["Ref_1"].v_px
        )
        < 0.5
    )


def test_a_coasting_track_does_not_take_a_neighbour_of_its_colour(
    renderer_factory, classes, bands, vcfg
) -> None:
    # Joint_3_1 and Joint_1_1 are both red. A Joint_3_1 track that has coasted (its marker
    # hidden) grows its search region until it covers Joint_1_1's disc; taking that disc
    # would read Joint_1_1's marker as Joint_3_1's from then on (seen in calibration).
    r = renderer_factory(seed=25, occlusion_probability=0.0)
    tracker = RoiKalmanTracker(classes, bands, vcfg.detect, vcfg.measure, vcfg.track)
    first = tracker.update(r.render(0.0, lambda t: {}, 0))
    j31, j11 = tracker.tracks["Joint_3_1"], first["Joint_1_1"]
    # As if coasted for a while: predicted between the two discs, 40 px uncertain.
    j31.ku.value, j31.ku.rate = 0.5 * (first["Joint_3_1"].u_px + j11.u_px), 0.0
    j31.kv.value, j31.kv.rate = 0.5 * (first["Joint_3_1"].v_px + j11.v_px), 0.0
    j31.ku.p00 = j31.kv.p00 = 40.0**2
    r.occlude("Joint_3_1", angle_rad=0.0, frac=1.0, until_s=1.0)
    seen = tracker.update(r.render(1 / 30, lambda t: {}, 1))
    assert math.hypot(seen["Joint_1_1"].u_px - j11.u_px, seen["Joint_1_1"].v_px - j11.v_px) < 0.5
    # Joint_3_1 found nothing of its own: it coasts, it is not at Joint_1_1's disc.
    gap = math.hypot(seen["Joint_3_1"].u_px - j11.u_px, seen["Joint_3_1"].v_px - j11.v_px)
    assert seen["Joint_3_1"].status == "coast" and gap > j11.radius_px


def test_a_disc_that_looks_different_after_a_move_is_measured_not_coasted(
    renderer_factory, classes, bands, vcfg
) -> None:
    # Far out (Joint_0 at -63 deg, the sliders near their ends) Joint_1_1's disc is seen
    # at an angle, narrower than at home: that is not a cut, and the tracker must measure
    # it there (the target bench once timed out waiting for a reading at this pose).
    r = renderer_factory(seed=26, occlusion_probability=0.0)
    far = {"Joint_0": -1.0956, "Joint_1_1": 0.0312, "Joint_1_2": 0.0106, "Joint_3_1": -0.0312}

    def q(t: float) -> dict[str, float]:
        f = min(t / 2.0, 1.0)  # 2 s from home to far, then at rest
        return {j: f * v for j, v in far.items()}

    tracker = RoiKalmanTracker(classes, bands, vcfg.detect, vcfg.measure, vcfg.track)
    seen = [tracker.update(r.render(k / 30.0, q, k)) for k in range(80)]
    at_rest = [s["Joint_1_1"].status for s in seen[-15:]]
    assert at_rest == ["ok"] * 15


def test_the_float_filters_are_the_matrix_kalman_filters() -> None:
    """The trackers' filters are written out in floats for speed: step for step they must
    be the textbook matrix filters they replace."""
    rng = np.random.default_rng(5)
    f = _Kalman1D2(100.0, 0.3, 400.0, 200.0)
    x, p = np.array([100.0, 0.0]), np.diag([0.3**2, 200.0**2])
    for _ in range(200):
        dt = float(rng.uniform(0.02, 0.05))
        a = np.array([[1.0, dt], [0.0, 1.0]])
        q = 400.0**2 * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
        x, p = a @ x, a @ p @ a.T + q
        f.predict(dt)
        z = float(x[0] + rng.normal(0.0, 0.5))
        k = p[:, 0] / (p[0, 0] + 0.3**2)
        x, p = x + k * (z - x[0]), p - np.outer(k, p[0, :])
        f.update(z, 0.3)
        assert (f.value, f.rate) == pytest.approx(tuple(x), rel=1e-9, abs=1e-9)
        assert (f.p00, f.p01, f.p11) == pytest.approx((p[0, 0], p[0, 1], p[1, 1]), rel=1e-9)

    plane = _DepthPlane(640.0, 360.0, 420.0, 0.3, 0.3)
    th = np.array([1.0 / 420.0, 0.0, 0.0])
    pp = np.diag([(0.3 / 420.0**2) ** 2, _DepthPlane.SLOPE_PRIOR**2, _DepthPlane.SLOPE_PRIOR**2])
    for _ in range(200):
        dt = float(rng.uniform(0.02, 0.05))
        pp[0, 0] += (0.3 * dt * th[0] ** 2) ** 2
        plane.predict(dt)
        u, v = 640.0 + rng.uniform(-30, 30), 360.0 + rng.uniform(-30, 30)
        z, sz = 420.0 + 0.01 * (u - 640.0) + rng.normal(0.0, 0.3), 0.3
        ph = np.array([1.0, u - 640.0, v - 360.0])
        zp = 1.0 / float(ph @ th)
        assert plane.at(u, v) == pytest.approx((zp, zp * zp * math.sqrt(ph @ pp @ ph)), rel=1e-9)
        pph = pp @ ph
        k = pph / (ph @ pph + (sz / z**2) ** 2)
        th, pp = th + k * (1.0 / z - ph @ th), pp - np.outer(k, pph)
        plane.update(u, v, z, sz)
        assert plane.theta == pytest.approx(list(th), rel=1e-9, abs=1e-18)
