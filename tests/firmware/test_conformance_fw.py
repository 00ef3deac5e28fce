"""The protocol conformance suite against the real firmware: the AVR build in simavr
(throttled to wall clock, USART0 on a pty) and the portable core's host build."""

from __future__ import annotations

import functools

import pytest

from needled.sim.conformance import SCENARIOS, run_scenario
from needled.sim.targets import ProcessTarget, build_firmware

pytestmark = pytest.mark.firmware


@functools.cache
def _built(kind: str) -> str | None:
    return build_firmware(kind)


@pytest.mark.asyncio
@pytest.mark.parametrize("kind", ["simavr", "host"])
@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
async def test_conformance_firmware(kind: str, scenario: str) -> None:
    why = _built(kind)
    if why is not None:
        pytest.skip(f"{kind} firmware target unavailable: {why}")
    await run_scenario(scenario, ProcessTarget(kind))
