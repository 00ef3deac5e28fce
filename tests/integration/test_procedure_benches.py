"""The procedure benchmarks' contract, on the smallest real run: one fresh robot."""

from __future__ import annotations

import json

import numpy as np
import pytest

from needled.bench import calibration, targets

from .bench_output import what_went_wrong

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


def test_target_bench_prints_the_issue_figures(
    no_squaring: None, capsys: pytest.CaptureFixture[str]
) -> None:
    # The nominal row only: the learned one (camera calibration + identification, ~3 min a
    # robot) is the bench's to run. Its calibration without squaring (the calibration
    # bench's test below runs the shipped one).
    rc = targets.main(["--json", "--repetitions", "1", "--targets", "1", "--rows", "nominal"])
    out = json.loads(capsys.readouterr().out)
    # The bench's own failures (each with its cause) are the message: what the rerun
    # policy reads (a freshness fault is rerun once), and what a red run shows first.
    assert rc == 0, what_went_wrong(out)
    assert out["targets"] == 1 and out["repetitions"] == 1
    assert len(out["per_target"]) == 1
    failed = out["positioning_failures"] + out["calibration_failures"] + out["faults"]
    # Which of the two stalled, when a watchdog tripped: the simulator or the daemon.
    late = f"sim MCU clock gap max {out['sim_mcu_clock_gap_max_ms']} ms, loop lag p99 " + (
        f"{out['loop_lag_p99_ms']} ms"
    )
    assert out["positioning_failures"] == [] and out["calibration_failures"] == [], (failed, late)
    # True tip vs target on an as-built robot taken as its URDF (the nominal row): the
    # model's own error is in it, a few millimetres (the learned row is the bench's figure);
    # this bounds gross failures (a wrong frame, a mirrored target: tens of mm).
    assert out["row"] == "nominal" and set(out["rows"]) == {"nominal"}
    assert 0.0 < out["mean_error_mm"] <= out["max_error_mm"] < 5.0
    # The model's share: the tip a needle without play would reach on the line the robot
    # truly holds. The rest is the needle's play in the holes and the hand's depth error
    # (under a millimetre at these levers), so the two differ by less than that.
    model_mm = out["rows"]["nominal"]["model_line_mean_tip_error_mm"]
    assert 0.0 < model_mm < 5.0 and abs(out["mean_error_mm"] - model_mm) < 1.2
    # Where the model puts the guide holes, true minus model, per robot: one insertion, so
    # its mean is its offset (the URDF's error there: millimetres at most) and no spread.
    (guides,) = out["rows"]["nominal"]["guide_error_mm"]
    assert guides["insertions"] == 1
    for g in ("top", "bottom"):
        assert (
            0.0 < np.linalg.norm(guides[g]["mean_mm"]) < 5.0 and guides[g]["spread_rms_mm"] == 0.0
        )
    # The guidance's stated bound is reported beside the truth (its coverage is a figure).
    assert 0.0 <= out["within_stated_bound_fraction"] <= 1.0
    assert out["rows"]["nominal"]["stated_bound_95_mm_mean"] > 0.0
    assert out["positioning_s"]["p50"] > 0.0
    # The needle-hub marker measured the hand's depth live: at the clinician's confirmation,
    # within a millimetre of the true depth along the real needle (the hub's glued place,
    # unknown to the daemon, is in it).
    depth = out["depth"]
    assert depth["measured"] == depth["of"] == 1, depth
    assert depth["max_abs_error_mm"] < 1.0, depth
    # The camera's rate as the daemon processed it: up to the configured 30 fps, less where
    # the renderer was starved (19.3 fps in a full suite on a slow day), so only its range.
    assert out["loop_lag_p99_ms"] > 0.0 and 0.0 < out["camera_fps_mean"] <= 31.0
    # The simulated MCU's clock ran (ticks every 2 ms), and how late it ever ran is said.
    assert out["sim_mcu_clock_gap_max_ms"] >= 2.0


def test_calibration_bench_prints_the_issue_figures(capsys: pytest.CaptureFixture[str]) -> None:
    rc = calibration.main(["--json", "--runs", "1", "--rows", "nominal"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0, what_went_wrong(out)
    assert out["runs"] == 1 and out["failures"] == []
    # The as-built robot taken as its URDF: its markers' and links' errors are in the zeros
    # (a millimetre or two); gross failures (a step count off by tens) are not.
    assert 0.0 <= out["translation_mean_error_mm"] <= out["translation_max_error_mm"] < 5.0
    assert 0.0 <= out["rotation_mean_error_deg"] <= out["rotation_max_error_deg"] < 2.0
    assert out["error_model"]["sim_build"]["enabled"] is True
