"""Depth robustness, deprojection and joint values from marker distances."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pinocchio as pin
import pytest

from needled.kinematics.model import DEFAULT_URDF
from needled.sim.asbuilt import SKEW_SUFFIX, ChannelLayout, draw_as_built
from needled.sim.settings import SimBuildConfig, SimCameraConfig
from needled.vision.depthbias import DepthBias
from needled.vision.frame import Frame, Intrinsics
from needled.vision.markers import MarkerModel
from needled.vision.measure import (
    JointReading,
    JointSolver,
    MarkerPoint,
    _plane,
    deproject_mm,
    marker_depth_mm,
    point_covariance_mm2,
)
from needled.vision.settings import MeasureConfig, VisionConfig

INTR = Intrinsics(200, 200, 900.0, 910.0, 100.0, 95.0)


def _plane_frame(rng: np.random.Generator, noise_mm: float) -> Frame:
    v, u = np.mgrid[0:200, 0:200]
    z = 400.0 + 0.2 * (u - 100) - 0.1 * (v - 100)  # a strongly tilted marker plane
    z = z + rng.normal(0, noise_mm, z.shape)
    depth = np.rint(z * 10).astype(np.uint16)  # 0.1 mm unit
    depth[rng.random(depth.shape) < 0.05] = 0  # holes
    return Frame(0, 0.0, np.zeros((200, 200, 3), np.uint8), depth, INTR, 0.1)


def test_plane_fit_reads_depth_at_the_centre_and_ignores_holes() -> None:
    rng = np.random.default_rng(1)
    f = _plane_frame(rng, 0.5)
    # White noise here: every pixel is an independent sample.
    z, s = marker_depth_mm(f, 110.3, 90.7, 15.0, MeasureConfig(depth_correlation_px=0.0))
    expected = 400.0 + 0.2 * 10.3 - 0.1 * (-9.3)
    assert abs(z - expected) < 3 * s and s < 0.05


def test_a_calibrated_depth_bias_is_taken_out_of_the_marker_depth() -> None:
    # The unit reads 0.5 mm long around (110, 91) at 400 mm: 1/d = 1/z + e, e < 0.
    f = _plane_frame(np.random.default_rng(1), 0.0)
    expected = 400.0 + 0.2 * 10.3 - 0.1 * (-9.3)
    e_per_mm = 1.0 / (expected + 0.5) - 1.0 / expected
    biased = dataclasses.replace(
        f,
        depth=np.rint(f.depth.astype(np.float64) + 5.0).astype(np.uint16),  # type: ignore[union-attr]
        depth_bias=DepthBias(40, 200, 200, np.full((6, 6), e_per_mm)),
    )
    cfg = MeasureConfig(depth_correlation_px=0.0)
    raw, _ = marker_depth_mm(dataclasses.replace(biased, depth_bias=None), 110.3, 90.7, 15.0, cfg)
    corrected, _ = marker_depth_mm(biased, 110.3, 90.7, 15.0, cfg)
    assert raw - expected == pytest.approx(0.5, abs=0.05)
    assert corrected == pytest.approx(expected, abs=0.05)


def test_median_is_biased_off_centre_on_a_tilted_marker() -> None:
    rng = np.random.default_rng(2)
    f = _plane_frame(rng, 0.0)
    # Off-centre window clipped by the image edge: the median is no longer the centre.
    plane, _ = marker_depth_mm(f, 2.0, 100.0, 15.0, MeasureConfig())
    median, _ = marker_depth_mm(f, 2.0, 100.0, 15.0, MeasureConfig(depth_mode="median"))
    truth = 400.0 + 0.2 * (2.0 - 100)
    assert abs(plane - truth) < 0.1 < abs(median - truth)


def test_no_depth_pixels_gives_none() -> None:
    f = Frame(0, 0.0, np.zeros((50, 50, 3), np.uint8), np.zeros((50, 50), np.uint16), INTR)
    assert marker_depth_mm(f, 25, 25, 10, MeasureConfig()) is None


def test_deprojection_and_its_covariance() -> None:
    p = deproject_mm(INTR, 190.0, 95.0, 450.0)
    assert np.allclose(p, [90 * 450 / 900, 0.0, 450.0])
    cov = point_covariance_mm2(INTR, 190.0, 95.0, 450.0, 0.1, 0.5)
    # x depends on depth through the ray slope (u - cx) / fx = 0.1.
    assert math.isclose(cov[0, 2], 0.1 * 0.25, rel_tol=1e-9)
    assert math.isclose(cov[1, 1], (450 / 910 * 0.1) ** 2, rel_tol=1e-9)


def _points(
    markers: MarkerModel, q: dict[str, float], rng: np.random.Generator, noise_mm: float
) -> dict[str, MarkerPoint]:
    # An arbitrary camera pose: distances, hence joint values, must not depend on it.
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    R = np.eye(3) + math.sin(1.1) * k + (1 - math.cos(1.1)) * k @ k
    t = rng.normal(0, 100, 3)
    out = {}
    for name, c in markers.centres_m(q).items():
        p = R @ (c * 1000.0) + t + rng.normal(0, noise_mm, 3)
        out[name] = MarkerPoint(name, p, np.eye(3) * max(noise_mm, 1e-4) ** 2)
    return out


def test_exact_points_give_exact_joints(markers: MarkerModel) -> None:
    solver = JointSolver(markers, VisionConfig().pairs, MeasureConfig())
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = {j: float(rng.uniform(*markers.joint_range(j))) for j in solver.pairs}
        got = solver.solve(_points(markers, q, rng, 0.0))
        for j, r in got.items():
            assert r.valid
            # rad, m: the table's spacing and its parabolic refinement, far below any camera
            # noise. Where a pair's distance barely changes (the hub near the top guide, its
            # distance to the Joint_3_1 marker at its minimum) the reading's own sigma grows.
            tol = 1e-5 if r.revolute else 1e-6
            assert abs(r.q - q[j]) < max(tol, 1e-3 * r.q_sigma), j


def test_zero_and_sign_come_from_the_model(markers: MarkerModel) -> None:
    solver = JointSolver(markers, VisionConfig().pairs, MeasureConfig(use_all_pairs=False))
    rng = np.random.default_rng(6)
    plus = solver.solve(_points(markers, {"Joint_1_1": 0.01}, rng, 0.0))["Joint_1_1"]
    zero = solver.solve(_points(markers, {}, rng, 0.0))["Joint_1_1"]
    assert abs(zero.q) < 1e-7 and abs(plus.q - 0.01) < 1e-7
    assert plus.pairs_used == 1 and plus.distance_mm is not None


def test_uncertainty_tracks_the_actual_error(markers: MarkerModel) -> None:
    # The points come from the model itself: no model error to weigh in, noise alone.
    solver = JointSolver(markers, VisionConfig().pairs, MeasureConfig(marker_position_sigma_mm=0.0))
    rng = np.random.default_rng(7)
    errs, sig = [], []
    for _ in range(200):
        q = {"Joint_3_1": float(rng.uniform(-0.03, 0.03))}
        r = solver.solve(_points(markers, q, rng, 0.2))["Joint_3_1"]
        errs.append(r.q - q["Joint_3_1"])
        sig.append(r.q_sigma)
    ratio = float(np.std(errs) / np.mean(sig))
    assert 0.7 < ratio < 1.3


def test_an_identified_marker_drifts_by_the_fits_residual_not_its_placement_prior(
    markers: MarkerModel,
) -> None:
    # Placement known to 0.4 mm (the prior, along what a joint's zero absorbs), the model's
    # image to 0.05 mm (the fit's residual): a count-to-camera check allows the latter.
    names = markers.names
    ident = MarkerModel(
        markers.model,
        markers.urdf_text,
        markers.specs,
        dict.fromkeys(names, 0.4),
        dict.fromkeys(names, 0.05),
    )
    pts = _points(markers, {"Joint_3_1": 0.01}, np.random.default_rng(9), 0.05)
    r = JointSolver(ident, VisionConfig().pairs, MeasureConfig()).solve(pts)["Joint_3_1"]
    assert math.isfinite(r.drift_sigma) and r.drift_sigma < 0.5 * r.q_sigma
    # Not identified: no residual known, the reading's own sigma stands (NaN says so).
    plain = JointSolver(markers, VisionConfig().pairs, MeasureConfig()).solve(pts)["Joint_3_1"]
    assert math.isnan(plain.drift_sigma) and plain.q_sigma == pytest.approx(r.q_sigma)
    assert ident.copy().residual_sigma_mm == ident.residual_sigma_mm


def test_missing_reference_marker_makes_the_joint_invalid(markers: MarkerModel) -> None:
    solver = JointSolver(markers, VisionConfig().pairs, MeasureConfig(use_all_pairs=False))
    pts = _points(markers, {}, np.random.default_rng(8), 0.0)
    del pts["Ref_2"]
    r = solver.solve(pts)["Joint_3_1"]
    assert not r.valid and r.pairs_used == 0


NOMINAL = DEFAULT_URDF.read_text()


def _pair_alone(pts: dict[str, MarkerPoint]) -> dict[str, MarkerPoint]:
    """Only the middle slider's marker and the Joint_1_1 marker seen: its folded pair, and
    no other joint measured to tell its branches apart by."""
    return {n: p for n, p in pts.items() if n in ("Joint_3_1", "Joint_1_1")}


def test_a_folded_pair_alone_reads_its_joint_where_its_mirror_is_past_the_travel(
    markers: MarkerModel,
) -> None:
    # Ref_2 hidden: the middle slider is left its pair to the Joint_1_1 marker, whose
    # distance folds at -23 mm. Past the fold's mirror of the travel's end (-14.75 mm, a few
    # mm more for the markers' places known to 0.4 mm: valid from -11 mm) one value fits
    # within the travel; between it and the end, two do.
    solver = JointSolver(markers, VisionConfig().pairs, MeasureConfig())
    rng = np.random.default_rng(12)
    for q in (-0.009, -0.004, 0.0, 0.011, 0.028):
        pts = _points(markers, {"Joint_3_1": q}, rng, 0.02)
        del pts["Ref_2"]
        r = solver.solve(pts)["Joint_3_1"]
        assert r.valid and r.pairs_used == 1, q
        assert abs(r.q - q) < 4.0 * r.q_sigma, q
    for q in (-0.027, -0.019):
        pts = _points(markers, {"Joint_3_1": q}, rng, 0.02)
        assert not solver.solve(_pair_alone(pts))["Joint_3_1"].valid, q


def test_a_reading_two_values_fit_names_both_and_is_taken_near_a_known_place(
    markers: MarkerModel,
) -> None:
    # Ref_2 hidden, the slider at -20 mm: its pair to the Joint_1_1 marker fits there and at
    # the fold's mirror, -26 mm. Told the joint lies within 2.5 mm of -18.8 mm (the MCU's
    # count, two steps off), the reading is the branch there; told the fold itself, neither.
    solver = JointSolver(markers, VisionConfig().pairs, MeasureConfig())
    q = -0.020
    pts = _points(markers, {"Joint_3_1": q}, np.random.default_rng(14), 0.02)
    r = solver.solve(_pair_alone(pts))["Joint_3_1"]
    assert not r.valid and len(r.branches) == 2
    assert min(abs(b - q) for b in r.branches) < 3.0 * r.q_sigma
    assert max(abs(b - q) for b in r.branches) > 0.004
    got = r.near(q + 0.0012, 0.0025)
    assert got is not None and got.measured and abs(got.q - q) < 3.0 * r.q_sigma
    assert r.near(-0.023, 0.0025) is None
    # A reading one value fits has no branches to choose from.
    pts = _points(markers, {"Joint_3_1": 0.005}, np.random.default_rng(15), 0.02)
    del pts["Ref_2"]
    one = solver.solve(pts)["Joint_3_1"]
    assert one.valid and one.branches == () and one.near(0.005, 0.0025) is None


def test_a_folded_reading_is_told_apart_by_the_other_joints_markers(
    markers: MarkerModel,
) -> None:
    # Ref_2 hidden, the slider inside the fold's mirror of its travel, the other joints
    # anywhere: the Joint_3_1 marker's distances to the markers of the measured joints fit
    # one branch only. Closer to the fold than the pairs can tell, it stays unread.
    solver = JointSolver(markers, VisionConfig().pairs, MeasureConfig())
    rng = np.random.default_rng(16)
    read = 0
    for q in (-0.0295, -0.027, -0.025, -0.021, -0.019, -0.016, -0.023):
        others = {j: float(rng.uniform(*markers.joint_range(j))) for j in solver.pairs}
        del others["Joint_3_1"]
        pts = _points(markers, {**others, "Joint_3_1": q}, rng, 0.02)
        del pts["Ref_2"]
        folded = solver.solve(_pair_alone(pts))["Joint_3_1"]
        r = solver.solve(pts)["Joint_3_1"]
        if r.valid:
            read += 1
            assert folded.branches and r.branches == () and r.measured, q
            assert abs(r.q - q) < 3.0 * r.q_sigma and abs(r.q - q) < 0.001, q
        else:
            assert abs(q + 0.023) < 0.0015, q
    assert read >= 6


def test_on_as_built_robots_a_told_apart_reading_is_on_its_true_branch(
    markers: MarkerModel,
) -> None:
    # Robots as built (markers, origins, axes off; each coupled carriage skewed up to
    # 8 mrad), read with the URDF's markers, Ref_2 hidden, the slider inside the mirror
    # band: a reading the cross pairs resolve is as near as a reading with Ref_2 seen (diag
    # over 20 robots: max 1.86 mm, against 2.52 seen), never the mirror's.
    layout = [ChannelLayout("Joint_0", 1), ChannelLayout("Joint_1_1", 2)]
    layout += [ChannelLayout("Joint_1_2", 2), ChannelLayout("Joint_3_1", 1)]
    solver = JointSolver(markers, VisionConfig().pairs, MeasureConfig())
    rng = np.random.default_rng(18)
    errors = []
    for seed in range(4):
        built = draw_as_built(
            SimBuildConfig(), SimCameraConfig(), NOMINAL, layout, np.random.default_rng(seed)
        )
        truth = MarkerModel(pin.buildModelFromXML(built.urdf_text), built.urdf_text)
        for _ in range(20):
            q = {
                "Joint_0": rng.uniform(-0.5, 0.5),
                "Joint_1_1": rng.uniform(-0.025, 0.025),
                "Joint_1_2": rng.uniform(-0.025, 0.025),
                "Joint_3_1": rng.uniform(-0.031, -0.015),
            }
            for j in ("Joint_1_1", "Joint_1_2"):
                q[j + SKEW_SUFFIX] = rng.uniform(-0.008, 0.008)
            pts = {
                n: MarkerPoint(n, c * 1000.0 + rng.normal(0, 0.1, 3), np.eye(3) * 0.01)
                for n, c in truth.centres_m(q).items()
                if n not in ("Ref_2", "Joint_4_1")
            }
            solver.reset()
            r = solver.solve(pts)["Joint_3_1"]
            folded = solver.solve(_pair_alone(pts))["Joint_3_1"]
            if not (r.valid and folded.branches):
                continue
            error = abs(r.q - q["Joint_3_1"])
            # Near the truth, not at the mirror, and within a few of its own sigmas.
            assert error < 0.0025 and error < 4.0 * r.q_sigma, (seed, q)
            errors.append(error)
    assert len(errors) >= 30 and float(np.median(errors)) < 0.001


def test_cross_pairs_take_a_branch_only_where_it_alone_fits(markers: MarkerModel) -> None:
    # The rule itself, on distances made to order: the true ones single out the true
    # branch; 6 mm off on every cross pair (a disc taken for another) fit neither branch;
    # distances half way between the branches' own, which fit both about equally, leave
    # neither taken even where every distance would be allowed to fit.
    solver = JointSolver(markers, VisionConfig().pairs, MeasureConfig())
    q, others = -0.026, {"Joint_0": 0.1, "Joint_1_1": 0.01, "Joint_1_2": -0.012}
    pts = _points(markers, {**others, "Joint_3_1": q}, np.random.default_rng(17), 0.0)
    folded = solver.solve(_pair_alone(pts))["Joint_3_1"]
    assert len(folded.branches) == 2
    seen = frozenset(pts) - {"Ref_2"}

    def at(config: dict[str, float], off_mm: float = 0.0) -> Callable[[str, str], Any]:
        c = markers.centres_m(config)
        return lambda a, b: (float(np.linalg.norm(c[a] - c[b])) * 1e3 + off_mm, 0.02**2)

    def resolve(geometry: Callable[[str, str], Any], lenient: bool = False) -> JointReading | None:
        return solver.cross_pairs.resolve(
            folded,
            {j: (v, 1e-5) for j, v in others.items()},
            seen,
            geometry,
            lambda a, b: 2 * 0.4**2,
            lambda r, v: lenient or abs(r) <= max(1.0, 5.0 * math.sqrt(v)),
        )

    got = resolve(at({**others, "Joint_3_1": q}))
    assert got is not None and got.measured and abs(got.q - q) < 1e-4
    assert resolve(at({**others, "Joint_3_1": q}, 6.0)) is None
    mirror = max(folded.branches, key=lambda b: abs(b - q))
    halfway = {**others, "Joint_3_1": 0.5 * (q + mirror)}
    assert resolve(at(halfway), lenient=True) is None
    assert resolve(at({**others, "Joint_3_1": q}), lenient=True) is not None


def test_a_reading_on_a_predicted_marker_is_read_again_from_the_seen_ones(
    markers: MarkerModel,
) -> None:
    # Ref_2's track coasts on a prediction 2 mm off: the middle slider read from it would
    # be a guess, from its pair to the seen Joint_1_1 marker a measurement.
    solver = JointSolver(markers, VisionConfig().pairs, MeasureConfig())
    q = 0.006
    pts = _points(markers, {"Joint_3_1": q}, np.random.default_rng(13), 0.02)
    pts["Ref_2"] = dataclasses.replace(pts["Ref_2"], p_mm=pts["Ref_2"].p_mm + 2.0)
    r = solver.solve(pts, frozenset({"Ref_2"}))["Joint_3_1"]
    assert r.measured and not r.coasted and r.pairs_used == 1
    assert abs(r.q - q) < 4.0 * r.q_sigma
    # With nothing seen to read it from, the coasted reading stands, and says so.
    both = solver.solve(pts, frozenset({"Ref_2", "Joint_1_1"}))["Joint_3_1"]
    assert both.coasted and not both.measured


def test_a_marker_just_off_the_tilt_axis_keeps_its_second_pair(markers: MarkerModel) -> None:
    # Identified, the middle slider's marker sits 0.6 mm off the passive tilt's axis: every
    # pair of it, the configured one to Ref_2 too, now moves with the tilt. The pair to the
    # Joint_1_1 marker makes no assumption the configured one does not (the tilt at zero in
    # the tables): it still measures the slider beside it, as on the design.
    off = pin.SE3(np.eye(3), np.array([0.6e-3, 0.0, 0.1e-3]))
    specs = tuple(
        dataclasses.replace(s, T_frame_face=s.T_frame_face * off) if s.name == "Joint_3_1" else s
        for s in markers.specs
    )
    moved = MarkerModel(markers.model, markers.urdf_text, specs)
    solver = JointSolver(moved, VisionConfig().pairs, MeasureConfig())
    design = JointSolver(markers, VisionConfig().pairs, MeasureConfig())
    assert solver.pairs_for("Joint_3_1") == design.pairs_for("Joint_3_1")
    assert ("Joint_1_1", "Joint_3_1") in solver.pairs_for("Joint_3_1")
    # Nothing that moves with another actuated joint joins: Joint_1_2's pairs stay its own.
    assert solver.pairs_for("Joint_1_2") == design.pairs_for("Joint_1_2")
    pts = _points(moved, {"Joint_3_1": 0.012}, np.random.default_rng(3), 0.0)
    r = solver.solve(pts)["Joint_3_1"]
    assert r.valid and r.pairs_used == 2 and abs(r.q - 0.012) < 1e-6


def test_a_marker_read_at_its_neighbours_place_makes_the_joint_invalid(
    markers: MarkerModel,
) -> None:
    # The tracker once took Joint_1_1's disc (same colour) for Joint_3_1's. The primary
    # pair alone then gives a plausible value; the other pairs through that marker cannot
    # all agree with it, and the reading must say so rather than report a wrong joint.
    solver = JointSolver(markers, VisionConfig().pairs, MeasureConfig())
    q = {"Joint_1_1": 0.001, "Joint_3_1": 0.005}
    pts = _points(markers, q, np.random.default_rng(9), 0.05)
    good = solver.solve(pts)["Joint_3_1"]
    assert good.valid and good.pairs_used >= 2 and abs(good.q - 0.005) < 1e-4
    swapped = {
        **pts,
        "Joint_3_1": MarkerPoint("Joint_3_1", pts["Joint_1_1"].p_mm, pts["Joint_1_1"].cov_mm2),
    }
    bad = solver.solve(swapped)["Joint_3_1"]
    assert not bad.valid
    assert solver.solve(swapped)["Joint_1_2"].valid  # joints without that marker unaffected


def test_distances_past_the_end_of_a_joint_s_travel_are_read_past_it(
    markers: MarkerModel,
) -> None:
    # Seen in bench targets (robot 2001): the hub's tracker took a disc of its colour 215 mm
    # from the Joint_3_1 marker (126.5 mm at most), that marker coasted (its point's
    # covariance grown, so every residual fitted), and the reading was Joint_4_1 at its
    # lower limit, valid: a push 40 mm deep read as -27 mm.
    solver = JointSolver(markers, VisionConfig().pairs, MeasureConfig())
    lo, _ = markers.joint_range("Joint_4_1")
    rng = np.random.default_rng(11)
    near = solver.solve(_points(markers, {"Joint_4_1": lo - 0.002}, rng, 0.0))["Joint_4_1"]
    assert near.valid and near.q == pytest.approx(lo - 0.002, abs=2e-4)
    pts = _points(markers, {"Joint_4_1": lo}, rng, 0.0)
    hub, ref = pts["Joint_4_1"].p_mm, pts["Joint_3_1"].p_mm
    far = ref + (hub - ref) * 215.0 / float(np.linalg.norm(hub - ref))
    wrong = {
        **pts,
        "Joint_4_1": MarkerPoint("Joint_4_1", far, pts["Joint_4_1"].cov_mm2),
        "Joint_3_1": MarkerPoint("Joint_3_1", ref, np.eye(3) * 40.0**2),  # coasting long
    }
    r = solver.solve(wrong)["Joint_4_1"]
    assert not r.valid and r.q < lo - 0.05
    # What vision/wrongblob.py tells a wrong disc by: tens of mm (88.5 past the end, less
    # the 6 mm margin), not a model's tenths.
    assert r.residual_mm > 80.0 and near.residual_mm < 0.01


def test_pair_without_a_marker_is_refused(markers: MarkerModel) -> None:
    with pytest.raises(ValueError, match="marker"):
        JointSolver(markers, {"Joint_0": "Ref_9"}, MeasureConfig())


def test_a_camera_scale_error_is_learned_from_rigid_pairs(markers: MarkerModel) -> None:
    solver = JointSolver(markers, VisionConfig().pairs, MeasureConfig())
    assert ("Joint_0", "Ref_1") in solver.rigid_pairs  # both on the rotating platform
    rng = np.random.default_rng(9)
    q = {"Joint_1_1": 0.03, "Joint_3_1": -0.02, "Joint_0": 0.5}
    for _ in range(50):
        pts = _points(markers, q, rng, 0.05)
        # A 1 % depth scale error scales every point about the camera centre.
        pts = {n: MarkerPoint(n, p.p_mm * 1.01, p.cov_mm2) for n, p in pts.items()}
        got = solver.solve(pts)
    assert abs(solver.scale - 1.01) < 5e-4
    # One frame's noise is ~0.05 mm; a 1 % error on the ~80 mm distance would be 0.8 mm.
    assert abs(got["Joint_1_1"].q - 0.03) < 2e-4
    unscaled = JointSolver(
        markers, VisionConfig().pairs, MeasureConfig(scale_from_rigid_pairs=False)
    ).solve(pts)
    assert abs(unscaled["Joint_1_1"].q - 0.03) > 5e-4


def test_one_point_undistortion_inverts_the_lens_as_the_array_form_does() -> None:
    from needled.vision.frame import distort_normalised, undistort_normalised

    k = (-0.12, 0.05, 0.001, -0.0008, -0.01)  # a few per cent at the corners
    intr = Intrinsics(1280, 720, 910.0, 905.0, 641.5, 362.0, k)
    x = np.array([-0.6, -0.2, 0.0, 0.3, 0.65])
    y = np.array([-0.35, 0.1, 0.0, -0.2, 0.38])
    xd, yd = distort_normalised(x, y, k)
    ux, uy = undistort_normalised(xd, yd, k)
    for i in range(len(x)):
        u_px, v_px = xd[i] * intr.fx_px + intr.cx_px, yd[i] * intr.fy_px + intr.cy_px
        got = intr.undistort_px(float(u_px), float(v_px))
        ideal = (x[i] * intr.fx_px + intr.cx_px, y[i] * intr.fy_px + intr.cy_px)
        assert got == pytest.approx(ideal, abs=1e-3)  # px: the lens undone
        assert got == pytest.approx(
            (ux[i] * intr.fx_px + intr.cx_px, uy[i] * intr.fy_px + intr.cy_px), abs=1e-9
        )


def _design(u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.column_stack([np.ones(len(z)), u, v, z])


def test_the_plane_fit_recovers_a_tilted_plane_and_refuses_a_line_of_pixels() -> None:
    rng = np.random.default_rng(3)
    u, v = rng.uniform(-8.0, 8.0, 300), rng.uniform(-8.0, 8.0, 300)
    z = 452.5 + 0.8 * u - 0.3 * v
    coef, rss = _plane(_design(u, v, z))
    assert np.allclose(coef, [452.5, 0.8, -0.3], atol=1e-9)
    assert abs(rss) < 1e-6
    # The same as numpy's least squares on noisy depth, residual sum included: taken as
    # z'z - c'X'z, it must survive the cancellation at half a metre.
    zn = z + rng.normal(0.0, 0.2, 300)
    a = np.column_stack([np.ones(300), u, v])
    ref, ref_rss = np.linalg.lstsq(a, zn, rcond=None)[:2]
    coef, rss = _plane(_design(u, v, zn))
    assert np.allclose(coef, ref, atol=1e-9)
    assert rss == pytest.approx(float(ref_rss[0]), rel=1e-6)
    # Pixels on one row (v = 0 for all) support no plane.
    with pytest.raises(np.linalg.LinAlgError):
        _plane(_design(u, np.zeros(300), z))


def test_the_written_out_covariance_is_j_d_jt() -> None:
    rng = np.random.default_rng(4)
    for _ in range(20):
        u, v = rng.uniform(0, 400), rng.uniform(0, 200)
        z, s, sz = rng.uniform(200, 600), rng.uniform(0.05, 2.0), rng.uniform(0.1, 3.0)
        j = np.array(
            [
                [z / INTR.fx_px, 0.0, (u - INTR.cx_px) / INTR.fx_px],
                [0.0, z / INTR.fy_px, (v - INTR.cy_px) / INTR.fy_px],
                [0.0, 0.0, 1.0],
            ]
        )
        ref = j @ np.diag([s * s, s * s, sz * sz]) @ j.T
        assert np.allclose(point_covariance_mm2(INTR, u, v, z, s, sz), ref, rtol=1e-12, atol=0)
