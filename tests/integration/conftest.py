"""Fixtures of the integration tests that run the benches."""

from __future__ import annotations

from pathlib import Path

import pytest

from needled import config
from needled.bench import simrun


@pytest.fixture
def no_squaring(monkeypatch: pytest.MonkeyPatch) -> None:
    """The shipped config without squaring the coupled pairs (10-20 s a calibration, tested
    in test_squaring.py and by the calibration bench): for the benches of what follows a
    calibration (planning, CPU, positioning)."""
    shipped = simrun.bench_config

    def bench_config(seed: int, journal_dir: Path) -> config.Config:
        cfg = shipped(seed, journal_dir)
        proc = cfg.procedure.model_copy(update={"square_overdrive_steps": 0})
        return cfg.model_copy(update={"procedure": proc})

    monkeypatch.setattr(simrun, "bench_config", bench_config)
