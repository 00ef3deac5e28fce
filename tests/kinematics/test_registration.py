"""Rigid registration against known transforms with noise; degenerate fiducials refused."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from needled.kinematics.registration import (
    DegenerateFiducials,
    expected_fre,
    predicted_tre,
    register_rigid,
)


def _truth(seed: int):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    r = Rotation.random(random_state=seed).as_matrix()
    t = rng.uniform(-100, 100, 3)
    p = rng.uniform(-60, 60, (7, 3))
    return rng, r, t, p, p @ r.T + t


def test_exact_transform_recovered() -> None:
    _, r, t, p, q = _truth(1)
    reg = register_rigid(p, q)
    np.testing.assert_allclose(reg.rotation, r, atol=1e-12)
    np.testing.assert_allclose(reg.translation, t, atol=1e-10)
    assert reg.fre < 1e-10
    np.testing.assert_allclose(reg.apply(p), q, atol=1e-10)
    assert reg.T_dst_src.shape == (4, 4)


def test_fre_and_tre_match_theory_with_noise() -> None:
    rng, r, t, p, q = _truth(2)
    fle = 0.8  # mm RMS (3-D)
    target = np.array([90.0, -40.0, 20.0])
    fre2, tre2 = [], []
    for _ in range(2000):
        noisy = q + rng.normal(0.0, fle / np.sqrt(3), q.shape)
        reg = register_rigid(p, noisy)
        fre2.append(reg.fre**2)
        tre2.append(np.sum((reg.apply(target) - (r @ target + t)) ** 2))
    fre = np.sqrt(np.mean(fre2))
    assert fre == pytest.approx(expected_fre(7, fle), rel=0.10)
    assert np.sqrt(np.mean(tre2)) == pytest.approx(predicted_tre(p, target, fle), rel=0.10)


def test_reflection_is_never_returned() -> None:
    _, _, _, p, _ = _truth(3)
    mirrored = p * np.array([1.0, 1.0, -1.0])
    reg = register_rigid(p, mirrored)
    assert np.linalg.det(reg.rotation) == pytest.approx(1.0)
    assert reg.fre > 1.0  # a mirror cannot be fitted by a rotation


def test_degenerate_fiducials_refused() -> None:
    p = np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0]])
    with pytest.raises(DegenerateFiducials, match="collinear"):
        register_rigid(p, p)
    d = np.array([[0.0, 0, 0], [0, 0, 0], [5, 5, 0], [1, 9, 3]])
    with pytest.raises(DegenerateFiducials, match="duplicates"):
        register_rigid(d, d + 1)
    with pytest.raises(DegenerateFiducials, match="at least 3"):
        register_rigid(p[:2], p[:2])
