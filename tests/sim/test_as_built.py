"""The simulated robot is built, not copied ([sim.build]): its URDF, racks, carriages and
camera differ from the nominal ones by the drawn errors, and the renderer, the motors and
the true needle use the robot as built."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pinocchio as pin
import pytest

from needled.kinematics.model import DEFAULT_URDF
from needled.kinematics.needle_line import NeedleLine
from needled.kinematics.service import Kinematics
from needled.kinematics.settings import KinematicsConfig
from needled.sim.asbuilt import (
    NEEDLE_PLAY,
    NEEDLE_ROLL,
    SKEW_SUFFIX,
    ChannelLayout,
    TrueNeedleLine,
    draw_as_built,
)
from needled.sim.lens import Lens
from needled.sim.motors import SimMotors
from needled.sim.needle import SimNeedle, SimNeedleConfig
from needled.sim.render import SimRenderer
from needled.sim.settings import SimBuildConfig, SimCameraConfig, SimMotorsConfig
from needled.vision.frame import Intrinsics
from needled.vision.markers import MarkerModel

NOMINAL = DEFAULT_URDF.read_text()
LAYOUT = [
    ChannelLayout("Joint_0", 1),
    ChannelLayout("Joint_1_1", 2),
    ChannelLayout("Joint_1_2", 2),
    ChannelLayout("Joint_3_1", 1),
]
CAMERA = SimCameraConfig()


def _build(seed: int, **cfg: object):  # type: ignore[no-untyped-def]
    return draw_as_built(
        SimBuildConfig(**cfg), CAMERA, NOMINAL, LAYOUT, np.random.default_rng(seed)
    )


def _random_joints(rng: np.random.Generator) -> dict[str, float]:
    """Actuated joints drawn within the travel the targets use."""
    return {
        "Joint_0": rng.uniform(-0.5, 0.5),
        "Joint_1_1": rng.uniform(-0.02, 0.02),
        "Joint_1_2": rng.uniform(-0.02, 0.02),
        "Joint_3_1": rng.uniform(-0.01, 0.01),
    }


def _marker_centres(urdf_text: str) -> dict[str, np.ndarray]:
    return MarkerModel(pin.buildModelFromXML(urdf_text), urdf_text).centres_m({})


def test_disabled_is_the_nominal_robot_exactly() -> None:
    """The URDF as given, with only the needle's play and roll joints added (at zero: no part
    moves)."""
    b = _build(1, enabled=False)
    built, nominal = pin.buildModelFromXML(b.urdf_text), pin.buildModelFromXML(NOMINAL)
    assert built.njoints == nominal.njoints + len(NEEDLE_PLAY) + 1
    assert all(built.getJointId(j) < built.njoints for j in (*NEEDLE_PLAY, NEEDLE_ROLL))
    bd, nd = built.createData(), nominal.createData()
    pin.framesForwardKinematics(built, bd, pin.neutral(built))
    pin.framesForwardKinematics(nominal, nd, pin.neutral(nominal))
    for f in nominal.frames:
        got = bd.oMf[built.getFrameId(f.name)]
        assert np.allclose(got.homogeneous, nd.oMf[nominal.getFrameId(f.name)].homogeneous)
    assert b.skew_joints == {} and b.upper_stop_frac == {}
    assert all(s == 1.0 for row in b.pitch_scale for s in row)
    assert b.lens == Lens.of(
        Intrinsics(
            1280, 720, CAMERA.fx_px, CAMERA.fy_px, CAMERA.cx_px, CAMERA.cy_px, CAMERA.distortion
        )
    )


def test_markers_joints_and_racks_are_off_by_the_drawn_magnitudes() -> None:
    nominal = _marker_centres(NOMINAL)
    marker_mm, pitch = [], []
    for seed in range(20):
        b = _build(seed)
        built = _marker_centres(b.urdf_text)
        # Ref_0 sits on the base, so only its own placement moves it: 0.3 mm per axis.
        marker_mm.append((built["Ref_0"] - nominal["Ref_0"]) * 1000.0)
        pitch += [s - 1.0 for row in b.pitch_scale for s in row]
        tilts = [j["axis_tilt_deg"] for j in b.offsets["joints"].values() if "axis_tilt_deg" in j]
        assert len(tilts) == 9 and 0.0 < max(tilts) < 2.0  # 9 moving joints, 0.2 deg sigma
    sd = float(np.std(np.concatenate(marker_mm)))
    assert 0.2 < sd < 0.4, sd
    assert 0.005 < float(np.std(pitch)) < 0.009
    # Every seed draws another robot; the same seed the same one.
    assert _build(3).urdf_text == _build(3).urdf_text != _build(4).urdf_text


def test_coupled_carriages_skew_when_their_motors_disagree() -> None:
    b = _build(1)
    assert b.skew_joints == {1: "Joint_1_1" + SKEW_SUFFIX, 2: "Joint_1_2" + SKEW_SUFFIX}
    model = pin.buildModelFromXML(b.urdf_text)
    assert model.existJointName("Joint_1_1" + SKEW_SUFFIX)
    # Two racks 150 mm apart, 1.25 mm apart in travel: the carriage yaws 8.3 mrad.
    skew = b.skews([[0.0], [0.010, 0.01125], [0.0, 0.0], [0.0]])
    assert skew["Joint_1_1" + SKEW_SUFFIX] == pytest.approx(-0.00125 / 0.150, rel=1e-3)
    assert skew["Joint_1_2" + SKEW_SUFFIX] == 0.0
    mm = MarkerModel(model, b.urdf_text)
    straight = mm.centres_m({"Joint_1_1": 0.0105})["Joint_1_1"]
    skewed = mm.centres_m({"Joint_1_1": 0.0105, **skew})["Joint_1_1"]
    # The marker sits 45 mm off the carriage's centre line: ~0.37 mm of yaw at it.
    assert 0.2e-3 < float(np.linalg.norm(skewed - straight)) < 0.6e-3


def test_motors_step_with_their_own_pitch_and_a_short_joint_stops_early() -> None:
    kin = Kinematics(KinematicsConfig())
    kin.build()
    assert kin.steps is not None and kin.model is not None
    b = _build(2, short_travel_joint="Joint_3_1")
    motors = SimMotors.from_robot(
        SimMotorsConfig(
            power_up_offset_max_steps=0,
            coupled_mismatch_max_steps=0,
            grid_offset_max_steps=0.0,
            lost_step_probability_any_rate=0.0,
        ),
        np.random.default_rng(1),
        kin.steps,
        kin.model,
        pitch_scale=b.pitch_scale,
        upper_stop_frac=b.upper_stop_frac,
    )
    for phase in (1, 2, 3, 0) * 10:  # 40 steps forward on every channel
        for ch in range(4):
            motors.apply_phase(ch, phase, 4.0)
    pos = motors.motor_positions()
    assert pos[1][0] == pytest.approx(40 * 0.000625 * b.pitch_scale[1][0])
    assert pos[1][1] == pytest.approx(40 * 0.000625 * b.pitch_scale[1][1])
    # The middle joint (50 steps of travel each way) stops 0.77 of its 100 steps from the
    # lower end: at +27 steps, not +40.
    assert motors.true_steps(3) == (27,)


def test_true_needle_line_on_the_nominal_robot_is_the_closed_forms() -> None:
    kin = Kinematics(KinematicsConfig())
    kin.build()
    joints = {"Joint_0": 0.3, "Joint_1_1": 0.012, "Joint_1_2": -0.008, "Joint_3_1": 0.006}
    top, bottom = NeedleLine(kin).line_mm(joints)  # type: ignore[misc]
    t_top, t_bottom = TrueNeedleLine(NOMINAL).guides_m(joints, {})
    assert np.allclose(t_top * 1e3, top, atol=1e-6) and np.allclose(
        t_bottom * 1e3, bottom, atol=1e-6
    )
    # As built, the guides are elsewhere by the drawn tenths of a millimetre.
    b_top, _b_bottom = TrueNeedleLine(_build(1).urdf_text).guides_m(joints, {})
    assert 0.05 < float(np.linalg.norm(b_top * 1e3 - top)) < 3.0


def test_lens_matches_opencv_and_rays_invert_it() -> None:
    lens = _build(5).lens
    pts = np.random.default_rng(0).uniform([-0.15, -0.1, 0.3], [0.15, 0.1, 0.5], (50, 3))
    uv = lens.project(pts)
    k = np.array([[lens.fx_px, 0, lens.cx_px], [0, lens.fy_px, lens.cy_px], [0, 0, 1.0]])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k, np.array(lens.distortion))
    assert np.allclose(uv, ref.reshape(-1, 2), atol=1e-6)
    xs, ys = lens.rays(uv[:, 0], uv[:, 1])
    assert np.allclose(xs, pts[:, 0] / pts[:, 2], atol=1e-9)
    assert np.allclose(ys, pts[:, 1] / pts[:, 2], atol=1e-9)
    # The camera reports other optics than it has.
    assert abs(lens.fx_px - CAMERA.fx_px) > 0.0 and lens.distortion != CAMERA.distortion


def _renderer(**cam: object) -> SimRenderer:
    markers = MarkerModel(pin.buildModelFromXML(NOMINAL), NOMINAL)
    base = {"pixel_noise_8bit": 0.0, "occlusion_probability": 0.0, "clutter_count": 0}
    return SimRenderer(SimCameraConfig(**{**base, **cam}), markers, seed=2)


def test_a_marker_under_the_lamps_mirror_point_shines() -> None:
    r = _renderer(cables_across=0, gloves_beside=0)
    # Find where the mirror point lies at the middle marker's height, put the marker there.
    joints = {"Joint_1_1": 0.0, "Joint_3_1": -0.008}
    shiny = r.render(0.0, lambda t: joints).colour_bgr
    matte = _renderer(cables_across=0, gloves_beside=0, specular_gain=0.0)
    plain = matte.render(0.0, lambda t: joints).colour_bgr
    u, v = (round(c) for c in r.true_pixel_centres(joints)["Joint_3_1"])
    patch = (slice(v - 6, v + 7), slice(u - 6, u + 7))
    hsv_shiny = cv2.cvtColor(shiny[patch], cv2.COLOR_BGR2HSV)[..., 1]
    hsv_plain = cv2.cvtColor(plain[patch], cv2.COLOR_BGR2HSV)[..., 1]
    assert int(hsv_shiny.min()) < int(hsv_plain.min()) - 40  # a desaturated spot on the disc
    far = r.true_pixel_centres(joints)["Ref_0"]
    uf, vf = (round(c) for c in far)
    far_patch = (slice(vf - 4, vf + 5), slice(uf - 4, uf + 5))
    assert np.array_equal(shiny[far_patch], plain[far_patch])  # a disc far from it does not


def test_cables_lie_across_the_robot() -> None:
    with_cables = _renderer(cables_across=2, gloves_beside=0).render(0.0, lambda t: {})
    without = _renderer(cables_across=0, gloves_beside=0).render(0.0, lambda t: {})
    r = _renderer(cables_across=0, gloves_beside=0)
    from needled.sim.clutter import robot_mask

    inside = robot_mask(r, 1) > 0
    changed = (
        np.abs(with_cables.colour_bgr.astype(int) - without.colour_bgr.astype(int)).sum(axis=2) > 30
    )
    assert int((changed & inside).sum()) > 500  # over the robot's own parts, not only beside


def test_undistorting_a_pixel_inverts_the_lens() -> None:
    lens = _build(7).lens
    intr = Intrinsics(1280, 720, lens.fx_px, lens.fy_px, lens.cx_px, lens.cy_px, lens.distortion)
    p = np.array([[0.12, -0.07, 0.4]])
    u, v = lens.project(p)[0]
    uu, vv = intr.undistort_px(float(u), float(v))
    assert math.isclose(uu, lens.fx_px * 0.3 + lens.cx_px, abs_tol=1e-6)
    assert math.isclose(vv, lens.fy_px * -0.175 + lens.cy_px, abs_tol=1e-6)


def test_the_needle_settles_where_scipys_trust_region_puts_it(
    caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The simulator's settling fit is Gauss-Newton (scipy.optimize is 0.6 s of its start):
    on as-built robots at random in-travel joints, from no start at all (zeros, as the
    nominal test above) as from the plan's, it lands where its least_squares fallback does,
    without falling back."""
    from needled.sim import asbuilt

    rng = np.random.default_rng(5)
    caplog.set_level("WARNING", logger="needled.sim")
    cases = []
    for seed in range(4):
        line = TrueNeedleLine(_build(seed).urdf_text)
        for _ in range(6):
            joints = _random_joints(rng)
            for start in ({}, {p: rng.uniform(-0.02, 0.02) for p in line.PASSIVE}):
                cases.append((line, joints, start, line.settle(joints, start)))
    assert len(cases) == 48
    assert "fell back" not in caplog.text
    # The same fits by scipy's trust region alone: the settling's own fallback.
    monkeypatch.setattr(asbuilt, "gauss_newton", lambda *a: None)
    for line, joints, start, (top, bottom, passive) in cases:
        ref_top, ref_bottom, ref = line.settle(joints, start)
        assert [passive[j] for j in line.PASSIVE] == pytest.approx(
            [ref[j] for j in line.PASSIVE], abs=1e-9
        )
        assert np.allclose(top, ref_top, atol=1e-9)
        assert np.allclose(bottom, ref_bottom, atol=1e-9)
    assert "fell back" in caplog.text


