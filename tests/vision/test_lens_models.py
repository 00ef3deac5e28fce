"""Lens distortion models: each one's undistortion inverts its distortion, and each one a
RealSense reports is undone as librealsense itself projects it (the SDK as the oracle)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from needled.vision.camera import CameraError
from needled.vision.frame import (
    DISTORTION_MODELS,
    Frame,
    Intrinsics,
    distort_normalised,
    undistort_normalised,
)
from needled.vision.shm import FrameRingWriter

# A D435-like colour lens, strong enough that a wrong model shows: at the image corner the
# tangential terms alone move a point ~0.5 px.
BROWN = (-0.055, 0.065, 0.0018, -0.0016, -0.02)
FISHEYE = (-0.012, 0.004, -0.0015, 0.0002, 0.0)


def _coefficients(model: str) -> tuple[float, float, float, float, float]:
    return FISHEYE if model == "kannala_brandt4" else BROWN


@pytest.mark.parametrize("model", DISTORTION_MODELS)
def test_undistortion_inverts_distortion_in_every_model(model: str) -> None:
    k = _coefficients(model)
    rng = np.random.default_rng(11)
    x, y = rng.uniform(-0.8, 0.8, 400), rng.uniform(-0.5, 0.5, 400)
    xd, yd = distort_normalised(x, y, k, model)
    assert np.abs(np.hypot(xd - x, yd - y)).max() > 1e-3  # the lens does something
    ux, uy = undistort_normalised(xd, yd, k, model=model)
    assert np.abs(ux - x).max() < 1e-9 and np.abs(uy - y).max() < 1e-9
    # The one-point form the vision thread uses gives the same pixel as the array form.
    intr = Intrinsics(1280, 720, 640.0, 630.0, 641.0, 359.0, k, model)
    for i in range(0, 400, 37):
        got = intr.undistort_px(xd[i] * 640.0 + 641.0, yd[i] * 630.0 + 359.0)
        assert got == pytest.approx((x[i] * 640.0 + 641.0, y[i] * 630.0 + 359.0), abs=1e-6)


def test_an_unknown_model_is_refused_and_the_model_survives_a_file() -> None:
    with pytest.raises(ValueError, match="distortion model 'ftheta'"):
        Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0, BROWN, "ftheta")
    intr = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0, BROWN, "inverse_brown_conrady")
    assert Intrinsics.from_dict(intr.to_dict()) == intr
    # Files written before models were named are OpenCV's.
    old = {k: v for k, v in intr.to_dict().items() if k != "distortion_model"}
    assert Intrinsics.from_dict(old).distortion_model == "brown_conrady"


def test_the_frame_ring_refuses_a_lens_it_cannot_carry(tmp_path) -> None:
    intr = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0, BROWN, "kannala_brandt4")
    with pytest.raises(ValueError, match="Brown-Conrady lenses only"):
        FrameRingWriter(tmp_path / "ring", intr, 1.0)
    assert not (tmp_path / "ring").exists()


# ------------------------------------------------------------ against librealsense itself
def _sdk_intrinsics(rs, model, coeffs):  # type: ignore[no-untyped-def]
    ci = rs.intrinsics()
    ci.width, ci.height, ci.fx, ci.fy, ci.ppx, ci.ppy = 1280, 720, 640.0, 630.0, 641.0, 359.0
    ci.model, ci.coeffs = model, list(coeffs)
    return ci


@pytest.mark.parametrize(
    "sdk_model",
    ["brown_conrady", "inverse_brown_conrady", "modified_brown_conrady", "kannala_brandt4"],
)
def test_each_model_a_realsense_reports_is_undone_as_the_sdk_projects(sdk_model: str) -> None:
    rs = pytest.importorskip("pyrealsense2")
    from needled.vision.camera import realsense_intrinsics

    k = FISHEYE if sdk_model == "kannala_brandt4" else BROWN
    ci = _sdk_intrinsics(rs, getattr(rs.distortion, sdk_model), k)
    intr = realsense_intrinsics(ci)
    rng = np.random.default_rng(12)
    worst_px = ignored_px = 0.0
    for _ in range(200):
        x, y = float(rng.uniform(-0.8, 0.8)), float(rng.uniform(-0.5, 0.5))
        u, v = rs.rs2_project_point_to_pixel(ci, [x, y, 1.0])  # where the SDK sees the ray
        got = intr.undistort_px(u, v)
        ideal = (x * ci.fx + ci.ppx, y * ci.fy + ci.ppy)
        worst_px = max(worst_px, abs(got[0] - ideal[0]), abs(got[1] - ideal[1]))
        ignored_px = max(ignored_px, abs(u - ideal[0]), abs(v - ideal[1]))
    assert worst_px < 2e-3  # px: the SDK computes in float32
    # What reading the lens as none (needled before: every model but Brown) would miss.
    assert ignored_px > 1.0


def test_a_lens_model_needled_cannot_undo_is_a_camera_error() -> None:
    rs = pytest.importorskip("pyrealsense2")
    from needled.vision.camera import realsense_intrinsics

    with pytest.raises(CameraError, match="cannot undo"):
        realsense_intrinsics(_sdk_intrinsics(rs, rs.distortion.ftheta, (0.9, 0, 0, 0, 0)))
    # No distortion at all is no distortion, whatever the model field says.
    none = realsense_intrinsics(_sdk_intrinsics(rs, rs.distortion.none, (0.0,) * 5))
    assert not none.distorted


def test_a_recording_keeps_the_cameras_lens_model(tmp_path) -> None:
    pytest.importorskip("pyrealsense2")
    from needled.vision.rsfile import RealSenseFileSource, RealSenseRecorder

    intr = Intrinsics(64, 48, 50.0, 51.0, 32.0, 24.0, BROWN, "inverse_brown_conrady")
    frame = Frame(1, 0.0, np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.uint16), intr)
    path = tmp_path / "rec.db3"
    with RealSenseRecorder(path, "sim") as rec:
        for k in range(3):
            rec.write(dataclasses.replace(frame, seq=k + 1, capture_s=k / 30.0))
    src = RealSenseFileSource(path, loop=False)
    src.open()
    try:
        got = src.intrinsics
    finally:
        src.close()
    assert got is not None and got.distortion_model == "inverse_brown_conrady"
    assert np.allclose(got.distortion, BROWN, atol=1e-7)  # stored as float32
