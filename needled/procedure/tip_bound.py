"""How far from the target the tip may truly end: a 95 % bound on the tip error, beside the
error the camera predicts.

The camera predicts the tip from the needle line it measured after the move: the line the
guides' centres hold. What it cannot see is counted here, from ``[procedure]``:

- play in the guides: the needle sits anywhere in each guide hole (``guide_clearance_mm``,
  radial), and the bottom guide's error is levered out to the tip by how far the tip lies
  below it against the guides' spacing;
- the hand: the depth the clinician pushes, along the needle (``hand_depth_sigma_mm``);
- the model: the robot's error at the tip that calibration leaves (``model_tip_sigma_mm``
  per axis).

The bound is the predicted error plus the 95th percentile of the length of their sum, drawn
(fixed seed) from those distributions: conservative, since the predicted error's direction
is not known.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

_SAMPLES = 20_000
_QUANTILE = 95.0


@dataclass(frozen=True)
class TipErrorSources:
    guide_clearance_mm: float
    hand_depth_sigma_mm: float
    model_tip_sigma_mm: float


@functools.lru_cache(maxsize=256)
def _unseen_q95_mm(sources: TipErrorSources, lever_milli: int) -> float:
    """95th percentile of the unseen error's length for a lever (tip below the bottom guide
    over the guides' spacing) given in thousandths, so nearby plans share a draw."""
    rng = np.random.default_rng(95)
    lever = lever_milli / 1000.0

    def in_hole() -> np.ndarray:  # uniform over the hole's disc, in the plane across the needle
        r = sources.guide_clearance_mm * np.sqrt(rng.random(_SAMPLES))
        a = rng.uniform(0.0, 2.0 * np.pi, _SAMPLES)
        return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)

    top, bottom = in_hole(), in_hole()
    across = bottom + (bottom - top) * lever
    along = rng.normal(0.0, sources.hand_depth_sigma_mm, _SAMPLES)
    error = np.column_stack([across, along])
    error += rng.normal(0.0, sources.model_tip_sigma_mm, (_SAMPLES, 3))
    return float(np.percentile(np.linalg.norm(error, axis=1), _QUANTILE))


def tip_error_bound_mm(
    predicted_mm: float, guide_spacing_mm: float, bottom_to_tip_mm: float, sources: TipErrorSources
) -> float:
    """The 95 % bound on the true tip error (mm)."""
    if guide_spacing_mm <= 0.0:
        raise ValueError("the guides must be apart")
    lever = max(bottom_to_tip_mm, 0.0) / guide_spacing_mm
    return predicted_mm + _unseen_q95_mm(sources, round(lever * 1000))