def test_the_drawn_needle_rides_the_line_the_hands_needle_lies_on() -> None:
    """The needle is one straight part through both guide holes, their clearance included:
    the needle the renderer draws (its tip frame, and so its hub marker) lies on the held
    needle's real line at every push, though an as-built hole sits a few tenths of a mm off
    the insertion slide's axis; held the other way round (rolled half a turn), its hub is
    on the other side of that line. Without its play the drawn tip missed that line by
    0.16-0.90 mm (seeds 0-3, 3 poses each, 2 pushes)."""
    rng = np.random.default_rng(11)
    needle = SimNeedle(SimNeedleConfig(), np.random.default_rng(3))
    missed_without_play = []
    for seed in range(4):
        line = TrueNeedleLine(_build(seed).urdf_text)
        m = line.model
        d = m.createData()
        tip, hub = m.getFrameId("needle_tip_1"), m.getFrameId("marker_Joint_4_1")
        for _ in range(3):
            joints = _random_joints(rng)
            top, bottom, passive = line.settle(joints, {})
            held = needle.load(top, bottom, 0.12, 0.0)
            settled = {**joints, **passive}
            q00, per_m0 = line.insertion_map(settled)
            across = []
            for roll in (0.0, math.pi):
                play, q0, per_m = line.needle_joints(settled, held.top_m, held.axis, roll)
                assert set(play) == {*NEEDLE_PLAY, NEEDLE_ROLL} and play[NEEDLE_ROLL] == roll
                cases = [(play, q0, per_m)] + ([({}, q00, per_m0)] if roll == 0.0 else [])
                for push in (0.08, 0.13):
                    for fixed, a, b in cases:
                        q = pin.neutral(m)
                        for name, v in {**settled, **fixed, "Joint_4_1": a + b * push}.items():
                            q[m.idx_qs[m.getJointId(name)]] = v
                        pin.framesForwardKinematics(m, d, q)
                        on_line = held.top_m + push * held.axis
                        miss = np.linalg.norm(d.oMf[tip].translation - on_line)
                        if not fixed:
                            missed_without_play.append(miss)
                            continue
                        assert miss < 1e-7  # at both pushes: the tip's path is the line
                        w = d.oMf[hub].translation - on_line
                        across.append(w - (w @ held.axis) * held.axis)
            # The flag stands 15 mm off the needle: rolled half a turn, on the other side.
            assert 0.014 < np.linalg.norm(across[0]) < 0.016
            assert np.allclose(across[2], -across[0], atol=1e-6)
    assert max(missed_without_play) > 1e-4  # the play is what puts it there
