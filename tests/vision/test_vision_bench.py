"""The tracker benchmark's contract (tiny run) and the shipped config tables."""

from __future__ import annotations

import itertools
import json
import tomllib
from pathlib import Path

from needled.bench import vision as bench
from needled.settings_base import Section
from needled.sim.settings import SimCameraConfig
from needled.vision.settings import VisionConfig

REPO = Path(__file__).resolve().parents[2]


def test_bench_prints_one_json_object(capsys) -> None:
    rc = bench.main(["--json", "--runs", "1", "--frames", "12", "--trackers", "roi_kalman,kcf"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    rows = {r["tracker"]: r for r in out["trackers"]}
    assert set(rows) == {"roi_kalman", "kcf"}
    for r in rows.values():
        for key in (
            "rms_mm",
            "rotation_rms_deg",
            "repeatability_mm",
            "failures",
            "median_frame_ms",
            "p99_frame_ms",
        ):
            assert key in r
        assert r["runs"] == 2 and r["median_frame_ms"] > 0
    assert rows["roi_kalman"]["failures"] == 0 and rows["roi_kalman"]["rms_mm"] < 0.5
    assert out["setup"]["frame_px"] == [1280, 720] and "speedup_vs_kcf" in out


def test_stepper_profile_steps_through_the_range() -> None:
    q = bench.stepper_profile(-0.035, 0.035, 112, 4.0)
    values = [q(t / 100) for t in range(401)]
    assert values[0] == -0.035 and abs(values[-1] - 0.035) < 1e-12
    assert all(b >= a for a, b in itertools.pairwise(values))  # never backwards


def test_config_toml_tables_are_the_defaults() -> None:
    data = tomllib.loads((REPO / "config.toml").read_text())
    assert VisionConfig.model_validate(data["vision"]) == VisionConfig()
    assert SimCameraConfig.model_validate(data["sim"]["camera"]) == SimCameraConfig()
    # Every field is written out (and so commented) in the shipped file.
    tables = [(VisionConfig, data["vision"]), (SimCameraConfig, data["sim"]["camera"])]
    while tables:
        model, table = tables.pop()
        for name, field in model.model_fields.items():
            assert name in table, f"{model.__name__}.{name} missing from config.toml"
            sub = field.annotation
            if isinstance(sub, type) and issubclass(sub, Section):
                tables.append((sub, table[name]))
