"""CLI entry points: workspace summary/PNG and the IK benchmark's JSON contract."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from needled.bench import ik as bench_ik
from needled.kinematics import workspace


def test_workspace_json_and_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "ws.png"
    rc = workspace.main(["--depths-mm", "0,40", "--samples", "1500", "--png", str(png), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    d0, d40 = out["depths"]
    assert d0["depth_mm"] == 0 and d40["depth_mm"] == 40
    # Deeper insertion reaches further (the thesis saw the same), and the hull is consistent.
    assert d40["x_extent_mm"] > d0["x_extent_mm"] and d40["hull_area_cm2"] > d0["hull_area_cm2"]
    assert d0["hull_area_cm2"] * 100 <= d0["x_extent_mm"] * d0["y_extent_mm"]
    assert 0 < d0["reachable"] <= 1500
    assert png.stat().st_size > 10_000


def test_workspace_beyond_max_insertion_is_empty(capsys: pytest.CaptureFixture[str]) -> None:
    assert workspace.main(["--depths-mm", "80", "--samples", "200", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["depths"][0]["reachable"] == 0


def test_bench_ik_json_contract(capsys: pytest.CaptureFixture[str]) -> None:
    rc = bench_ik.main(
        [
            "--requests",
            "150",
            "--step-requests",
            "10",
            "--cross-check",
            "6",
            "--trac-ik-requests",
            "40",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["requests"] == 150
    assert out["ours"]["success_rate"] == 1.0
    assert out["ours"]["max_line_error_mm"] <= 1e-6
    assert out["baseline"]["success_rate"] > 0.9
    assert set(out["step_aware"]) >= {
        "target_only_p95_tip_error_mm",
        "naive_rounding_p95_tip_error_mm",
    }
    assert out["speedup_median"] > 1.0
    trac = out["trac_ik"]
    assert trac["ours_same_requests"]["requests"] == 40
    assert trac["ours_same_requests"]["success_rate"] == 1.0
    assert {"speed", "distance", "settings"} <= set(trac)
    assert set(out["speedup_vs_trac_ik"]) == {"median", "p99"}
    cc = out["cross_check"]
    assert cc["ours_reachable_failing_independent_fk"] == 0
    assert cc["numeric_solved_where_ours_refused"] == 0
