"""The simulated D435i: colour + aligned depth of the robot's markers at TRUE joint values.

Geometry comes from the URDF through Pinocchio FK (``MarkerModel``); the camera pose and
every error parameter from ``SimCameraConfig``. Markers are rendered exactly: each
sub-sample ray (4 x 4 per pixel) is intersected with the disc's plane, so the projection is
the true perspective ellipse and edges are anti-aliased by coverage. Motion blur averages
sub-frames across the exposure. Depth is the plane depth plus Intel's RMS error
(z^2 * subpixel / (f * baseline)) with spatially correlated noise, quantised to the depth
unit, with invalid pixels. Static work (drape, clutter, noise banks) is done once here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, cast

import cv2
import numpy as np
from numpy.typing import NDArray

from needled.sim.asbuilt import INSERTION_TOP
from needled.sim.board import HeldBoard
from needled.sim.clutter import Cable, draw_cables, draw_drape_clutter, draw_gloves, paint_cable
from needled.sim.lens import Lens, RayField
from needled.sim.needle import NEEDLE_IN_GUIDES
from needled.sim.optics import (
    AA_FATTEN_PX,
    EDGE_POINT_M,
    SensorNoise,
    along_edges,
    camera_pose,
    inset_px,
    smooth_field,
)
from needled.sim.scene import BodyFace, body_faces, face_points_robot
from needled.sim.settings import SimCameraConfig
from needled.vision.frame import Frame, Intrinsics
from needled.vision.markers import MarkerModel, MarkerPose

SUPERSAMPLE = 4
JointsAt = Callable[[float], Mapping[str, float]]


@dataclass
class _Occlusion:
    marker: str
    angle_rad: float
    frac: float
    until_s: float


_RING_ANGLES = np.linspace(0, 2 * np.pi, 24, endpoint=False)
_RING_COS, _RING_SIN = np.cos(_RING_ANGLES)[:, None], np.sin(_RING_ANGLES)[:, None]


def _disc_ring(normal: NDArray[np.float64]) -> NDArray[np.float64]:
    """24 points of the unit circle about the origin in the plane of ``normal`` (24 x 3)."""
    # Written out: np.cross costs ~60 us a call, and a moving frame makes ~70 of these.
    nx, ny, nz = (float(c) for c in normal)
    # normal x (1, 0, 0), or normal x (0, 1, 0) for a normal near the x axis
    e1 = np.array([0.0, nz, -ny]) if abs(nx) < 0.9 else np.array([-nz, 0.0, nx])
    e1 /= math.sqrt(float(e1 @ e1))
    e2 = np.array([ny * e1[2] - nz * e1[1], nz * e1[0] - nx * e1[2], nx * e1[1] - ny * e1[0]])
    return _RING_COS * e1 + _RING_SIN * e2


class SimRenderer:
    """Renders frames of the simulated camera. Not thread-safe: one renderer per thread."""

    def __init__(
        self,
        cfg: SimCameraConfig,
        markers: MarkerModel,
        seed: int,
        faces: list[BodyFace] | None = None,
        aruco_ids: Mapping[str, int] | None = None,
        aruco_dictionary: str = "DICT_4X4_50",
        lens: Lens | None = None,
        depth_bias: tuple[float, float] | None = None,
    ) -> None:
        """``aruco_ids`` (marker name -> id) prints ArUco squares of side 2 x URDF radius
        with a white quiet zone instead of coloured discs (``marker_type = "aruco"``).

        ``lens`` is the camera's TRUE optics (as built); frames report ``cfg``'s
        intrinsics and distortion, as a camera reports its factory calibration. Without
        one the lens is exactly what the camera reports. ``depth_bias`` = (mm at 450 mm,
        correlation px) of the depth unit's fixed spatial bias."""
        self.cfg = cfg
        self._aruco: dict[str, NDArray[Any]] = {}
        if aruco_ids:
            d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, aruco_dictionary))
            cells = d.markerSize + 2
            for name, i in aruco_ids.items():
                self._aruco[name] = cv2.aruco.generateImageMarker(d, i, cells) > 127
        self.markers = markers
        self.faces = body_faces(markers, markers.urdf_text) if faces is None else faces
        # The needle and what it carries (its hub marker) are drawn only while a needle is
        # in the guides: the parts the hand's insertion joint moves.
        on_needle = _moved_by(markers, INSERTION_TOP)
        self._needle_markers = {
            i
            for i, s in enumerate(markers.specs)
            if markers.model.frames[s.frame_id].parentJoint in on_needle
        }
        self._needle_faces = {
            i
            for i, f in enumerate(self.faces)
            if markers.model.frames[f.frame_id].parentJoint in on_needle
        }
        # Faces no joint moves (the base's): their depth is drawn once (_face_depth).
        self._base_faces = {
            i for i, f in enumerate(self.faces) if markers.model.frames[f.frame_id].parentJoint == 0
        }
        self._static_faces: dict[int, tuple[int, int, NDArray[Any], NDArray[Any]]] = {}
        self.intrinsics = Intrinsics(
            cfg.width_px,
            cfg.height_px,
            cfg.fx_px,
            cfg.fy_px,
            cfg.cx_px,
            cfg.cy_px,
            cfg.distortion,
        )
        self.lens = lens if lens is not None else Lens.of(self.intrinsics)
        # A calibration board someone holds in view (set from another thread: one read).
        self.board: HeldBoard | None = None
        self._depth_bias = depth_bias
        self.R_rc, self.t_rc = camera_pose(cfg)
        self._rng = np.random.default_rng(seed)
        self._occ: _Occlusion | None = None
        self._cache: dict[str, tuple[bytes, tuple[int, int, NDArray, NDArray, NDArray]]] = {}
        # The last scene drawn (robot, cables, markers; before light and noise) and its key.
        self._scene: tuple[object, NDArray[Any], NDArray[Any]] | None = None
        self._build_static()

    # ----- static scene ---------------------------------------------------------------
    def _build_static(self) -> None:
        cfg, rng = self.cfg, self._rng
        h, w = cfg.height_px, cfg.width_px
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        self._rays = RayField(self.lens, w, h)
        xr, yr = self._rays.centres  # undistorted once (0.35 s at 720p)
        # Ray (x, y, 1) in camera frame -> robot z component; drape is the plane z = 0.
        dz = self.R_rc[2, 0] * xr + self.R_rc[2, 1] * yr + self.R_rc[2, 2]
        self._drape_z_mm = (-self.t_rc[2] / dz * 1000.0).astype(np.float32)
        ang = rng.uniform(0, 2 * np.pi)
        ramp = (np.cos(ang) * (2 * u / w - 1) + np.sin(ang) * (2 * v / h - 1)) / math.sqrt(2)
        self.illumination = self._illum = (1.0 + cfg.light_gradient_frac * ramp).astype(np.float32)
        texture = 6.0 * smooth_field(rng, (h, w), 1.5) + 8.0 * smooth_field(rng, (h, w), 25.0)
        tint = np.array([1.08, 1.04, 0.92], dtype=np.float32)  # faint blue-green drape
        drape = (cfg.drape_8bit + texture)[..., None] * tint * self._illum[..., None]
        self._drape = np.clip(drape, 0, 255).astype(np.uint8)
        draw_drape_clutter(self, self._drape, rng)
        self._noise = SensorNoise(cfg, rng, h, w)
        # Drawn after the older scene parts, so a seed's drape and noise stay as they were.
        draw_gloves(self, self._drape, rng)
        self._cables = draw_cables(self, rng)
        self._bias_per_mm2: NDArray[Any] | None = None
        if self._depth_bias is not None and self._depth_bias[0] > 0:
            # Bias grows with z^2 like the unit's error: b(z) = field * b_450 * (z / 450)^2.
            mm_at_450, corr_px = self._depth_bias
            field = smooth_field(rng, (h, w), corr_px)
            self._bias_per_mm2 = (field * (mm_at_450 / 450.0**2)).astype(np.float32)

    @property
    def depth_bias_per_mm2(self) -> NDArray[Any] | None:
        """The depth unit's true fixed bias field (H x W; bias mm = value * z^2), or None."""
        return self._bias_per_mm2

    @property
    def rays(self) -> RayField:
        """The lens's sub-sample ray field (for things drawn into this renderer's frames)."""
        return self._rays

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the images rendered, px."""
        return (self.cfg.height_px, self.cfg.width_px)

    # ----- geometry ---------------------------------------------------------------------
    def to_camera(self, p_robot_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """Robot-frame points (N x 3, m) -> camera frame (N x 3, m)."""
        return (np.atleast_2d(p_robot_m) - self.t_rc) @ self.R_rc

    def project(self, p_robot_m: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
        """Robot-frame points -> (pixels N x 2, camera depth N in m)."""
        pc = self.to_camera(p_robot_m)
        return self.lens.project(pc), pc[:, 2]

    def true_pixel_centres(self, joints: Mapping[str, float]) -> dict[str, NDArray]:
        """Projected centres (px) of the markers drawn at ``joints`` (for tests and
        diagnostics): the needle's only with a needle in the guides."""
        robot, needle_in = _split_needle(joints)
        return {
            p.name: self.project(p.centre_m)[0][0]
            for i, p in enumerate(self.markers.poses(robot))
            if needle_in or i not in self._needle_markers
        }

    def true_camera_centres_m(self, joints: Mapping[str, float]) -> dict[str, NDArray]:
        """Camera-frame centres (m) of the markers drawn at ``joints`` (for benches): the
        needle's only with a needle in the guides."""
        robot, needle_in = _split_needle(joints)
        return {
            p.name: self.to_camera(p.centre_m)[0]
            for i, p in enumerate(self.markers.poses(robot))
            if needle_in or i not in self._needle_markers
        }

    # ----- per-frame rendering -------------------------------------------------------------
    def _disc_patch(
        self, samples: list[MarkerPose], holder_frac: float
    ) -> tuple[int, int, NDArray, NDArray, NDArray]:
        """Coverage of marker and holder (averaged over blur sub-frames) and plane depth."""
        cfg = self.cfg
        r_h = samples[0].radius_m * holder_frac
        # An ArUco quiet zone's corners reach 1.4 * sqrt(2) radii from the centre.
        r_box = samples[0].radius_m * 2.0 if samples[0].name in self._aruco else r_h
        rings = [s.centre_m + r_box * _disc_ring(s.normal) for s in samples]
        uv = self.project(np.concatenate(rings))[0]
        u0 = max(int(np.floor(uv[:, 0].min())) - 2, 0)
        v0 = max(int(np.floor(uv[:, 1].min())) - 2, 0)
        u1 = min(int(np.ceil(uv[:, 0].max())) + 3, cfg.width_px)
        v1 = min(int(np.ceil(uv[:, 1].max())) + 3, cfg.height_px)
        if u1 <= u0 or v1 <= v0:
            z = np.zeros((0, 0))
            return u0, v0, z, z, z
        n = SUPERSAMPLE
        # float32, grouped by pixel, and in-place: this loop is most of a moving frame's
        # cost (5 blur sub-frames x 16 rays per pixel per marker); float32 puts an edge
        # within 1e-10 m.
        xs, ys = self._rays.pixel_subsamples(u0, u1, v0, v1, n)
        # Sub-samples inside marker / inside marker or holder, counted over the sub-frames
        # (uint8: at most 32 sub-frames) and averaged per pixel once at the end.
        n_m = np.zeros(xs.shape, np.uint8)
        n_mh = np.zeros(xs.shape, np.uint8)
        depth = np.zeros(xs.shape[:2])
        bits = self._aruco.get(samples[0].name)
        for k, s in enumerate(samples):
            c = self.to_camera(s.centre_m)[0]
            nrm = s.normal @ self.R_rc
            # Ray X = t * (x, y, 1) meets the plane nrm . (X - c) = 0.
            t = xs * np.float32(nrm[0])
            t += ys * np.float32(nrm[1])
            t += np.float32(nrm[2])
            np.divide(np.float32(nrm @ c), t, out=t)
            if k == len(samples) // 2:
                depth = t.mean(axis=2, dtype=np.float64) * 1000.0
            if bits is not None and s.x_axis is not None:
                inside, holder = self._aruco_cells(bits, s, c, nrm, t * xs, t * ys, t)
                n_m += inside
                n_mh += inside | holder
                continue
            rho2 = t * xs
            rho2 -= np.float32(c[0])
            rho2 *= rho2
            dy = t * ys
            dy -= np.float32(c[1])
            dy *= dy
            rho2 += dy
            t -= np.float32(c[2])
            t *= t
            rho2 += t
            n_m += rho2 <= np.float32(s.radius_m**2)
            # The holder ring's radius is >= the marker's (holder_radius_frac >= 1).
            n_mh += rho2 <= np.float32(r_h**2)
        per_pixel = float(n * n * len(samples))
        cov_m = n_m.sum(axis=2, dtype=np.int32) / per_pixel
        cov_h = n_mh.sum(axis=2, dtype=np.int32) / per_pixel - cov_m
        return u0, v0, cov_m, cov_h, depth

    def _aruco_cells(
        self,
        bits: NDArray[Any],
        s: MarkerPose,
        c: NDArray,
        nrm: NDArray,
        px: NDArray,
        py: NDArray,
        pz: NDArray,
    ) -> tuple[NDArray, NDArray]:
        """(black, white) sub-samples of an ArUco square of half side = radius, with a
        white quiet zone of 0.4 x radius around it."""
        ex = np.asarray(s.x_axis) @ self.R_rc
        ey = np.cross(nrm, ex)
        a = (px - c[0]) * ex[0] + (py - c[1]) * ex[1] + (pz - c[2]) * ex[2]
        b = (px - c[0]) * ey[0] + (py - c[1]) * ey[1] + (pz - c[2]) * ey[2]
        r = s.radius_m
        inside = (np.abs(a) < r) & (np.abs(b) < r)
        n = bits.shape[0]
        # Columns along +x, rows along -y: seen from the face's side, the print is not
        # mirrored (ArUco does not decode mirror images).
        col = np.clip(((a + r) / (2 * r) * n).astype(int), 0, n - 1)
        row = np.clip(((r - b) / (2 * r) * n).astype(int), 0, n - 1)
        white_cell = bits[row, col]
        quiet = (np.abs(a) < 1.4 * r) & (np.abs(b) < 1.4 * r)
        return inside & ~white_cell, (quiet & ~inside) | (inside & white_cell)

    def occlude(self, marker: str, angle_rad: float, frac: float, until_s: float) -> None:
        """Fault injection: cover ``frac`` of ``marker``'s diameter from the side facing
        ``angle_rad`` (image frame) until ``until_s``."""
        if marker not in self.markers.names:
            raise KeyError(marker)
        self._occ = _Occlusion(marker, angle_rad, frac, until_s)

    def _occluder(self, t_s: float) -> _Occlusion | None:
        cfg = self.cfg
        if self._occ is not None and t_s > self._occ.until_s:
            self._occ = None
        if self._occ is None and self._rng.random() < cfg.occlusion_probability:
            names = self.markers.names
            self._occ = _Occlusion(
                names[int(self._rng.integers(len(names)))],
                float(self._rng.uniform(0, 2 * np.pi)),
                float(self._rng.uniform(0.1, 1.0) * cfg.occlusion_max_frac),
                t_s + cfg.occlusion_duration_ms / 1000.0,
            )
        return self._occ

    def render(self, t_s: float, joints_at: JointsAt, seq: int = 0) -> Frame:
        """The frame exposed around ``t_s`` (s) with joints ``joints_at(t)`` (m, rad)."""
        cfg = self.cfg
        exp_s = cfg.exposure_ms / 1000.0
        n_sub = cfg.blur_samples if exp_s > 0 else 1
        times = [t_s + exp_s * (k / max(n_sub - 1, 1) - 0.5) for k in range(n_sub)]
        if n_sub == 1:
            times = [t_s]
        sub_joints = [_split_needle(joints_at(t))[0] for t in times]
        mid, needle_in = _split_needle(joints_at(t_s))
        occ = self._occluder(t_s)
        # A robot at rest draws the same scene every frame: reuse it (the sensor's light
        # swing and noise below still change every frame). A held board is drawn afresh.
        key = None
        if self.board is None:
            occ_key = None if occ is None else (occ.marker, occ.angle_rad, occ.frac)
            key = (tuple(tuple(sorted(j.items())) for j in [*sub_joints, mid]), occ_key, needle_in)
        if key is not None and self._scene is not None and self._scene[0] == key:
            colour, depth_mm = self._scene[1].copy(), self._scene[2]
        else:
            colour, depth_mm = self._draw_scene(sub_joints, mid, occ, needle_in)
            board = self.board
            if board is not None:
                board.render_into(colour, depth_mm, self.lens, self._rays, self._illum)
            # The depth layer is only read from here on; the colour one is changed below.
            self._scene = None if key is None else (key, colour.copy(), depth_mm)
        gain = 1.0 + cfg.light_swing_frac * math.sin(2 * math.pi * t_s / cfg.light_period_s)
        lut = np.clip(np.arange(256) * gain, 0, 255).astype(np.uint8)
        cv2.LUT(colour, lut, dst=colour)
        self._noise.add_pixel_noise(colour)
        return Frame(
            seq,
            t_s,
            colour,
            self._noise.depth(depth_mm, self._bias_per_mm2),
            self.intrinsics,
            cfg.depth_unit_mm,
        )

    def _draw_scene(
        self,
        sub_joints: Sequence[Mapping[str, float]],
        mid: Mapping[str, float],
        occ: _Occlusion | None,
        needle_in: bool,
    ) -> tuple[NDArray[Any], NDArray[Any]]:
        """(colour BGR, depth mm) of drape, robot faces, cables and markers, before the
        sensor's light and noise."""
        cfg = self.cfg
        sub_poses = [self.markers.poses(j) for j in sub_joints]
        colour = self._drape.copy()
        depth_mm = self._drape_z_mm.copy()
        items: list[tuple[float, int, object]] = []
        # Painter's order by height above the skin plane: every face is an upward-facing
        # top face seen from above, so lower faces are hidden by higher ones (sorting by
        # camera depth would let a long tilted rail cover the marker sitting on it).
        for i, pts in enumerate(face_points_robot(self.markers, self.faces, mid)):
            if not needle_in and i in self._needle_faces:
                continue
            pc = self.to_camera(pts)
            # The outline through points along each edge: the lens bends a straight edge's
            # image (a 0.26 m plate edge by a pixel or more mid-way), a chord between the
            # projected corners would not.
            uv = self.lens.project(self.to_camera(along_edges(pts, EDGE_POINT_M)))
            items.append((float(pts[:, 2].mean()), 0, (uv, pc, i)))
        for cable in self._cables:
            items.append((float(cable.points_m[0, 2]), 2, cable))
        for m in range(len(self.markers.specs)):
            if not needle_in and m in self._needle_markers:
                continue
            samples = [poses[m] for poses in sub_poses]
            items.append((float(samples[len(samples) // 2].centre_m[2]) + 1e-4, 1, samples))
        for _z, kind, item in sorted(items, key=lambda it: it[0]):
            if kind == 0:
                uv, pts_cam, face_index = cast(tuple[NDArray[Any], NDArray[Any], int], item)
                rgb = self.faces[face_index].rgb
                cu, cv = np.clip(
                    uv.mean(axis=0).astype(int), 0, [cfg.width_px - 1, cfg.height_px - 1]
                )
                ill = float(self._illum[cv, cu]) * 0.9 * 255.0
                bgr = (rgb[2] * ill, rgb[1] * ill, rgb[0] * ill)
                pts16 = np.round(uv * 16).astype(np.int32)
                aa16 = np.round(inset_px(uv, AA_FATTEN_PX) * 16).astype(np.int32)
                cv2.fillPoly(colour, [aa16], bgr, cv2.LINE_AA, shift=4)
                self._face_depth(depth_mm, face_index, pts16, pts_cam)
            elif kind == 2:
                paint_cable(self, colour, depth_mm, cast(Cable, item))
            else:
                self._composite_marker(colour, depth_mm, item, occ)  # type: ignore[arg-type]
        return colour, depth_mm

    def _face_depth(
        self, depth_mm: NDArray[Any], index: int, pts16: NDArray[np.int32], pts_cam: NDArray
    ) -> None:
        """Draw face ``index`` into ``depth_mm``: its plane's depth along each pixel's ray, so
        a face tilted to the camera reads tilted (one depth per face made every plate
        face the camera). A face fixed to the base is the same every frame: kept."""
        kept = self._static_faces.get(index)
        if kept is None:
            h, w = depth_mm.shape
            u0, v0 = np.maximum(np.floor(pts16.min(axis=0) / 16).astype(int) - 1, 0)
            u1, v1 = np.minimum(np.ceil(pts16.max(axis=0) / 16).astype(int) + 2, (w, h))
            if u1 <= u0 or v1 <= v0:
                return
            mask = np.zeros((v1 - v0, u1 - u0), np.uint8)
            cv2.fillPoly(mask, [pts16 - np.array([u0 * 16, v0 * 16])], 1, cv2.LINE_8, 4)
            inside = mask.astype(bool)
            # The plane n . p = n . p0 through the face's corners; a ray (x, y, 1) meets it at
            # z = n . p0 / (n . (x, y, 1)).
            normal = np.cross(pts_cam[1] - pts_cam[0], pts_cam[2] - pts_cam[0])
            xr, yr = self._rays.centres
            along = normal[0] * xr[v0:v1, u0:u1] + normal[1] * yr[v0:v1, u0:u1] + normal[2]
            with np.errstate(divide="ignore"):
                z_mm = float(normal @ pts_cam[0]) / along * 1000.0
            inside &= np.isfinite(z_mm) & (z_mm > 0)
            kept = (v0, u0, inside, z_mm[inside].astype(np.float32))
            if index in self._base_faces:
                self._static_faces[index] = kept
        v0, u0, inside, z = kept
        depth_mm[v0 : v0 + inside.shape[0], u0 : u0 + inside.shape[1]][inside] = z

    def _specular(
        self, pose: MarkerPose, u0: int, v0: int, ph: int, pw: int
    ) -> NDArray[Any] | None:
        """The lamp's mirror image on a glossy disc (law of reflection: the point of the
        disc's plane on the line from the lamp to the camera mirrored in that plane), as a
        spot of weight 0..gain over the patch; None when it is nowhere near the disc."""
        cfg = self.cfg
        if cfg.specular_gain <= 0:
            return None
        n, c = pose.normal, pose.centre_m
        lamp = np.asarray(cfg.light_position_mm, dtype=np.float64) / 1000.0
        cam_mirror = self.t_rc - 2.0 * float((self.t_rc - c) @ n) * n
        denom = float((cam_mirror - lamp) @ n)
        if abs(denom) < 1e-9:
            return None
        mirror = lamp + float((c - lamp) @ n) / denom * (cam_mirror - lamp)
        spot_m = cfg.specular_spot_frac * pose.radius_m
        if np.linalg.norm(mirror - c) > pose.radius_m + 4.0 * spot_m:
            return None
        uv, z = self.project(mirror)
        sigma_px = max(self.cfg.fx_px * spot_m / float(z[0]), 0.5)
        uu = np.arange(u0, u0 + pw)[None, :] - uv[0, 0]
        vv = np.arange(v0, v0 + ph)[:, None] - uv[0, 1]
        weight = cfg.specular_gain * np.exp(-(uu * uu + vv * vv) / (2.0 * sigma_px**2))
        return np.minimum(weight, 1.0).astype(np.float32)

    def _composite_marker(
        self,
        colour: NDArray,
        depth_mm: NDArray,
        samples: list[MarkerPose],
        occ: _Occlusion | None,
    ) -> None:
        cfg = self.cfg
        name = samples[0].name
        key = b"".join(s.centre_m.tobytes() + s.normal.tobytes() for s in samples)
        cached = self._cache.get(name)
        if cached is not None and cached[0] == key:
            u0, v0, cov_m, cov_h, dpl = cached[1]
        else:
            moved = np.linalg.norm(samples[0].centre_m - samples[-1].centre_m)
            use = samples if moved > 2e-5 else [samples[len(samples) // 2]]
            u0, v0, cov_m, cov_h, dpl = self._disc_patch(use, cfg.holder_radius_frac)
            self._cache[name] = (key, (u0, v0, cov_m, cov_h, dpl))
        if cov_m.size == 0:
            return
        ph, pw = cov_m.shape
        ill = self._illum[v0 : v0 + ph, u0 : u0 + pw, None]
        rgba = (0.03, 0.03, 0.03, 1.0) if name in self._aruco else samples[0].rgba
        mcol = np.array(rgba[2::-1], dtype=np.float32) * 255.0 * cfg.marker_albedo
        hcol = np.float32(cfg.holder_8bit)
        cov_o = np.zeros_like(cov_m)
        if occ is not None and occ.marker == name:
            uv, zc = self.project(samples[len(samples) // 2].centre_m)
            r_px = cfg.fx_px * samples[0].radius_m / zc[0]
            uu = np.arange(u0, u0 + pw)[None, :] - uv[0, 0]
            vv = np.arange(v0, v0 + ph)[:, None] - uv[0, 1]
            sd = uu * math.cos(occ.angle_rad) + vv * math.sin(occ.angle_rad)
            cov_o = np.clip(sd - r_px * (1 - 2 * occ.frac) + 0.5, 0, 1)
        bg = colour[v0 : v0 + ph, u0 : u0 + pw].astype(np.float32)
        cm = (cov_m * (1 - cov_o))[..., None]
        ch = (cov_h * (1 - cov_o))[..., None]
        out = bg * (1 - cm - ch - cov_o[..., None]) + (mcol * cm + hcol * ch) * ill
        out += cov_o[..., None] * 45.0 * ill
        spot = self._specular(samples[len(samples) // 2], u0, v0, ph, pw)
        if spot is not None:
            out += (cm * spot[..., None]) * (255.0 * ill - out)
        colour[v0 : v0 + ph, u0 : u0 + pw] = np.clip(out, 0, 255).astype(np.uint8)
        dpatch = depth_mm[v0 : v0 + ph, u0 : u0 + pw]
        solid = (cov_m + cov_h) > 0.5
        dpatch[solid] = dpl[solid]
        dpatch[cov_o > 0.5] = dpl[cov_o > 0.5] - 20.0 if dpl.size else 0.0


def _split_needle(joints: Mapping[str, float]) -> tuple[dict[str, float], bool]:
    """The joints without the truth's needle flag, and whether a needle is in the guides."""
    robot = {k: v for k, v in joints.items() if k != NEEDLE_IN_GUIDES}
    return robot, joints.get(NEEDLE_IN_GUIDES, 0.0) >= 0.5


def _moved_by(markers: MarkerModel, joint: str) -> set[int]:
    """Ids of ``joint`` and every joint after it (none when the URDF has no such joint)."""
    model = markers.model
    jid = model.getJointId(joint)
    return set(model.subtrees[jid]) if jid < model.njoints else set()
