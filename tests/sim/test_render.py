"""The renderer's marker coverage against geometry computed another way: the area a disc
covers in the image is the integral of the central projection's area scale over the
disc, |n . P| / P_z^3 per unit of plane area (normalised image units), so a pinhole
camera's coverage must add up to it, still or moving, whatever the sampling code does."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from needled.sim.render import SimRenderer
from needled.sim.settings import SimCameraConfig
from needled.vision.markers import MarkerModel, MarkerPose

URDF = Path(__file__).resolve().parents[2] / "urdf" / "needle_robot.urdf"


@pytest.fixture(scope="module")
def renderer() -> SimRenderer:
    cfg = SimCameraConfig(distortion=(0.0, 0.0, 0.0, 0.0, 0.0))
    return SimRenderer(cfg, MarkerModel.from_urdf(URDF), seed=5)


def _projected_area_px(r: SimRenderer, pose: MarkerPose, radius_m: float) -> float:
    """Pixel area of the disc's image, by a polar quadrature over the disc (pinhole)."""
    c = r.to_camera(pose.centre_m)[0]
    n = pose.normal @ r.R_rc
    e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    rho = (np.arange(200) + 0.5) / 200 * radius_m
    phi = (np.arange(360) + 0.5) / 360 * 2 * math.pi
    rr, pp = np.meshgrid(rho, phi)
    pts = c + (rr * np.cos(pp))[..., None] * e1 + (rr * np.sin(pp))[..., None] * e2
    scale = abs(float(n @ c)) / pts[..., 2] ** 3  # normalised image area per plane area
    d_area = rr * (radius_m / 200) * (2 * math.pi / 360)
    return float((scale * d_area).sum()) * r.cfg.fx_px * r.cfg.fy_px


def test_each_still_disc_covers_its_projected_area(renderer: SimRenderer) -> None:
    frac = renderer.cfg.holder_radius_frac
    for pose in renderer.markers.poses({}):
        _u0, _v0, cov_m, cov_h, depth = renderer._disc_patch([pose], frac)
        want = _projected_area_px(renderer, pose, pose.radius_m)
        want_ring = _projected_area_px(renderer, pose, pose.radius_m * frac) - want
        # 4 x 4 samples a pixel: the edge's error averages out to well under 1 %.
        assert float(cov_m.sum()) == pytest.approx(want, rel=0.01), pose.name
        assert float(cov_h.sum()) == pytest.approx(want_ring, rel=0.03), pose.name
        assert cov_m.max() <= 1.0 and cov_m.min() >= 0.0
        assert (cov_m + cov_h).max() <= 1.0 + 1e-12
        z_mm = float(renderer.to_camera(pose.centre_m)[0][2]) * 1000.0
        centre = np.unravel_index(np.argmax(cov_m), cov_m.shape)
        assert depth[centre] == pytest.approx(z_mm, abs=1.0), pose.name


def _fine_coverage(
    r: SimRenderer, pose: MarkerPose, u0: int, v0: int, shape: tuple[int, int]
) -> np.ndarray:
    """Each pixel's covered fraction from 16 x 16 rays of its own (pinhole, float64)."""
    m = 16
    off = (np.arange(m) + 0.5) / m - 0.5
    h, w = shape
    u = (u0 + np.arange(w))[None, :, None, None] + off[None, None, None, :]
    v = (v0 + np.arange(h))[:, None, None, None] + off[None, None, :, None]
    x, y = (u - r.cfg.cx_px) / r.cfg.fx_px, (v - r.cfg.cy_px) / r.cfg.fy_px
    c = r.to_camera(pose.centre_m)[0]
    n = pose.normal @ r.R_rc
    t = float(n @ c) / (n[0] * x + n[1] * y + n[2])
    inside = (t * x - c[0]) ** 2 + (t * y - c[1]) ** 2 + (t - c[2]) ** 2 <= pose.radius_m**2
    return inside.mean(axis=(2, 3))


def test_edge_pixels_are_antialiased_by_their_covered_fraction(renderer: SimRenderer) -> None:
    for pose in renderer.markers.poses({}):
        u0, v0, cov_m, _h, _d = renderer._disc_patch([pose], renderer.cfg.holder_radius_frac)
        fine = _fine_coverage(renderer, pose, u0, v0, cov_m.shape)
        edge = (fine > 0.0) & (fine < 1.0)
        assert edge.sum() > 20, pose.name
        # 16 samples a pixel against 256: a pixel is off by a few sixteenths at most.
        assert np.abs(cov_m - fine).max() < 0.2, pose.name
        assert np.abs(cov_m - fine)[edge].mean() < 0.05, pose.name


def test_a_moving_disc_keeps_its_area_and_blurs_along_its_motion(renderer: SimRenderer) -> None:
    frac = renderer.cfg.holder_radius_frac
    pose = renderer.markers.poses({})[0]
    step_m = np.array([0.0004, 0.0, 0.0])  # ~1 px a sub-frame at 0.4 m
    subs = [
        MarkerPose(
            pose.name,
            pose.centre_m + k * step_m,
            pose.normal,
            pose.radius_m,
            pose.rgba,
            pose.x_axis,
        )
        for k in range(5)
    ]
    _u0, _v0, still, _h, _d = renderer._disc_patch([subs[2]], frac)
    _u0, _v0, blurred, _h, _d = renderer._disc_patch(subs, frac)
    assert float(blurred.sum()) == pytest.approx(float(still.sum()), rel=0.01)
    # Blur spreads the disc: more partly covered pixels, fewer fully covered ones.
    partial = lambda cov: int(((cov > 0.02) & (cov < 0.98)).sum())  # noqa: E731
    assert partial(blurred) > 1.5 * partial(still)


def test_a_robot_at_rest_reuses_its_scene_and_a_moved_one_is_drawn_anew() -> None:
    cfg = SimCameraConfig()
    model = MarkerModel.from_urdf(URDF)
    cached, fresh = SimRenderer(cfg, model.copy(), seed=9), SimRenderer(cfg, model.copy(), seed=9)
    still = {"Joint_1_1": 0.0}
    moved = {"Joint_1_1": 0.01}  # 10 mm along the joint
    for k, joints in enumerate([still, still, still, moved, moved, still]):
        a = cached.render(0.1 * k, lambda t, j=joints: j, k)
        fresh._scene = None  # draws every scene
        b = fresh.render(0.1 * k, lambda t, j=joints: j, k)
        assert np.array_equal(a.colour_bgr, b.colour_bgr), k
        assert np.array_equal(a.depth, b.depth), k
    # ...and the cache did hold the scene between the still frames.
    assert cached._scene is not None
    near = cached.render(1.0, lambda t: moved, 7).colour_bgr.astype(int)
    back = cached.render(1.0, lambda t: still, 8).colour_bgr.astype(int)
    assert (np.abs(near - back).max(axis=2) > 60).sum() > 100  # a marker moved by ~20 px
