"""From marker pixels to 3D points (camera frame, mm) and to joint values.

Depth is made robust by fitting a plane to the marker's own depth pixels (the markers are
flat) and reading it at the sub-pixel centre: single-pixel depth has the full D435 noise,
the fit averages it down and removes the tilt bias of a plain mean.

Joint values need no camera extrinsics: a distance between two markers is the same in the
camera and robot frames. For each joint the solver uses every marker pair whose distance,
in the URDF model, depends on that joint and no other (the configured pair, e.g.
Joint_1_1-Ref_1, plus any others such as Joint_1_1-Joint_0 on the same two bodies), and
finds the joint value that best explains the measured distances on a dense table of the
model's distance curves. Zero and sign therefore come from the model at q = 0, never from
configuration. For Joint_0 this is the marker's angle about the axis: two pairs at right
angles (Joint_0-Ref_0 and Ref_1-Ref_0) keep the sensitivity up over the whole range.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needled.vision.crosspairs import CrossPairs
from needled.vision.frame import Frame, Intrinsics
from needled.vision.markers import MarkerModel
from needled.vision.settings import MeasureConfig

TABLE_SAMPLES = 1001
# Two fits of a joint's distances closer than this in chi-square (3 sigma) are both taken
# as possible: the reading is ambiguous, not valid.
AMBIGUOUS_CHI2 = 9.0
# Pixel indices along a row or column, sliced per marker instead of built (np.arange).
_AXIS_PX = np.arange(16384, dtype=np.float64)


def marker_depth_mm(
    frame: Frame, u_px: float, v_px: float, radius_px: float, cfg: MeasureConfig
) -> tuple[float, float] | None:
    """Robust depth of a flat marker at its centre: (depth mm, 1-sigma mm), or None.

    Uses valid pixels within ``depth_inner_frac`` of ``radius_px`` (edges mix the marker
    with what is behind it), a least-squares plane with one 3-sigma outlier pass, and
    the fit's standard error corrected for the depth noise's spatial correlation.
    """
    depth = frame.depth
    if depth is None:
        return None
    h, w = depth.shape
    r = max(radius_px * cfg.depth_inner_frac, 1.5)
    u0, u1 = max(int(u_px - r), 0), min(int(u_px + r) + 2, w)
    v0, v1 = max(int(v_px - r), 0), min(int(v_px + r) + 2, h)
    if u1 <= u0 or v1 <= v0:
        return None
    patch = depth[v0:v1, u0:u1]
    du, dv = _AXIS_PX[u0:u1] - u_px, _AXIS_PX[v0:v1] - v_px
    # The valid pixels inside the disc, as indices: each array below is then one gather.
    iv, iu = np.nonzero((np.add.outer(dv * dv, du * du) <= r * r) & (patch > 0))
    n = len(iv)
    if n < cfg.depth_min_pixels:
        return None
    if cfg.depth_mode == "median":
        z = patch[iv, iu] * float(frame.depth_unit_mm)
        med = float(np.median(z))
        s = 1.2533 * _std(z) / math.sqrt(max(n / _corr_area(cfg), 1.0))
        return _unbiased(frame, med, u_px, v_px), s
    # The plane's design matrix with z as its last column: one product gives every sum.
    x = np.empty((n, 4))
    x[:, 0] = 1.0
    x[:, 1] = du[iu]
    x[:, 2] = dv[iv]
    np.multiply(patch[iv, iu], float(frame.depth_unit_mm), out=x[:, 3])
    try:
        coef, rss = _plane(x)
    except np.linalg.LinAlgError:  # degenerate support (pixels on a line): no plane
        return None
    s_res = math.sqrt(max(rss, 0.0) / n)
    res = np.abs(x[:, 3] - x[:, :3] @ coef)
    if float(res.max()) > 4.0 * s_res + 1e-9:
        keep = res <= 4.0 * s_res + 1e-9
        kept = int(np.count_nonzero(keep))
        if kept >= cfg.depth_min_pixels:
            # One 4-sigma pass drops occluder edges and stereo outliers.
            x, n = x[keep], kept
            try:
                coef, rss = _plane(x)
            except np.linalg.LinAlgError:
                return None
            s_res = math.sqrt(max(rss, 0.0) / n)
    # Standard error of the plane's value at the centroid (~ the marker centre): one
    # independent sample per correlation area.
    sigma = s_res * math.sqrt(_corr_area(cfg) / n)
    depth_mm = _unbiased(frame, float(coef[0]), u_px, v_px)
    return depth_mm, max(sigma, 0.5 * frame.depth_unit_mm / math.sqrt(n))


def _unbiased(frame: Frame, depth_mm: float, u_px: float, v_px: float) -> float:
    """The depth with the unit's measured bias at this pixel taken out (a calibration's
    map; unchanged without one)."""
    if frame.depth_bias is None:
        return depth_mm
    return frame.depth_bias.correct_mm(depth_mm, u_px, v_px)


def _std(x: NDArray[np.floating[Any]]) -> float:
    """np.std(x) without its generic machinery (~50 us a call on a few hundred pixels)."""
    d = x - x.mean()
    return math.sqrt(float(d @ d) / len(x))


def _plane(x: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Least-squares z = c0 + c1 u + c2 v for the rows [1, u, v, z] of ``x``: the
    coefficients and the residual sum of squares. By the 3 x 3 normal equations (fast on
    ~500 px): one product gives every sum, the symmetric system is solved by its adjugate
    (np.linalg.solve costs more than the fit itself at this size), and the residual sum is
    z'z - c'X'z, in doubles (about 1e-9 of it lost to cancellation at 0.5 m). LinAlgError
    where the system is singular, as np.linalg.solve raises it."""
    (a, b, c, p), (_, d, e, q), (_, _, f, r), (_, _, _, zz) = (x.T @ x).tolist()
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * c00 + b * c01 + c * c02
    if det == 0.0:
        raise np.linalg.LinAlgError("singular plane fit")
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    k0 = (c00 * p + c01 * q + c02 * r) / det
    k1 = (c01 * p + c11 * q + c12 * r) / det
    k2 = (c02 * p + c12 * q + c22 * r) / det
    return np.array([k0, k1, k2]), zz - (k0 * p + k1 * q + k2 * r)


