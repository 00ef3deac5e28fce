from __future__ import annotations

import numpy as np

from needled.sim.needle import SimNeedle, SimNeedleConfig

TOP = np.array([0.0, 0.0, 0.100])
BOTTOM = np.array([0.0, 0.0, 0.020])


def test_no_play_no_depth_error_is_exact() -> None:
    needle = SimNeedle(
        SimNeedleConfig(clearance_mm_per_guide=0, insertion_depth_error_std_mm=0),
        np.random.default_rng(1),
    )
    tip = needle.insert(TOP, BOTTOM, 0.140)
    assert np.allclose(tip, [0.0, 0.0, -0.040], atol=1e-12)


def test_play_stays_within_the_geometric_bound_and_is_not_degenerate() -> None:
    cfg = SimNeedleConfig(clearance_mm_per_guide=0.25, insertion_depth_error_std_mm=0.0)
    needle = SimNeedle(cfg, np.random.default_rng(7))
    tips = np.array([needle.insert(TOP, BOTTOM, 0.140) for _ in range(2000)])
    lateral_mm = np.linalg.norm(tips[:, :2], axis=1) * 1e3
    # Worst case: bottom offset 0.25 plus the lever of the two offsets (60 mm below the
    # bottom guide, guides 80 mm apart): 0.25 + 0.5 * 60 / 80 = 0.625 mm.
    assert lateral_mm.max() <= 0.625 + 1e-9
    assert 0.15 < lateral_mm.mean() < 0.45
    # A tilt of at most 0.5 / 80 rad shortens the vertical reach by < 3 um.
    assert np.allclose(tips[:, 2], -0.040, atol=5e-6)


def test_depth_error_is_along_the_needle_with_the_configured_spread() -> None:
    cfg = SimNeedleConfig(clearance_mm_per_guide=0.0, insertion_depth_error_std_mm=0.2)
    needle = SimNeedle(cfg, np.random.default_rng(3))
    z_mm = np.array([needle.insert(TOP, BOTTOM, 0.140)[2] for _ in range(4000)]) * 1e3
    assert abs(z_mm.mean() + 40.0) < 0.02
    assert 0.18 < z_mm.std() < 0.22
