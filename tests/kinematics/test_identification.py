"""Identification: the fit recovers an as-built robot from camera points at a sweep's stops
(synthetic points from the simulator's as-built model, noise added), names what it cannot
observe, refuses data that do not fit; the file is tied to its URDF and changes the model."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from needled.kinematics.identified import (
    Identification,
    IdentificationFileError,
    MarkerFix,
    PitchFix,
    urdf_sha256,
    with_identified_steps,
)
from needled.kinematics.identify_fit import (
    IdentificationFit,
    IdentificationRefused,
    Stop,
    find_lost_steps,
    fit_in_process,
)
from needled.kinematics.model import DEFAULT_URDF, RobotModel
from needled.kinematics.service import Kinematics
from needled.kinematics.settings import KinematicsConfig
from needled.kinematics.steps import StepModel
from needled.sim.asbuilt import ChannelLayout, draw_as_built
from needled.sim.optics import camera_pose
from needled.sim.settings import SimBuildConfig, SimCameraConfig
from needled.vision.markers import MarkerModel

LAYOUT = [
    ChannelLayout("Joint_0", 1),
    ChannelLayout("Joint_1_1", 2),
    ChannelLayout("Joint_1_2", 2),
    ChannelLayout("Joint_3_1", 1),
]
HALF = {0: 170, 1: 56, 2: 56, 3: 50}


def _plan(rng: np.random.Generator) -> list[dict[int, int]]:
    out = [{0: 0, 1: 0, 2: 0, 3: 0}]
    frac = {0: 0.6, 1: 0.85, 2: 0.85, 3: 0.85}
    for c in range(4):
        for f in (-1, -0.6, -0.2, 0.25, 0.65, 1.0):
            out.append({**{k: 0 for k in range(4)}, c: round(f * frac[c] * HALF[c])})
    out += [{c: int(rng.uniform(-0.6, 0.6) * HALF[c]) for c in range(4)} for _ in range(4)]
    return out


def _synthetic(seed: int, noise_mm: float, **build: object):  # type: ignore[no-untyped-def]
    built = draw_as_built(
        SimBuildConfig(**build),
        SimCameraConfig(),
        DEFAULT_URDF.read_text(),
        LAYOUT,
        np.random.default_rng(seed),
    )
    truth = MarkerModel(pin.buildModelFromXML(built.urdf_text), built.urdf_text)
    robot = RobotModel.load()
    steps = StepModel.from_config(KinematicsConfig(), robot)
    r_rc, t_rc = camera_pose(SimCameraConfig())
    rng = np.random.default_rng(seed + 100)
    zero = {0: 0.3, 1: -0.2, 2: 0.4, 3: 0.1}  # calibration's zeros, a fraction of a step off
    pitch = {c: float(np.mean(built.pitch_scale[c])) for c in range(4)}

    def true_mm(counts: dict[int, int]) -> dict[str, np.ndarray]:
        joints = {
            s.joint: s.sign * s.step * pitch[c] * (counts[c] - zero[c])
            for c, s in steps.channels.items()
        }
        return {n: ((p - t_rc) @ r_rc) * 1000.0 for n, p in truth.centres_m(joints).items()}

    stops = []
    for counts in _plan(rng):
        pts = {
            n: p + rng.normal(0.0, [noise_mm, noise_mm, 4 * noise_mm])
            for n, p in true_mm(counts).items()
        }
        stops.append(Stop(counts, pts))
    return robot, steps, stops, true_mm, pitch


@pytest.mark.parametrize("seed", [1, 7])
def test_the_fit_recovers_an_as_built_robot(seed: int) -> None:
    robot, steps, stops, true_mm, pitch = _synthetic(seed, 0.05)
    fit = IdentificationFit(robot, steps, 0.4, free_scale=False)
    # The needle-hub marker rides the hand's insertion: a sweep of the motors cannot place
    # it (its points in these stops are ignored), every other marker it does.
    assert set(fit.markers) == set(robot.markers) - {"Joint_4_1"}
    r = fit.fit(stops, max_residual_mm=0.5)
    assert r.residual_rms_mm < 0.3  # the injected noise: ~0.21 mm RMS in 3D
    assert "Joint_4_1" not in r.offsets_mm
    # What the identified model predicts the camera sees, against the truth (no noise).
    err = [
        np.linalg.norm(fit.predict_mm(r.x, s)[n] - true_mm(dict(s.counts))[n])
        for s in stops
        for n in fit.markers
    ]
    assert float(np.sqrt(np.mean(np.square(err)))) < 0.08
    for c, joint in ((0, "Joint_0"), (1, "Joint_1_1"), (2, "Joint_1_2"), (3, "Joint_3_1")):
        assert abs(r.pitch_scale[joint] / pitch[c] - 1.0) < 0.003, joint
    # The nominal model (no fit but the camera pose) misses by far more.
    x0 = fit.initial(stops)
    err0 = [
        np.linalg.norm(fit.predict_mm(x0, s)[n] - true_mm(dict(s.counts))[n])
        for s in stops
        for n in fit.markers
    ]
    assert float(np.sqrt(np.mean(np.square(err0)))) > 3 * float(np.sqrt(np.mean(np.square(err))))
    # Joint zeros against the markers they carry, along the joint's axis: named, not guessed.
    assert any("Joint_1_2 zero" in u and "Joint_1_2 offset x" in u for u in r.unobservable)


def test_data_that_do_not_fit_are_refused() -> None:
    robot, steps, stops, _true, _pitch = _synthetic(3, 0.05)
    # A marker taken for another in half the stops (their points swapped).
    bad = [
        Stop(
            s.counts, {**s.points_mm, "Ref_1": s.points_mm["Ref_2"], "Ref_2": s.points_mm["Ref_1"]}
        )
        if k % 2
        else s
        for k, s in enumerate(stops)
    ]
    with pytest.raises(IdentificationRefused, match="misses the camera by"):
        IdentificationFit(robot, steps, 0.4, free_scale=False).fit(bad, max_residual_mm=0.5)
    with pytest.raises(IdentificationRefused, match="at least 8"):
        IdentificationFit(robot, steps, 0.4, free_scale=False).fit(stops[:5], max_residual_mm=0.5)


def _ident(sha: str) -> Identification:
    return Identification(
        version=3,
        urdf_sha256=sha,
        markers={"Joint_1_1": MarkerFix((0.31, -0.12, 0.05), (0.03, 0.03, 0.08))},
        pitch={"Joint_1_1": PitchFix(1.0083, 0.0004)},
        length_reference="test",
    )


def test_the_file_is_tied_to_its_urdf_and_changes_the_model(tmp_path: Path) -> None:
    path = tmp_path / "ident.json"
    _ident(urdf_sha256(DEFAULT_URDF)).save(path)
    loaded = Identification.load(path, DEFAULT_URDF)
    assert loaded.pitch["Joint_1_1"].scale == 1.0083 and loaded.version == 3
    other = tmp_path / "other.urdf"
    other.write_text(DEFAULT_URDF.read_text().replace("<robot", "<!-- changed -->\n<robot", 1))
    with pytest.raises(IdentificationFileError, match="made for another URDF"):
        Identification.load(path, other)
    data = json.loads(path.read_text())
    data["pitch_scale"]["Joint_1_1"]["scale"] = 1.7
    path.write_text(json.dumps(data))
    with pytest.raises(IdentificationFileError, match="implausible"):
        Identification.load(path, DEFAULT_URDF)
    _ident(urdf_sha256(DEFAULT_URDF)).save(path)
    # Loaded at start: the steps of both coupled motors and the marker's place change.
    cfg = KinematicsConfig(urdf_path=str(DEFAULT_URDF), identification_path=str(path))
    kin = Kinematics(cfg)
    kin.build()
    assert kin.identification is not None and kin.steps is not None and kin.model is not None
    ch = kin.steps.joint_channels["Joint_1_1"][0]
    assert kin.steps.channels[ch].step == pytest.approx(0.000625 * 1.0083)
    assert with_identified_steps(KinematicsConfig(), loaded).motors[1].step_mm == pytest.approx(
        0.625 * 1.0083
    )
    plain = MarkerModel.from_robot_model(RobotModel.load()).centres_m({})["Joint_1_1"]
    moved = MarkerModel.from_robot_model(kin.model).centres_m({})["Joint_1_1"]
    assert np.allclose(
        (moved - plain) * 1000.0, (0.31, -0.12, 0.05), atol=1e-9
    )  # marker frame = link axes
    assert MarkerModel.from_robot_model(kin.model).position_sigma_mm["Joint_1_1"] == pytest.approx(
        np.sqrt((0.03**2 * 2 + 0.08**2) / 3)
    )
    # No residuals in the file (one written before they were kept): none assumed.
    assert MarkerModel.from_robot_model(kin.model).residual_sigma_mm == {}
    # With the fit's residual RMS (3D), each marker's per axis: what a count-to-camera check
    # allows on this robot (vision.measure's drift_sigma).
    fitted = dataclasses.replace(
        _ident(urdf_sha256(DEFAULT_URDF)), fit={"per_marker_rms_mm": {"Joint_1_1": 0.09}}
    )
    assert MarkerModel.from_robot_model(
        RobotModel.load().identified(fitted)
    ).residual_sigma_mm == pytest.approx({"Joint_1_1": 0.09 / np.sqrt(3.0)})
    # A missing file: not identified yet, the URDF as given.
    none = Kinematics(
        KinematicsConfig(
            urdf_path=str(DEFAULT_URDF), identification_path=str(tmp_path / "none.json")
        )
    )
    none.build()
    assert none.identification is None


def test_a_lost_step_is_found_and_fitted_around() -> None:
    robot, steps, stops, _true, pitch = _synthetic(5, 0.05)
    # Channel 3 (the middle joint) loses a step on the way to stop 20: from there the MCU
    # counts one step more than the rack went. Readings: the true joint, 0.1 step of error.
    spec = steps.channels[3]
    lost = [
        Stop({**s.counts, 3: s.counts[3] + (1 if k >= 20 else 0)}, s.points_mm)
        for k, s in enumerate(stops)
    ]
    rng = np.random.default_rng(2)
    readings = []
    for s in stops:
        joints = {
            sp.joint: sp.sign * sp.step * pitch[c] * (s.counts[c] - (0.3, -0.2, 0.4, 0.1)[c])
            for c, sp in steps.channels.items()
        }
        readings.append({j: v + rng.normal(0, 0.02) * spec.step for j, v in joints.items()})
    segmented, losses = find_lost_steps(lost, readings, steps)
    assert [(x["joint"], x["at_stop"]) for x in losses] == [("Joint_3_1", 20)]
    assert abs(losses[0]["jump_steps"]) > 0.8  # type: ignore[arg-type]
    assert segmented[19].segment[3] == 0 and segmented[20].segment[3] == 1
    fit = IdentificationFit(robot, steps, 0.4, free_scale=False)
    r = fit.fit(segmented, max_residual_mm=0.5)
    assert r.residual_rms_mm < 0.3
    assert abs(r.pitch_scale["Joint_3_1"] / pitch[3] - 1.0) < 0.003
    # The lost step is the fitted zero's jump after it.
    names = fit.layout.names(fit.joint_of())
    assert r.x[names.index("Joint_3_1 zero after loss 1")] == pytest.approx(1.0, abs=0.15)


def test_a_step_lost_on_the_first_move_is_found_by_the_fit() -> None:
    # The rotation loses a step on the sweep's first move (to stop 1); its readings hid it
    # (no segment given). Alone at its zero, stop 0 would misfit every marker the platform
    # carries by ~0.8 mm; the fitted model's implied zero jumps there by a step.
    robot, steps, stops, _true, pitch = _synthetic(5, 0.05)
    lost = [
        Stop({**s.counts, 0: s.counts[0] + (1 if k >= 1 else 0)}, s.points_mm)
        for k, s in enumerate(stops)
    ]
    fit = IdentificationFit(robot, steps, 0.4, free_scale=False)
    plain = fit.fit(lost, math.inf)

    def stop_0_miss_mm(x: np.ndarray, stops: list[Stop]) -> float:
        """RMS over stop 0's markers of the fitted model's miss (3D)."""
        fit.use_segments(stops)
        pred = fit.predict_mm(x, stops[0])
        miss = [float(np.linalg.norm(p - stops[0].points_mm[n])) for n, p in pred.items()]
        return float(np.sqrt(np.mean(np.square(miss))))

    assert stop_0_miss_mm(plain.x, lost) > 0.5
    r, names, segmented, found = fit_in_process(str(DEFAULT_URDF), steps, 0.4, False, lost, 0.5)
    assert [(x["channel"], x["at_stop"], x["found_by"]) for x in found] == [(0, 1, "the fit")]
    assert abs(found[0]["jump_steps"]) == pytest.approx(1.0, abs=0.15)  # type: ignore[arg-type]
    assert segmented[0].segment[0] == 0 and all(s.segment[0] == 1 for s in segmented[1:])
    assert stop_0_miss_mm(r.x, segmented) < 0.3  # the noise: 0.05 mm a side, 0.2 in depth
    assert r.residual_rms_mm < plain.residual_rms_mm
    assert abs(r.pitch_scale["Joint_0"] / pitch[0] - 1.0) < 0.003
    assert len(names) == len(r.x)
    # Where nothing was lost, the fit finds nothing.
    for seed in (1, 7):
        _robot, steps, clean, _t, _p = _synthetic(seed, 0.05)
        assert fit_in_process(str(DEFAULT_URDF), steps, 0.4, False, clean, 0.5)[3] == []


def _readings(stops, steps, pitch, noise_steps, seed, drift=0.0):  # type: ignore[no-untyped-def]
    """Joint readings at each stop's counts: the true joint, Gaussian noise of
    ``noise_steps``, and a smooth nominal-model error of up to ``drift`` steps (a sine of
    the count, which the detector's quadratic does not fit exactly)."""
    rng = np.random.default_rng(seed)
    out = []
    for s in stops:
        row = {}
        for c, sp in steps.channels.items():
            n = s.counts[c] - (0.3, -0.2, 0.4, 0.1)[c]
            wobble = drift * np.sin(s.counts[c] / 40.0)
            row[sp.joint] = sp.sign * sp.step * (pitch[c] * n + wobble + rng.normal(0, noise_steps))
        out.append(row)
    return out


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_camera_noise_and_model_error_are_not_taken_for_lost_steps(seed: int) -> None:
    # A camera's joint reading scatters ~0.1 step and the nominal model errs smoothly by a
    # few tenths: neither is a lost step (the old two-reading test found ~10 a sweep).
    _robot, steps, stops, _true, pitch = _synthetic(seed, 0.05)
    readings = _readings(stops, steps, pitch, noise_steps=0.12, seed=seed, drift=0.4)
    _segmented, losses = find_lost_steps(stops, readings, steps)
    assert losses == []


def test_half_a_step_lost_by_one_motor_of_a_pair_is_found_in_noise() -> None:
    # One motor of channel 1's pair slips a step on the way to stop 10 (mid-sweep): from
    # there the joint sits half a step short of what the counts say.
    _robot, steps, stops, _true, pitch = _synthetic(6, 0.05)
    readings = _readings(stops, steps, pitch, noise_steps=0.08, seed=6, drift=0.3)
    spec = steps.channels[1]
    for row in readings[10:]:
        row[spec.joint] -= spec.sign * 0.5 * spec.step
    _segmented, losses = find_lost_steps(stops, readings, steps)
    assert [(x["channel"], x["at_stop"]) for x in losses] == [(1, 10)]
    assert losses[0]["jump_steps"] == pytest.approx(0.5, abs=0.15)