def _corr_area(cfg: MeasureConfig) -> float:
    # Pixels per independent depth sample for a Gaussian correlation of sigma s: 4 pi s^2.
    return max(1.0, 4.0 * math.pi * cfg.depth_correlation_px**2)


def deproject_mm(intr: Intrinsics, u_px: float, v_px: float, z_mm: float) -> NDArray[np.float64]:
    """Pixel + depth -> camera-frame point (mm): x right, y down, z along the optical axis.
    The pixel is first undistorted with the lens model the camera (or its calibration
    file) gives: a marker 300 px off centre moves ~1-4 px under a D435-like lens."""
    u_px, v_px = intr.undistort_px(u_px, v_px)
    return np.array(
        [(u_px - intr.cx_px) * z_mm / intr.fx_px, (v_px - intr.cy_px) * z_mm / intr.fy_px, z_mm]
    )


def point_covariance_mm2(
    intr: Intrinsics, u_px: float, v_px: float, z_mm: float, sigma_px: float, sigma_z_mm: float
) -> NDArray[np.float64]:
    """First-order covariance of ``deproject_mm`` for isotropic pixel and depth noise:
    J diag(s^2, s^2, sz^2) J' with J = [[z/fx, 0, x/fx], [0, z/fy, y/fy], [0, 0, 1]] (x, y
    the pixel's offset from the principal point), written out (a marker a frame each)."""
    a, b = z_mm / intr.fx_px, z_mm / intr.fy_px
    c, e = (u_px - intr.cx_px) / intr.fx_px, (v_px - intr.cy_px) / intr.fy_px
    s2, t2 = sigma_px * sigma_px, sigma_z_mm * sigma_z_mm
    return np.array(
        [
            [a * a * s2 + c * c * t2, c * e * t2, c * t2],
            [c * e * t2, b * b * s2 + e * e * t2, e * t2],
            [c * t2, e * t2, t2],
        ]
    )


@dataclass(frozen=True)
class MarkerPoint:
    """A marker centre in the camera frame (mm) with its 3 x 3 covariance (mm^2)."""

    name: str
    p_mm: NDArray[np.float64]
    cov_mm2: NDArray[np.float64]


