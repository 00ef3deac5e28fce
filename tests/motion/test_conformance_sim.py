"""The protocol conformance suite against the simulated MCU (over a real pty)."""

from __future__ import annotations

import pytest

from needled.sim.conformance import SCENARIOS, run_scenario
from needled.sim.targets import SimTarget


@pytest.mark.asyncio
@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
async def test_conformance_sim_mcu(scenario: str) -> None:
    await run_scenario(scenario, SimTarget(seed=3))
