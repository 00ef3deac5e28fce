"""Marker detection: the thesis pipeline (HSV threshold, open/close, contour filters) with
sub-pixel centres, plus ArUco as an alternative marker type.

All coordinates are pixels of the full colour image (u right, v down; pixel centres at
integers, as OpenCV). Work happens on a region of interest (ROI) when one is given, so a
tracker can search a small crop instead of the 1280 x 720 frame.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from needled.vision.frame import Frame
from needled.vision.measure import marker_depth_mm
from needled.vision.settings import ArucoConfig, ColourConfig, DetectConfig, MeasureConfig

Roi = tuple[int, int, int, int]  # u0, v0, u1, v1 (exclusive), full-image pixels

_K3 = np.ones((3, 3), np.uint8)
_W_SCALE = 65535.0  # a pixel's coverage weight 1.0 in _subpixel's 16-bit weight image


@functools.cache
def _ellipse(size_px: int) -> NDArray[Any]:
    # Built once per size: every marker of every frame opens and closes with the same two.
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size_px, size_px))


@dataclass(frozen=True)
class Detection:
    """One marker candidate. Semi-axes from the weighted second moments (px)."""

    colour: str
    u_px: float
    v_px: float
    area_px: float
    major_px: float
    minor_px: float
    bbox: tuple[int, int, int, int]  # u, v, width, height
    depth_mm: float | None
    depth_sigma_mm: float | None


class ColourBands:
    """OpenCV HSV bands (hue 0-179) for each configured colour."""

    def __init__(self, colours: Mapping[str, ColourConfig]) -> None:
        self.bands: dict[str, list[tuple[NDArray[Any], NDArray[Any]]]] = {}
        for name, c in colours.items():
            lo, hi = c.hue_min_deg / 2.0, c.hue_max_deg / 2.0
            spans = [(lo, hi)] if lo <= hi else [(lo, 180.0), (0.0, hi)]
            self.bands[name] = [
                (
                    np.array([math.floor(a), c.saturation_min_8bit, c.value_min_8bit], np.uint8),
                    np.array([min(math.ceil(b), 179), 255, 255], np.uint8),
                )
                for a, b in spans
            ]

    def mask(self, hsv: NDArray[Any], colour: str) -> NDArray[Any]:
        spans = self.bands[colour]
        m: NDArray[Any] = cv2.inRange(hsv, spans[0][0], spans[0][1])
        for lo, hi in spans[1:]:
            m = cv2.bitwise_or(m, cv2.inRange(hsv, lo, hi))
        return m

    def classify_rgba(self, rgba: Sequence[float]) -> str:
        """The configured colour whose band holds this URDF material colour."""
        px = np.array([[[rgba[2] * 255, rgba[1] * 255, rgba[0] * 255]]], np.uint8)
        hsv = cv2.cvtColor(px, cv2.COLOR_BGR2HSV)
        for name in self.bands:
            if self.mask(hsv, name)[0, 0]:
                return name
        raise ValueError(f"marker colour {tuple(rgba)} is in no configured [vision.colours] band")


def _subpixel(
    bgr: NDArray[Any], blob: NDArray[Any]
) -> tuple[float, float, float, float, float] | None:
    """Coverage-weighted centre, area and semi-axes of ``blob`` inside ``bgr`` (local px).

    Each pixel's weight is its position between the local background colour and the marker
    colour (projection on their difference), so anti-aliased edge pixels count by their
    coverage and the centroid is sub-pixel and unbiased for any marker/background colours.
    """
    inner = cv2.erode(blob, _K3, iterations=2)
    grown = cv2.dilate(blob, _K3, iterations=2)
    # Four dilations are two more of the two already done.
    ring = cv2.subtract(cv2.dilate(grown, _K3, iterations=2), grown)
    if cv2.countNonZero(inner) < 3 or cv2.countNonZero(ring) < 3:
        return None
    # In floats, not numpy: each of these is a few values, and a marker a frame each.
    fg, bg = cv2.mean(bgr, inner)[:3], cv2.mean(bgr, ring)[:3]
    d = [f - b for f, b in zip(fg, bg, strict=True)]
    nd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    if nd < 100.0:  # marker and background within 10 levels: no contrast to weight by
        return None
    # (pixel - bg) . d / |d|^2 in one pass: OpenCV's per-pixel affine map. Scaled to 16
    # bits, so its saturation is the clip to [0, 1] (weights to 1/65535).
    g = [x * _W_SCALE / nd for x in d]
    offset = -(bg[0] * g[0] + bg[1] * g[1] + bg[2] * g[2])
    w = cv2.transform(bgr.astype(np.uint16), np.array([[*g, offset]], np.float32))
    w = cv2.bitwise_and(w, w, mask=grown)  # zero beyond the grown blob
    m = cv2.moments(w)
    if m["m00"] <= 0:
        return None
    cu, cv = m["m10"] / m["m00"], m["m01"] / m["m00"]
    mu20, mu02, mu11 = m["mu20"] / m["m00"], m["mu02"] / m["m00"], m["mu11"] / m["m00"]
    tr, det = mu20 + mu02, mu20 * mu02 - mu11 * mu11
    disc = math.sqrt(max(tr * tr / 4 - det, 0.0))
    # A uniform ellipse with semi-axes a, b has second moments a^2/4, b^2/4.
    major = 2.0 * math.sqrt(max(tr / 2 + disc, 0.0))
    minor = 2.0 * math.sqrt(max(tr / 2 - disc, 0.0))
    return cu, cv, float(m["m00"]) / _W_SCALE, major, minor


def detect_colour(
    frame: Frame,
    colour: str,
    bands: ColourBands,
    cfg: DetectConfig,
    mcfg: MeasureConfig,
    roi: Roi | None = None,
    hsv: NDArray[Any] | None = None,
) -> list[Detection]:
    """Circular blobs of ``colour`` inside ``roi`` (or the whole frame), depth-filtered.

    ``hsv`` may be the whole frame already converted (saves one conversion per colour).
    """
    h, w = frame.colour_bgr.shape[:2]
    u0, v0, u1, v1 = roi if roi is not None else (0, 0, w, h)
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w), min(v1, h)
    if u1 - u0 < 4 or v1 - v0 < 4:
        return []
    crop = frame.colour_bgr[v0:v1, u0:u1]
    hsv_crop = hsv[v0:v1, u0:u1] if hsv is not None else cv2.cvtColor(crop, cv2.COLOR_BGR2HSV)
    mask = bands.mask(hsv_crop, colour)
    if cfg.open_kernel_px > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _ellipse(cfg.open_kernel_px))
    if cfg.close_kernel_px > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _ellipse(cfg.close_kernel_px))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out: list[Detection] = []
    for cnt in contours:
        area = cv2.contourArea(cnt)
        if not cfg.min_area_px <= area <= cfg.max_area_px:
            continue
        hull = cv2.convexHull(cnt)
        perim = cv2.arcLength(hull, True)
        # Hull perimeter: the raw contour's staircase would make small circles look jagged.
        if perim <= 0 or 4 * math.pi * area / perim**2 < cfg.min_circularity:
            continue
        if len(cv2.approxPolyDP(cnt, 0.01 * perim, True)) <= cfg.min_vertices:
            continue
        bx, by, bw, bh = cv2.boundingRect(cnt)
        pad = 6
        lx0, ly0 = max(bx - pad, 0), max(by - pad, 0)
        lx1, ly1 = min(bx + bw + pad, u1 - u0), min(by + bh + pad, v1 - v0)
        blob = np.zeros((ly1 - ly0, lx1 - lx0), np.uint8)
        cv2.drawContours(blob, [cnt], -1, 255, -1, offset=(-lx0, -ly0))
        sub = _subpixel(crop[ly0:ly1, lx0:lx1], blob)
        if sub is None:
            mo = cv2.moments(cnt)
            r = math.sqrt(area / math.pi)
            sub = (mo["m10"] / mo["m00"] - lx0, mo["m01"] / mo["m00"] - ly0, area, r, r)
        cu, cv, warea, major, minor = sub
        u, v = cu + lx0 + u0, cv + ly0 + v0
        z: float | None = None
        zs: float | None = None
        if frame.depth is not None:
            dz = marker_depth_mm(frame, u, v, minor, mcfg)
            if dz is None:
                continue
            z, zs = dz
            if not cfg.depth_min_mm <= z <= cfg.depth_max_mm:
                continue
        out.append(Detection(colour, u, v, warea, major, minor, (bx + u0, by + v0, bw, bh), z, zs))
    return out


@dataclass(frozen=True)
class MarkerClass:
    """What detection needs to know about a marker: colour band and true radius (m)."""

    name: str
    colour: str
    radius_m: float


def metric_radius_m(det: Detection, fx_px: float, fy_px: float) -> float | None:
    """Marker radius implied by the ellipse's major semi-axis and depth (m)."""
    if det.depth_mm is None:
        return None
    return det.major_px * det.depth_mm / 1000.0 / (0.5 * (fx_px + fy_px))