def points_from_observations(
    observations: Mapping[str, Any], intr: Intrinsics, radius_m: Mapping[str, float]
) -> dict[str, MarkerPoint]:
    """Tracker observations (``track.Observation``) -> camera-frame points with covariance.

    Without depth (a UVC camera, or depth missing) the depth comes from the marker's
    apparent size: z = f * R / r_px, with R the URDF radius.
    """
    out: dict[str, MarkerPoint] = {}
    f = 0.5 * (intr.fx_px + intr.fy_px)
    for name, o in observations.items():
        z, zs = o.depth_mm, o.depth_sigma_mm
        if z is None or zs is None:
            if name not in radius_m or o.radius_px <= 1.0:
                continue
            z = f * radius_m[name] * 1000.0 / o.radius_px
            zs = z * 0.05 / o.radius_px  # ~0.05 px on the radius
        p = deproject_mm(intr, o.u_px, o.v_px, z)
        out[name] = MarkerPoint(
            name, p, point_covariance_mm2(intr, o.u_px, o.v_px, z, o.sigma_px, zs)
        )
    return out


@dataclass(frozen=True)
class JointReading:
    """One joint from the camera. ``q`` in m (prismatic) or rad (revolute), as Pinocchio;
    ``distance_mm`` is the configured pair's 3D distance (the thesis's quantity)."""

    joint: str
    q: float
    q_sigma: float
    revolute: bool
    distance_mm: float | None
    distance_sigma_mm: float | None
    pairs_used: int
    valid: bool
    # A marker it rests on was predicted this frame, not seen (hidden, or its disc cut):
    # good enough to show, not to judge a move by.
    coasted: bool = False
    # 1 sigma (units of q) of the reading against the MCU's counts since calibration: the
    # same as q_sigma but with each identified marker known to the fit's residual. The
    # rest of its placement error (the prior's, along what the data cannot tell from a
    # joint's zero) moves the reading as a zero would, and calibration's camera-measured
    # zero took that up: it shifts where the robot is believed to be, not whether a count
    # and the camera still agree. NaN where nothing is identified (q_sigma then).
    drift_sigma: float = math.nan
    # The largest of its pairs' |measured - model distance| at q, or at the end of the
    # joint's travel where q is past it (mm): a few tenths where the model fits, tens of
    # mm where a disc was taken for another. NaN: no pair seen.
    residual_mm: float = math.nan
    # Where more than one value fits (a folded pair alone, the joint inside the fold's
    # mirror of its travel) and the reading is valid in every other respect: each of them.
    # Such a reading is not valid; the solver takes the one the other joints' markers
    # single out where they do (:mod:`needled.vision.crosspairs`), and a caller that knows
    # roughly where the joint is (the MCU's counts) may take the one near that (:meth:`near`).
    branches: tuple[float, ...] = ()

    def near(self, expected: float, window: float) -> JointReading | None:
        """This ambiguous reading's one branch within ``window`` of ``expected`` (units
        of q), with every other more than ``2 window`` away: a measurement where the
        joint is known to lie within ``window`` of ``expected``; None where no branch or
        more than one could be it. (Its sigma is the best fit's: a fold mirrors the slope.)"""
        if self.coasted or not self.branches:
            return None
        dist = [abs(b - expected) for b in self.branches]
        inside = [b for b, d in zip(self.branches, dist, strict=True) if d <= window]
        if len(inside) != 1 or sorted(dist)[1] <= 2.0 * window:
            return None
        return dataclasses.replace(self, q=inside[0], valid=True, branches=())

    @property
    def measured(self) -> bool:
        """Valid and seen this frame: fit to judge where the robot is."""
        return self.valid and not self.coasted and math.isfinite(self.q)

    @property
    def check_sigma(self) -> float:
        """The sigma a count-to-camera check allows: ``drift_sigma`` where identified."""
        return self.drift_sigma if math.isfinite(self.drift_sigma) else self.q_sigma


@dataclass(frozen=True)
class _PairCurve:
    a: str
    b: str
    d_mm: NDArray[np.float64]  # distance at each table q
    slope: NDArray[np.float64]  # d(distance)/dq, mm per m or rad
    monotonic: bool  # alone, it determines q uniquely


