"""bench identify's robot-frame score: one rigid motion per robot is taken out, nothing else."""

from __future__ import annotations

import numpy as np

from needled.bench.identify import _aligned_errors


def test_a_rigid_motion_is_taken_out_and_a_deformation_is_not() -> None:
    rng = np.random.default_rng(5)
    true_mm = rng.uniform(-100, 100, (60, 3)) + np.array([0.0, 0.0, 450.0])
    angle = np.radians(0.3)
    rot = np.array(
        [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    )
    moved = true_mm @ rot.T + np.array([0.2, -0.1, 0.05])
    assert np.linalg.norm(moved - true_mm, axis=1).mean() > 0.2
    assert _aligned_errors(moved, true_mm).max() < 1e-9
    # One marker 0.5 mm off its body: still seen (the motion cannot absorb it).
    bent = moved.copy()
    bent[:10] += np.array([0.5, 0.0, 0.0])
    err = _aligned_errors(bent, true_mm)
    assert err[:10].mean() > 0.3, err[:10]
    # A scale error (a wrong length reference) is not a rigid motion either.
    assert _aligned_errors(true_mm * 1.001, true_mm).max() > 0.1
