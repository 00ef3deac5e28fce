"""Rigid point-based registration (e.g. scanner or tracker → robot frame).

Least-squares rotation and translation from ≥ 3 point pairs by SVD (Arun 1987 / Umeyama
1991 without scale), with the reflection correction so the result is always a proper
rotation. Error figures follow Fitzpatrick, West & Maurer (1998), "Predicting error in
rigid-body point-based registration", IEEE TMI 17(5):

- FRE (fiducial registration error): RMS residual of the fitted fiducials;
- expected FRE² ≈ (1 − 2/N) FLE²;
- predicted TRE²(r) ≈ FLE²/N · (1 + 1/3 · Σ_k d_k² / f_k²), with d_k the target's distance
  from principal axis k of the fiducial configuration and f_k the RMS distance of the
  fiducials from that axis.

FLE here is the RMS 3-D fiducial localisation error. Units are whatever the inputs use
(mm in needled); ``T_dst_src`` maps source points into the destination frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class DegenerateFiducials(ValueError):
    """Fewer than 3 distinct, non-collinear fiducials: no unique rigid transform."""


@dataclass(frozen=True)
class Registration:
    """Fitted ``dst ≈ R @ src + t`` with its residual figures."""

    rotation: np.ndarray  # 3x3 proper rotation
    translation: np.ndarray  # 3
    fre: float  # RMS residual, input units
    residuals: np.ndarray  # per-fiducial residual distances
    src_points: np.ndarray  # fiducials in the source frame (for TRE prediction)

    @property
    def T_dst_src(self) -> np.ndarray:
        """4x4 homogeneous transform."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map source-frame points (N×3 or 3) into the destination frame."""
        p = np.asarray(points, dtype=float)
        return p @ self.rotation.T + self.translation

    def predicted_tre(self, target_src: np.ndarray, fle: float) -> float:
        """Expected RMS TRE at ``target_src`` (source frame) for RMS FLE ``fle``."""
        return predicted_tre(self.src_points, np.asarray(target_src, dtype=float), fle)


def _check(src: np.ndarray, dst: np.ndarray, min_separation: float, collinear_tol: float) -> None:
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"need two N×3 arrays of the same shape, got {src.shape}, {dst.shape}")
    n = src.shape[0]
    if n < 3:
        raise DegenerateFiducials(f"need at least 3 fiducial pairs, got {n}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise ValueError("fiducials contain NaN or infinity")
    for name, p in (("source", src), ("destination", dst)):
        d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
        d[np.diag_indices(n)] = np.inf
        i, j = np.unravel_index(np.argmin(d), d.shape)
        if d[i, j] < min_separation:
            raise DegenerateFiducials(
                f"{name} fiducials {i} and {j} are duplicates ({d[i, j]:.3g} apart)"
            )
        s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
        if s[1] <= collinear_tol * s[0]:
            raise DegenerateFiducials(
                f"{name} fiducials are collinear (spread ratio {s[1] / s[0]:.2e}): rotation "
                "about their line is undetermined"
            )


def register_rigid(
    src: np.ndarray,
    dst: np.ndarray,
    min_separation: float = 1e-6,
    collinear_tol: float = 1e-3,
) -> Registration:
    """Best rigid transform with ``dst ≈ R src + t`` (SVD, reflection-safe)."""
    p = np.asarray(src, dtype=float)
    q = np.asarray(dst, dtype=float)
    _check(p, q, min_separation, collinear_tol)
    cp, cq = p.mean(axis=0), q.mean(axis=0)
    h = (p - cp).T @ (q - cq)
    u, _, vt = np.linalg.svd(h)
    # Force det(R) = +1: flip the axis of the smallest singular value if SVD gave a mirror.
    s = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(vt.T @ u.T))) or 1.0])
    r = vt.T @ s @ u.T
    t = cq - r @ cp
    res = np.linalg.norm(p @ r.T + t - q, axis=1)
    return Registration(r, t, float(math.sqrt(np.mean(res**2))), res, p.copy())


def expected_fre(n: int, fle: float) -> float:
    """Expected RMS FRE for ``n`` fiducials and RMS FLE ``fle`` (Fitzpatrick 1998)."""
    return fle * math.sqrt(max(0.0, 1.0 - 2.0 / n))


def predicted_tre(fiducials: np.ndarray, target: np.ndarray, fle: float) -> float:
    """RMS TRE at ``target`` (same frame as ``fiducials``) for RMS FLE ``fle``."""
    f = np.asarray(fiducials, dtype=float)
    n = f.shape[0]
    c = f.mean(axis=0)
    x = f - c
    _, _, vt = np.linalg.svd(x)
    r = target - c
    ratio = 0.0
    for k in range(3):
        axis = vt[k]
        # Distances from principal axis k: the component orthogonal to it.
        d2 = float(r @ r - (r @ axis) ** 2)
        f2 = float(np.mean(np.sum(x * x, axis=1) - (x @ axis) ** 2))
        ratio += d2 / f2
    return fle * math.sqrt((1.0 + ratio / 3.0) / n)