class JointSolver:
    """Joint values from measured marker points; the tables come from the model at build."""

    def __init__(self, markers: MarkerModel, pairs: Mapping[str, str], cfg: MeasureConfig) -> None:
        self.cfg = cfg
        self.pairs = dict(pairs)
        names = markers.names
        for joint, ref in self.pairs.items():
            if joint not in names or ref not in names:
                raise ValueError(f"pair {joint}-{ref}: both need a marker_* frame in the URDF")
        self._grid: dict[str, NDArray[np.float64]] = {}
        self._curves: dict[str, list[_PairCurve]] = {}
        self._range: dict[str, tuple[float, float]] = {}
        self._revolute: dict[str, bool] = {}
        dep = _pair_dependence(markers)
        assumed: dict[str, set[str]] = {}
        for joint, ref in self.pairs.items():
            lo, hi = markers.joint_range(joint)
            grid = np.linspace(lo, hi, TABLE_SAMPLES)
            chosen = [(joint, ref)]
            assumed[joint] = dep.get((joint, ref), dep.get((ref, joint), set())) - {joint}
            if cfg.use_all_pairs:
                # The pairs that move with this joint and with nothing the configured pair
                # does not move with: no assumption beyond that pair's own. (Identified, a
                # marker sits a fraction of a mm off a passive tilt's axis, and the configured
                # pair too depends on the tilt, held at zero in the tables; requiring the
                # joint alone then left the middle slider one pair where the design has two.)
                allowed = dep.get((joint, ref), dep.get((ref, joint), set())) | {joint}
                chosen += [
                    p
                    for p, js in dep.items()
                    if joint in js and js <= allowed and set(p) != {joint, ref}
                ]
            centres = [markers.centres_m({joint: float(q)}) for q in grid]
            curves = []
            for a, b in chosen:
                d = np.array([np.linalg.norm(c[a] - c[b]) * 1000.0 for c in centres])
                slope = np.gradient(d, grid)
                mono = bool(np.all(np.diff(d) > 0) or np.all(np.diff(d) < 0))
                curves.append(_PairCurve(a, b, d, slope, mono))
            if not curves[0].monotonic:
                raise ValueError(f"{joint}-{ref}: distance is not monotonic over the joint range")
            self._grid[joint], self._curves[joint] = grid, curves
            self._range[joint] = (lo, hi)
            self._revolute[joint] = markers.is_revolute(joint)
        self._cross = CrossPairs(
            markers, dep, {j: self.pairs_for(j) for j in self._curves}, assumed
        )
        # Marker pairs on one rigid body (their distance depends on no joint) measure the
        # camera's scale: a depth scale error or a focal-length error scales every distance.
        c0 = markers.centres_m({})
        self._rigid = {
            p: float(np.linalg.norm(c0[p[0]] - c0[p[1]]) * 1000.0)
            for p, js in dep.items()
            if not js and np.linalg.norm(c0[p[0]] - c0[p[1]]) > 0.02
        }
        # How well the model knows where each marker is (mm, 1 sigma per axis): a
        # hand-placed disc before identification, the fit's error after. A pair's model
        # distance is off by about sqrt(sa^2 + sb^2): weighed in like noise, so a short
        # pair of misplaced markers neither sets the scale nor fails a consistent reading.
        sigma = markers.position_sigma_mm
        self._model_var = {
            n: (sigma.get(n, cfg.marker_position_sigma_mm)) ** 2 for n in markers.names
        }
        # The same, what a count-to-camera check must allow (``JointReading.drift_sigma``).
        residual = markers.residual_sigma_mm
        self._drift_var = {n: residual[n] ** 2 for n in markers.names if n in residual}
        self.reset()

    def _pair_model_var(self, a: str, b: str) -> float:
        return self._model_var[a] + self._model_var[b]

    def _pair_drift_var(self, a: str, b: str) -> float:
        """A marker the fit did not place (the base's, say) keeps its placement error."""
        return self._drift_var.get(a, self._model_var[a]) + self._drift_var.get(
            b, self._model_var[b]
        )

    def reset(self) -> None:
        """Forget the learned scale (a new camera, a new placement)."""
        self.scale = 1.0
        self.scale_sigma = math.inf
        self._scale_n = 0

    def pairs_for(self, joint: str) -> list[tuple[str, str]]:
        return [(c.a, c.b) for c in self._curves[joint]]

    @property
    def cross_pairs(self) -> CrossPairs:
        """What tells a folded reading's branches apart (:mod:`needled.vision.crosspairs`)."""
        return self._cross

    @property
    def rigid_pairs(self) -> list[tuple[str, str]]:
        return list(self._rigid)

    def _update_scale(self, points: Mapping[str, MarkerPoint], geometry: _Geometry) -> None:
        num = den = 0.0
        for (a, b), d_model in self._rigid.items():
            pa, pb = points.get(a), points.get(b)
            if pa is None or pb is None:
                continue
            d, var = geometry(a, b)
            var = (var + self._pair_model_var(a, b)) / d_model**2 + 1e-12
            num += (d / d_model) / var
            den += 1.0 / var
        if den == 0.0:
            return
        self._scale_n += 1
        # Running mean at first, then an exponential average over scale_window_frames.
        alpha = max(1.0 / self._scale_n, 1.0 / self.cfg.scale_window_frames)
        self.scale += alpha * (num / den - self.scale)
        n_eff = min(self._scale_n, self.cfg.scale_window_frames)
        self.scale_sigma = math.sqrt(1.0 / den / n_eff)

    def solve(
        self, points: Mapping[str, MarkerPoint], coasting: frozenset[str] = frozenset()
    ) -> dict[str, JointReading]:
        """Joint values from marker points; ``coasting`` names the markers whose point is
        a prediction this frame. A joint whose reading rests on a predicted point is read
        again from the seen markers alone, and that reading is kept where it is valid: only
        seen markers can show a step lost (a hidden Ref_2 left Joint_3_1 unmeasured for
        3 s at 5 of 14 targets on one robot, a positioning FAULT each, while the
        Joint_1_1 marker it also pairs with was in view)."""
        geometry = _pair_geometry(points)
        if self.cfg.scale_from_rigid_pairs and self._rigid:
            self._update_scale(points, geometry)
        k_scale = self.scale if self.cfg.scale_from_rigid_pairs else 1.0
        out: dict[str, JointReading] = {}
        for joint in self._curves:
            reading = self._solve_joint(joint, points, geometry, k_scale, coasting)
            if reading.coasted:
                seen = self._solve_joint(joint, points, geometry, k_scale, coasting, skip=True)
                if seen.measured:
                    reading = seen
            out[joint] = reading
        self._resolve_branches(out, points, geometry, k_scale, coasting)
        return out

    def _resolve_branches(
        self,
        out: dict[str, JointReading],
        points: Mapping[str, MarkerPoint],
        geometry: _Geometry,
        k_scale: float,
        coasting: frozenset[str],
    ) -> None:
        """Each folded reading (two branches) as the branch the other joints' markers
        single out, where they do (:mod:`needled.vision.crosspairs`)."""
        folded = [j for j, r in out.items() if r.branches]
        if not folded:
            return
        measured = {j: (r.q, r.q_sigma) for j, r in out.items() if r.measured}
        seen = frozenset(points) - coasting

        def scaled(a: str, b: str) -> tuple[float, float]:
            return self._scaled(geometry, a, b, k_scale)

        def fits(residual_mm: float, var_mm2: float) -> bool:
            return _fits(residual_mm, var_mm2, self.cfg.max_pair_residual_mm)

        for j in folded:
            others = {k: v for k, v in measured.items() if k != j}
            resolved = self._cross.resolve(out[j], others, seen, scaled, self._pair_model_var, fits)
            if resolved is not None:
                out[j] = resolved

    def _solve_joint(
        self,
        joint: str,
        points: Mapping[str, MarkerPoint],
        geometry: _Geometry,
        k_scale: float,
        coasting: frozenset[str],
        skip: bool = False,
    ) -> JointReading:
        """One joint from its pairs (those with a ``coasting`` marker left out with
        ``skip``)."""
        grid = self._grid[joint]
        cost = np.zeros_like(grid)
        used = []
        drift_vars = []
        primary: tuple[float, float] | None = None
        for c in self._curves[joint]:
            if c.a not in points or c.b not in points:
                continue
            if skip and (c.a in coasting or c.b in coasting):
                continue
            d, var = self._scaled(geometry, c.a, c.b, k_scale)
            if self._drift_var:  # identified: else no drift_sigma, nothing to keep
                drift_vars.append(var + self._pair_drift_var(c.a, c.b))
            var += self._pair_model_var(c.a, c.b)
            if (c.a, c.b) == (joint, self.pairs[joint]):
                primary = (d, math.sqrt(var))
            cost += (c.d_mm - d) ** 2 / var
            used.append((c, var, d))
        if not used:
            return JointReading(
                joint, math.nan, math.inf, self._revolute[joint], None, None, 0, False
            )
        k = int(np.argmin(cost))
        q = _refined(grid, cost, k, used)
        slopes = [float(np.interp(q, grid, c.slope)) ** 2 for c, _, _ in used]
        info = sum(s2 / var for s2, (_, var, _) in zip(slopes, used, strict=True))
        sigma = 1.0 / math.sqrt(info) if info > 0 else math.inf
        drift = math.nan
        if self._drift_var:
            info_drift = sum(s2 / v for s2, v in zip(slopes, drift_vars, strict=True))
            drift = 1.0 / math.sqrt(info_drift) if info_drift > 0 else math.inf
        residuals = self._residuals(joint, q, used)
        valid = math.isfinite(sigma) and self._fit(joint, q, used, residuals)
        # Without a monotonic curve (the configured pair hidden, say) two values can fit:
        # unique still where every other fit lies past the travel (a folded pair's mirror
        # of most of the joint's range does).
        fits = [k] if any(c.monotonic for c, _, _ in used) else _good_fits(cost)
        branches: tuple[float, ...] = ()
        if valid and len(fits) > 1:
            valid = False
            at = [_refined(grid, cost, i, used) for i in fits]
            branches = tuple(
                b for b in at if self._fit(joint, b, used, self._residuals(joint, b, used))
            )
        return JointReading(
            joint,
            q,
            sigma,
            self._revolute[joint],
            primary[0] if primary else None,
            primary[1] if primary else None,
            len(used),
            valid,
            any(c.a in coasting or c.b in coasting for c, _, _ in used),
            drift,
            max(abs(r) for r in residuals),
            branches if len(branches) > 1 else (),
        )

    def _scaled(self, geometry: _Geometry, a: str, b: str, k_scale: float) -> tuple[float, float]:
        """A pair's measured distance and its variance (mm, mm^2), the camera's learned
        scale taken out, its uncertainty kept in."""
        d, var = geometry(a, b)
        var = var / k_scale**2 + 1e-12
        d /= k_scale
        if self.cfg.scale_from_rigid_pairs and math.isfinite(self.scale_sigma):
            # A scale error grows with the distance: it drifts with the joint too.
            var += (d * self.scale_sigma) ** 2
        return d, var

    def _residuals(
        self, joint: str, q: float, used: list[tuple[_PairCurve, float, float]]
    ) -> list[float]:
        """Each pair's measured minus model distance (mm) at ``q`` held within the travel
        (its margin included): a distance past it shows as the residual it leaves there,
        not as none (one pair alone fits exactly wherever it puts q)."""
        lo, hi = self._range[joint]
        margin = self.cfg.range_margin_frac * (hi - lo)
        q_in = min(max(q, lo - margin), hi + margin)
        return [d - _model_distance_mm(c, self._grid[joint], q_in) for c, _, d in used]

    def _fit(
        self,
        joint: str,
        q: float,
        used: list[tuple[_PairCurve, float, float]],
        residuals: list[float],
    ) -> bool:
        """``q`` within the travel (its margin included) and every pair's measured distance
        agreeing with the model's there."""
        lo, hi = self._range[joint]
        margin = self.cfg.range_margin_frac * (hi - lo)
        floor = self.cfg.max_pair_residual_mm
        return (lo - margin <= q <= hi + margin) and all(
            _fits(r, var, floor) for r, (_, var, _) in zip(residuals, used, strict=True)
        )


