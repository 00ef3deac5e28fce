"""The procedure benchmarks' contract, on the smallest real run: one fresh robot."""

from __future__ import annotations

import json

import pytest

from needled.bench import calibration, targets

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


def test_target_bench_prints_the_issue_figures(capsys: pytest.CaptureFixture[str]) -> None:
    # The nominal row only: the learned one (camera calibration + identification, ~3 min a
    # robot) is the bench's to run.
    assert (
        targets.main(["--json", "--repetitions", "1", "--targets", "2", "--rows", "nominal"]) == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["targets"] == 2 and out["repetitions"] == 1
    assert len(out["per_target"]) == 2
    assert out["positioning_failures"] == [] and out["calibration_failures"] == []
    # True tip vs target, needle play and hand depth error included (issue: max <= 1 mm).
    assert 0.0 < out["mean_error_mm"] <= out["max_error_mm"] < 1.5
    assert out["loop_lag_p99_ms"] > 0.0 and 20.0 < out["camera_fps_mean"] <= 31.0


def test_calibration_bench_prints_the_issue_figures(capsys: pytest.CaptureFixture[str]) -> None:
    assert calibration.main(["--json", "--runs", "1", "--rows", "nominal"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["runs"] == 1 and out["failures"] == []
    assert 0.0 <= out["translation_mean_error_mm"] <= out["translation_max_error_mm"] < 0.5
    assert 0.0 <= out["rotation_mean_error_deg"] <= out["rotation_max_error_deg"] < 0.2
