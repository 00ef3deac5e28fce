"""The 95 % tip-error bound against distributions whose 95th percentiles are known."""

from __future__ import annotations

import math

import pytest

from needled.procedure.tip_bound import TipErrorSources, tip_error_bound_mm


def _bound(clearance: float, hand: float, model: float, lever: float = 0.0) -> float:
    return tip_error_bound_mm(0.0, 40.0, 40.0 * lever, TipErrorSources(clearance, hand, model))


def test_each_source_alone_gives_its_own_95th_percentile() -> None:
    assert _bound(0.0, 0.0, 0.0) == 0.0
    # Along the needle, |N(0, s)|: 1.96 s.
    assert _bound(0.0, 0.5, 0.0) == pytest.approx(1.96 * 0.5, rel=0.03)
    # The model's error in 3-D, |N(0, s I)|: sqrt(chi2_3(0.95)) s = 2.795 s.
    assert _bound(0.0, 0.0, 0.5) == pytest.approx(math.sqrt(7.815) * 0.5, rel=0.03)
    # The tip at the bottom guide (no lever): uniform over the hole, radius c sqrt(0.95).
    assert _bound(0.25, 0.0, 0.0) == pytest.approx(0.25 * math.sqrt(0.95), rel=0.02)


def test_the_lever_and_the_prediction_widen_it() -> None:
    near = _bound(0.25, 0.2, 0.0, lever=0.5)
    far = _bound(0.25, 0.2, 0.0, lever=2.0)
    assert _bound(0.25, 0.2, 0.0) < near < far
    # Both guides' play at most: c (1 + 2 lever) across, a hair more with the hand.
    assert far < 0.25 * (1 + 2 * 2.0) + 3 * 0.2
    sources = TipErrorSources(0.25, 0.2, 0.8)
    assert tip_error_bound_mm(0.3, 40.0, 60.0, sources) == pytest.approx(
        0.3 + tip_error_bound_mm(0.0, 40.0, 60.0, sources)
    )
    with pytest.raises(ValueError, match="apart"):
        tip_error_bound_mm(0.0, 0.0, 10.0, sources)


def test_an_unidentified_robot_states_its_larger_model_error() -> None:
    """Until identification, the model is the URDF as given: the bound counts that model's
    error, and says so, instead of an identified robot's."""
    from typing import Any, cast

    from needled.procedure.insert import BOUND_INCLUDES, UNIDENTIFIED_MODEL, Insertion

    identified = False
    sources = TipErrorSources(0.25, 0.2, 0.8)
    none = cast(Any, None)  # the machine, journal and needle are not needed here
    ins = Insertion(none, none, none, sources, None, None, 1.5, lambda: identified)
    assert ins.sources() == TipErrorSources(0.25, 0.2, 1.5)
    assert ins.bound_includes()[-1] == UNIDENTIFIED_MODEL
    unidentified_bound = tip_error_bound_mm(0.0, 40.0, 60.0, ins.sources())
    identified = True
    assert ins.sources() == sources and ins.bound_includes() == BOUND_INCLUDES
    assert tip_error_bound_mm(0.0, 40.0, 60.0, ins.sources()) < unidentified_bound - 1.0