_Geometry = Callable[[str, str], tuple[float, float]]


def _pair_geometry(points: Mapping[str, MarkerPoint]) -> _Geometry:
    """(distance mm, its variance mm^2 along the pair's line) for two of ``points``, in
    floats: about twenty pairs a frame, and numpy's call cost on 3-vectors was most of the
    solver's time."""
    flat = {n: (p.p_mm.tolist(), p.cov_mm2.ravel().tolist()) for n, p in points.items()}

    def geometry(a: str, b: str) -> tuple[float, float]:
        (pa, ca), (pb, cb) = flat[a], flat[b]
        dx, dy, dz = pa[0] - pb[0], pa[1] - pb[1], pa[2] - pb[2]
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        k = 1.0 / max(d, 1e-9)
        ux, uy, uz = dx * k, dy * k, dz * k
        c = [x + y for x, y in zip(ca, cb, strict=True)]
        var = (
            ux * (c[0] * ux + c[1] * uy + c[2] * uz)
            + uy * (c[3] * ux + c[4] * uy + c[5] * uz)
            + uz * (c[6] * ux + c[7] * uy + c[8] * uz)
        )
        return d, var

    return geometry


def _model_distance_mm(c: _PairCurve, grid: NDArray[np.float64], q: float) -> float:
    """The pair's model distance at ``q``; past the table's ends, along its end slope (as
    :func:`_beyond_the_edge` put q there)."""
    if q < grid[0]:
        return float(c.d_mm[0] + c.slope[0] * (q - grid[0]))
    if q > grid[-1]:
        return float(c.d_mm[-1] + c.slope[-1] * (q - grid[-1]))
    return float(np.interp(q, grid, c.d_mm))