def assign(
    detections: Sequence[Detection],
    markers: Sequence[MarkerClass],
    fx_px: float,
    fy_px: float,
    tolerance_frac: float,
) -> dict[str, Detection]:
    """Name detections: per colour, a min-cost matching on relative radius mismatch.

    Markers of one colour differ in size, so the metric radius (size x depth / f) tells
    them apart; candidates off by more than ``tolerance_frac`` are never matched.
    """
    out: dict[str, Detection] = {}
    for colour in {m.colour for m in markers}:
        ms = [m for m in markers if m.colour == colour]
        ds = [d for d in detections if d.colour == colour]
        if not ds:
            continue
        cost = np.full((len(ms), len(ds)), 1e6)
        for i, m in enumerate(ms):
            for j, d in enumerate(ds):
                r = metric_radius_m(d, fx_px, fy_px)
                if r is None:
                    continue
                err = abs(r / m.radius_m - 1.0)
                if err <= tolerance_frac:
                    cost[i, j] = err
        rows, cols = linear_sum_assignment(cost)
        for i, j in zip(rows, cols, strict=True):
            if cost[i, j] < 1e6:
                out[ms[i].name] = ds[j]
    return out


def detect_all(
    frame: Frame,
    markers: Sequence[MarkerClass],
    bands: ColourBands,
    cfg: DetectConfig,
    mcfg: MeasureConfig,
    exclude_px: Sequence[tuple[float, float, float]] = (),
) -> dict[str, Detection]:
    """Whole-frame detection and naming of ``markers`` (initialisation, re-detection).

    ``exclude_px`` lists (u, v, radius) of markers already tracked: blobs there are not
    candidates, so a search for one lost marker cannot take a similar-sized neighbour's.
    """
    hsv = cv2.cvtColor(frame.colour_bgr, cv2.COLOR_BGR2HSV)
    dets: list[Detection] = []
    for colour in sorted({m.colour for m in markers}):
        dets += detect_colour(frame, colour, bands, cfg, mcfg, hsv=hsv)
    dets = [
        d for d in dets if all(math.hypot(d.u_px - u, d.v_px - v) > r for u, v, r in exclude_px)
    ]
    i = frame.intrinsics
    return assign(dets, markers, i.fx_px, i.fy_px, cfg.radius_tolerance_frac)


