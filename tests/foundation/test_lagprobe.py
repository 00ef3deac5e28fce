"""The loop-lag probe's figures: the latest sample for the monitor, the window's percentiles
(linear interpolation, as numpy's default) and the max since start for /status."""

from __future__ import annotations

from needled.lagprobe import LoopLagProbe


def test_the_probe_reports_its_last_sample_percentiles_and_max() -> None:
    probe = LoopLagProbe(interval_ms=10, window=100)
    assert probe.last_ms == 0.0
    assert probe.snapshot() == {"last_ms": 0.0, "p50_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0}
    probe.record(500.0)  # pushed out of the window below, kept as the max
    for ms in range(1, 101):
        probe.record(float(ms))
    assert probe.last_ms == 100.0 and probe.count == 101
    assert probe.snapshot() == {"last_ms": 100.0, "p50_ms": 50.5, "p99_ms": 99.01, "max_ms": 500.0}