def _beyond_the_edge(q_edge: float, k: int, used: list[tuple[_PairCurve, float, float]]) -> float:
    """Where distances that fit best at an end of the table put the joint: one Gauss-Newton
    step out from that end. The table spans the joint's travel, so its best fit there is
    also what distances of a joint far past its end give (a disc of the marker's colour
    taken for it, 215 mm from its pair where 126 mm is the most, was read at the limit,
    seen in bench targets); the range check must see how far past the end they put it."""
    num = den = 0.0
    for c, var, d in used:
        slope = float(c.slope[k])
        num += slope * (d - float(c.d_mm[k])) / var
        den += slope * slope / var
    if den <= 0.0:
        return q_edge
    step = num / den
    # Only outwards: inwards the table's own samples fit worse, or the minimum were there.
    outwards = step < 0.0 if k == 0 else step > 0.0
    return q_edge + step if outwards else q_edge


def _refined(
    grid: NDArray[np.float64],
    cost: NDArray[np.float64],
    k: int,
    used: list[tuple[_PairCurve, float, float]],
) -> float:
    """The table's minimum at index ``k`` refined: a parabola through its neighbours, or
    at an end of the table where the fit lies past it (:func:`_beyond_the_edge`)."""
    q = float(grid[k])
    if 0 < k < len(grid) - 1:
        c0, c1, c2 = cost[k - 1], cost[k], cost[k + 1]
        den = c0 - 2 * c1 + c2
        if den > 0:
            q += 0.5 * (c0 - c2) / den * float(grid[1] - grid[0])
        return q
    return _beyond_the_edge(q, k, used)


