"""The simulated MCU's firmware rules (Python) against the firmware core itself (C), byte for
byte: the same scripted sessions through both, every transmitted byte and valve change."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from needled.motion import protocol_table as T
from needled.sim import differential as D
from needled.sim.targets import build_firmware

pytestmark = pytest.mark.firmware


@functools.cache
def _built() -> str | None:
    return build_firmware("host")


@pytest.fixture
def script_host() -> None:
    why = _built()
    if why is not None:
        pytest.skip(f"host firmware build unavailable: {why}")


@pytest.mark.parametrize("seed", range(12))
def test_the_python_port_answers_exactly_as_the_firmware(script_host: None, seed: int) -> None:
    steps = D.draw_session(np.random.default_rng(seed))
    ours, firmware = D.run_python(steps), D.run_c(steps)
    assert D.first_difference(ours, firmware, steps) is None
    # The session exercised the firmware: frames went out and valves moved.
    assert sum(len(tx) for _, tx in firmware) > 10_000
    assert sum(len(v) for v, _ in firmware) > 50


def test_a_port_that_drifts_is_caught(script_host: None, monkeypatch: pytest.MonkeyPatch) -> None:
    """The comparison can fail: one constant off by a millisecond in the port shows."""
    steps = D.draw_session(np.random.default_rng(99))
    firmware = D.run_c(steps)
    monkeypatch.setattr(T, "REPORT_PERIOD_MS", T.REPORT_PERIOD_MS + 1)
    assert D.first_difference(D.run_python(steps), firmware, steps) is not None
