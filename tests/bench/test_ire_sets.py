"""The IRE bench's plan generator draws what it says: rows that fit the top slider's travel,
polygons of every size, the same sets for the same seed."""

from __future__ import annotations

import pytest

from needled.bench.ire import PATTERNS, ROW_LENGTH_MM, random_sets


@pytest.mark.parametrize("seed", [5100, 1, 2, 3])
def test_every_row_lies_within_the_slider_travel(seed: int) -> None:
    sets = random_sets(seed, 200, rows=True)
    for s in sets:
        count, spacing = s["count"], s["spacing_mm"]
        x, y, z = s["centre_mm"]
        assert s["pattern"] == "row" and 2 <= count <= 4
        assert 15.0 <= spacing <= 20.0
        # both ends of the row along the carriages' travel (the robot's y)
        assert abs(y) + (count - 1) * spacing / 2.0 <= ROW_LENGTH_MM / 2.0 + 1e-9
        assert abs(x) <= 15.0 and -50.0 <= z <= -30.0
        assert s["orientation_deg"] == 0.0
    assert {s["count"] for s in sets} == {2, 3, 4}


def test_polygons_draw_every_size_and_the_seed_repeats() -> None:
    sets = random_sets(5100, 200, rows=False)
    assert {s["pattern"] for s in sets} == set(PATTERNS.values())
    assert all(10.0 <= s["spacing_mm"] <= 20.0 for s in sets)
    assert random_sets(5100, 10, rows=False) == sets[:10]
    assert random_sets(7, 10, rows=True) != random_sets(8, 10, rows=True)
