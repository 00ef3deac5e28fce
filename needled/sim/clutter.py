"""What lies on the table besides the robot, for the simulated camera: objects on the drape
away from the robot (some in marker colours), gloves beside it, and cables and tubes lying
across it. All static: drawn once per renderer from its seed."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from needled.sim.scene import face_points_robot

if TYPE_CHECKING:
    from needled.sim.render import SimRenderer

# Nitrile-glove blue (BGR, 0-255): inside the blue marker band, as real gloves are.
GLOVE_BGR = (190.0, 110.0, 45.0)
# Cables and tubes: white, grey and a clear tube that shows the drape through it.
CABLE_BGR = ((235.0, 235.0, 232.0), (120.0, 120.0, 125.0), (160.0, 170.0, 150.0))


@dataclass(frozen=True)
class Cable:
    """A cable lying across the robot: centre line (robot frame, m) and width (m)."""

    points_m: NDArray[np.float64]
    width_m: float
    bgr: tuple[float, float, float]


def robot_mask(r: SimRenderer, dilate_px: int) -> NDArray[Any]:
    """Image mask of the robot (all body faces at zero and at the side ranges)."""
    h, w = r.cfg.height_px, r.cfg.width_px
    mask = np.zeros((h, w), np.uint8)
    for joints in ({}, {"Joint_0": 1.0}, {"Joint_0": -1.0}):
        try:
            pts = face_points_robot(r.markers, r.faces, joints)
        except KeyError:
            pts = face_points_robot(r.markers, r.faces, {})
        for p in pts:
            uv = r.project(p)[0]
            cv2.fillConvexPoly(mask, np.round(uv).astype(np.int32), 255)
    if dilate_px <= 1:
        return mask
    return cv2.dilate(mask, np.ones((dilate_px, dilate_px), np.uint8))


def draw_drape_clutter(r: SimRenderer, drape: NDArray[Any], rng: np.random.Generator) -> None:
    """Objects on the drape away from the robot: circles too small or large for a marker,
    marker-sized squares, strips and triangles; a share in marker colours."""
    cfg = r.cfg
    keep_out = robot_mask(r, 61)
    h, w = cfg.height_px, cfg.width_px
    specs = r.markers.specs
    f_px = cfg.fx_px / (cfg.position_mm[2] / 1000.0)  # px per m on the drape, roughly
    r_min = min(s.radius_m for s in specs) * f_px
    r_max = max(s.radius_m for s in specs) * f_px
    placed = 0
    for _ in range(cfg.clutter_count * 20):
        if placed >= cfg.clutter_count:
            break
        x, y = int(rng.uniform(0, w)), int(rng.uniform(0, h))
        if keep_out[y, x]:
            continue
        if rng.random() < cfg.clutter_marker_colour_frac:
            rgba = specs[int(rng.integers(len(specs)))].rgba
            bgr = tuple(float(c * 255 * cfg.marker_albedo) for c in rgba[2::-1])
        else:
            g = rng.uniform(40, 230)
            bgr = (g * rng.uniform(0.8, 1.2), g, g * rng.uniform(0.8, 1.2))
        ill = float(r.illumination[y, x])
        colour = tuple(min(255.0, c * ill) for c in bgr)
        kind = rng.integers(4)
        if kind == 0:  # circle too small or too large to be a marker
            rad = (
                rng.uniform(0.25, 0.55) * r_min
                if rng.random() < 0.5
                else rng.uniform(1.5, 3.0) * r_max
            )
            cv2.circle(drape, (x, y), max(1, int(rad)), colour, -1, cv2.LINE_AA)
        else:  # marker-sized square, thin strip or triangle: not circular
            s = rng.uniform(0.9, 1.1) * (r_min + r_max)
            a = rng.uniform(0, np.pi)
            if kind == 1:
                local = np.array([[-s, -s], [s, -s], [s, s], [-s, s]]) * 0.9
            elif kind == 2:
                local = np.array(
                    [[-3 * s, -0.3 * s], [3 * s, -0.3 * s], [3 * s, 0.3 * s], [-3 * s, 0.3 * s]]
                )
            else:
                local = np.array([[0, -1.3 * s], [1.2 * s, 0.9 * s], [-1.2 * s, 0.9 * s]])
            rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            pts = (local @ rot.T + [x, y]) * 16
            cv2.fillConvexPoly(drape, pts.astype(np.int32), colour, cv2.LINE_AA, shift=4)
        placed += 1


def draw_gloves(r: SimRenderer, drape: NDArray[Any], rng: np.random.Generator) -> None:
    """Gloves dropped on the drape right beside the robot (never under it): a palm and
    five fingers in nitrile blue, which a colour threshold takes for marker material."""
    cfg = r.cfg
    near = robot_mask(r, 15)
    around = robot_mask(r, 181)
    ys, xs = np.nonzero((around > 0) & (near == 0))
    if xs.size == 0:
        return
    f_px = cfg.fx_px / (cfg.position_mm[2] / 1000.0) / 1000.0  # px per mm on the drape
    for _ in range(cfg.gloves_beside):
        for _try in range(50):
            i = int(rng.integers(xs.size))
            cx, cy = float(xs[i]), float(ys[i])
            a = float(rng.uniform(0, 2 * np.pi))
            palm_mm, finger_mm = 45.0, 70.0
            layer = np.zeros_like(near)
            c, s = math.cos(a), math.sin(a)
            axes = (int(palm_mm * f_px), int(0.8 * palm_mm * f_px))
            cv2.ellipse(layer, (int(cx), int(cy)), axes, math.degrees(a), 0, 360, 255, -1)
            for k in range(5):
                spread = (k - 2) * 0.28
                fa = a + spread
                base = np.array([cx, cy]) + palm_mm * f_px * 0.8 * np.array([c, s])
                tip = base + finger_mm * f_px * (0.7 + 0.1 * (k % 3)) * np.array(
                    [math.cos(fa), math.sin(fa)]
                )
                cv2.line(
                    layer,
                    tuple(base.astype(int)),
                    tuple(tip.astype(int)),
                    255,
                    max(2, int(16.0 * f_px)),
                    cv2.LINE_AA,
                )
            if not (layer & near).any():
                break
        else:
            continue
        ill = r.illumination[..., None]
        glove = np.array(GLOVE_BGR, dtype=np.float32) * ill
        cover = (layer.astype(np.float32) / 255.0)[..., None]
        drape[...] = np.clip(drape * (1 - cover) + glove * cover, 0, 255).astype(np.uint8)


def draw_cables(r: SimRenderer, rng: np.random.Generator) -> list[Cable]:
    """Cables and tubes lying across the robot, at a height between the base plates and
    the carriages (so the raised parts and markers lie on top of them)."""
    cables = []
    for _ in range(r.cfg.cables_across):
        centre = np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06)])
        a = rng.uniform(0, np.pi)
        along = np.array([math.cos(a), math.sin(a)])
        across = np.array([-along[1], along[0]])
        bow = rng.uniform(-0.04, 0.04)
        t = np.linspace(-0.25, 0.25, 24)
        xy = centre + np.outer(t, along) + np.outer(bow * (1 - (t / 0.25) ** 2), across)
        z = rng.uniform(0.012, 0.035)
        pts = np.column_stack([xy, np.full(t.size, z)])
        bgr = CABLE_BGR[int(rng.integers(len(CABLE_BGR)))]
        cables.append(Cable(pts, float(rng.uniform(0.004, 0.008)), bgr))
    return cables


def paint_cable(r: SimRenderer, colour: NDArray[Any], depth_mm: NDArray[Any], cable: Cable) -> None:
    uv, z = r.project(cable.points_m)
    if (z <= 0).any():
        return
    width_px = max(1, round(r.cfg.fx_px * cable.width_m / float(z.mean())))
    pts = np.round(uv * 16).astype(np.int32).reshape(-1, 1, 2)
    mid = uv.mean(axis=0).astype(int)
    cu = int(np.clip(mid[0], 0, r.cfg.width_px - 1))
    cv = int(np.clip(mid[1], 0, r.cfg.height_px - 1))
    ill = float(r.illumination[cv, cu])
    bgr = tuple(min(255.0, c * ill) for c in cable.bgr)
    cv2.polylines(colour, [pts], False, bgr, width_px, cv2.LINE_AA, shift=4)
    cv2.polylines(depth_mm, [pts], False, float(z.mean() * 1000.0), width_px, cv2.LINE_8, 4)