class ArucoDetector:
    """ArUco markers: the centre is the intersection of the square's diagonals, which is
    the projection of the true centre under perspective (unlike the corners' mean)."""

    def __init__(self, cfg: ArucoConfig) -> None:
        dict_id = getattr(cv2.aruco, cfg.dictionary, None)
        if dict_id is None:
            raise ValueError(f"unknown ArUco dictionary {cfg.dictionary!r}")
        self._ids = {v: k for k, v in cfg.ids.items()}
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(dict_id), params)

    def detect(self, frame: Frame, mcfg: MeasureConfig) -> dict[str, Detection]:
        corners, ids, _ = self._det.detectMarkers(frame.colour_bgr)
        out: dict[str, Detection] = {}
        if ids is None:
            return out
        for c, i in zip(corners, ids.ravel(), strict=True):
            name = self._ids.get(int(i))
            if name is None:
                continue
            p = c.reshape(4, 2).astype(np.float64)
            # Diagonals p0-p2 and p1-p3: solve p0 + s (p2 - p0) = p1 + t (p3 - p1).
            a = np.column_stack([p[2] - p[0], p[1] - p[3]])
            s = np.linalg.solve(a, p[1] - p[0])[0]
            u, v = p[0] + s * (p[2] - p[0])
            side = float(np.mean(np.linalg.norm(p - np.roll(p, 1, axis=0), axis=1)))
            z: float | None = None
            zs: float | None = None
            if frame.depth is not None:
                dz = marker_depth_mm(frame, float(u), float(v), side / 2, mcfg)
                if dz is not None:
                    z, zs = dz
            x0, y0 = p.min(axis=0)
            x1, y1 = p.max(axis=0)
            out[name] = Detection(
                "aruco",
                float(u),
                float(v),
                side * side,
                side / 2,
                side / 2,
                (int(x0), int(y0), int(x1 - x0) + 1, int(y1 - y0) + 1),
                z,
                zs,
            )
        return out