def _good_fits(cost: NDArray[np.float64]) -> list[int]:
    """The table indices of ``cost``'s (chi-square over the travel) local minima, an end of
    the table included, within ``AMBIGUOUS_CHI2`` of the best: one where the distances
    fix the joint, two where a folded pair's both fits lie inside the travel (the joint
    within the fold's mirror of an end)."""
    n = len(cost)
    inner = np.flatnonzero((cost[1:-1] < cost[:-2]) & (cost[1:-1] <= cost[2:])) + 1
    # An end is a minimum where the cost falls towards it (the first index of a flat
    # stretch, as argmin picks it).
    ends = [i for i, down in ((0, cost[0] <= cost[1]), (n - 1, cost[-1] < cost[-2])) if down]
    best = float(cost.min())
    return sorted(int(i) for i in [*inner, *ends] if cost[i] <= best + AMBIGUOUS_CHI2)


def _fits(residual_mm: float, var_mm2: float, floor_mm: float) -> bool:
    return abs(residual_mm) <= max(floor_mm, 5.0 * math.sqrt(var_mm2))


def _pair_dependence(markers: MarkerModel) -> dict[tuple[str, str], set[str]]:
    """For every marker pair, the joints its distance depends on (numerically, on random
    configurations of the model): a pair that depends on one joint only measures it."""
    rng = np.random.default_rng(0)  # fixed: the test points only need to be generic
    joints = markers.joint_names()
    ranges = {j: markers.joint_range(j) for j in joints}
    names = markers.names
    pairs = list(itertools.combinations(names, 2))
    dep: dict[tuple[str, str], set[str]] = {p: set() for p in pairs}
    eps = 1e-4
    for _ in range(6):
        base = {j: float(rng.uniform(lo * 0.8, hi * 0.8)) for j, (lo, hi) in ranges.items()}
        c0 = markers.centres_m(base)
        for j in joints:
            c1 = markers.centres_m({**base, j: base[j] + eps})
            for a, b in pairs:
                d0 = np.linalg.norm(c0[a] - c0[b])
                d1 = np.linalg.norm(c1[a] - c1[b])
                if abs(d1 - d0) > 1e-9:
                    dep[(a, b)].add(j)
    return dep
