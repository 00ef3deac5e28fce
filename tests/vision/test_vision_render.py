"""The simulated camera: geometry, anti-aliasing, depth noise, blur, lighting."""

from __future__ import annotations

import math

import numpy as np

from needled.sim.render import camera_pose
from needled.sim.settings import SimCameraConfig
from needled.vision.detect import detect_all, detect_colour
from needled.vision.settings import MeasureConfig, VisionConfig

Q = {"Joint_0": 0.2, "Joint_1_1": 0.01, "Joint_3_1": -0.005}


def test_camera_pose_looks_down_from_config() -> None:
    R, t = camera_pose(SimCameraConfig(tilt_x_deg=0, tilt_y_deg=0, yaw_deg=0))
    assert np.allclose(R @ [0, 0, 1], [0, 0, -1])  # optical axis points down
    assert np.allclose(t, np.asarray(SimCameraConfig().position_mm) / 1000)
    R2, _ = camera_pose(SimCameraConfig(tilt_x_deg=5, tilt_y_deg=0, yaw_deg=0))
    assert math.isclose(math.degrees(math.acos(-(R2 @ [0, 0, 1])[2])), 5.0, abs_tol=1e-9)


def test_frame_format(renderer_factory) -> None:
    frame = renderer_factory().render(0.0, lambda t: Q, seq=7)
    assert frame.colour_bgr.shape == (720, 1280, 3) and frame.colour_bgr.dtype == np.uint8
    assert frame.depth is not None and frame.depth.shape == (720, 1280)
    assert frame.depth.dtype == np.uint16 and frame.seq == 7
    assert frame.intrinsics.fx_px == SimCameraConfig().fx_px


def test_markers_land_where_fk_projects_them(renderer_factory, classes, bands) -> None:
    r = renderer_factory(
        pixel_noise_8bit=0.0,
        depth_subpixel=0.0,
        occlusion_probability=0.0,
        depth_scale_error_frac=0.0,
        # A highlight or a cable beside a disc moves a colour centroid by ~0.1 px (tested
        # on their own in tests/sim/test_as_built.py): this checks the geometry alone.
        specular_gain=0.0,
        cables_across=0,
    )
    frame = r.render(0.0, lambda t: Q)
    cfg = VisionConfig()
    found = detect_all(frame, classes, bands, cfg.detect, cfg.measure)
    truth = r.true_pixel_centres(Q)
    assert set(found) == set(truth)
    for name, det in found.items():
        # Anti-aliased edges make the centre sub-pixel: far better than a pixel.
        assert np.hypot(det.u_px - truth[name][0], det.v_px - truth[name][1]) < 0.1, name
        z_true = r.to_camera(r.markers.centres_m(Q)[name])[0, 2] * 1000
        assert abs(det.depth_mm - z_true) < 0.6, name  # 1 mm depth unit, plane-fitted


def test_depth_noise_follows_intels_formula(renderer_factory) -> None:
    # Fine unit: quantisation out of the way; a 1 % scale error to see it applied.
    cfg = SimCameraConfig(depth_unit_mm=0.01, depth_scale_error_frac=0.01)
    r = renderer_factory(depth_unit_mm=0.01, depth_scale_error_frac=0.01)
    d = r.render(0.0, lambda t: {}).depth.astype(float) * 0.01
    z = r._drape_z_mm
    patch = (slice(20, 120), slice(20, 200))  # drape corner, away from the robot
    valid = d[patch] > 0
    err = (d[patch] / 1.01 - z[patch])[valid]
    expected = (
        float(np.mean(z[patch] ** 2))
        * cfg.depth_subpixel
        / (cfg.depth_fx_px * cfg.depth_baseline_mm)
    )
    assert abs(err.std() / expected - 1) < 0.15
    assert abs(err.mean()) < 0.1 * expected
    # Spatially correlated: neighbours share most of their error.
    e = d[patch] / 1.01 - z[patch]
    both = valid[:, 1:] & valid[:, :-1]
    assert np.corrcoef(e[:, 1:][both], e[:, :-1][both])[0, 1] > 0.6


def test_motion_blur_smears_a_moving_marker(renderer_factory, classes, bands) -> None:
    r = renderer_factory(pixel_noise_8bit=0.0, occlusion_probability=0.0, exposure_ms=20.0)
    cfg = VisionConfig()

    def moving(t: float) -> dict[str, float]:
        return {"Joint_1_1": 0.25 * t}  # 250 mm/s: 13 px in the 20 ms exposure

    still = detect_all(
        r.render(0.0, lambda t: {"Joint_1_1": 0.0}), classes, bands, cfg.detect, MeasureConfig()
    )["Joint_1_1"]
    # The red blob nearest the still disc, not the marker as named: a disc smeared 13 px
    # reads ~13 % larger than its own radius, at the naming's tolerance (which is right to
    # doubt it; this test is the smear's).
    blobs = detect_colour(r.render(0.0, moving), "red", bands, cfg.detect, MeasureConfig())
    blurred = min(blobs, key=lambda d: np.hypot(d.u_px - still.u_px, d.v_px - still.v_px))
    # Blur stretches the disc along the motion; its centroid stays at mid-exposure.
    assert blurred.major_px > still.major_px + 1.0
    assert np.hypot(blurred.u_px - still.u_px, blurred.v_px - still.v_px) < 0.3


def test_lighting_swings_over_time(renderer_factory) -> None:
    r = renderer_factory()
    period = r.cfg.light_period_s
    bright = r.render(period / 4, lambda t: {}).colour_bgr.mean()
    dark = r.render(3 * period / 4, lambda t: {}).colour_bgr.mean()
    assert bright > dark * (1 + r.cfg.light_swing_frac)
