"""Calibration squares each coupled pair in its end stop: judged by the simulator's true racks
(the two motors of a pair power up 2-3 steps apart and skew their carriage)."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
import pytest_asyncio

from needled.bench import simrun
from needled.daemon import Daemon

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


@pytest_asyncio.fixture
async def daemon(tmp_path: Path) -> AsyncIterator[Daemon]:
    d = Daemon(simrun.bench_config(33, tmp_path))  # the shipped config: squaring on
    await d.start()
    try:
        yield d
    finally:
        await d.stop()


async def _motors(d: Daemon) -> dict[int, list[tuple[int, int]]]:
    """Per channel, each motor's (true rack step, steps it has lost so far)."""
    assert d.sim is not None and d.sim.client is not None
    out: dict[int, list[tuple[int, int]]] = {}
    for m in (await d.sim.client.truth())["motors"]:
        out.setdefault(int(m["channel"]), []).append((int(m["rack_steps"]), int(m["lost_steps"])))
    return out


@pytest.mark.asyncio
async def test_calibration_leaves_every_coupled_pair_square(daemon: Daemon) -> None:
    d = daemon
    assert d.cfg.procedure.square_overdrive_steps > 0
    before = await _motors(d)
    pairs = [c for c, motors in before.items() if len(motors) == 2]
    assert pairs, "the shipped robot has coupled pairs"
    # The simulator powers each pair up apart (what squaring is for).
    assert all(before[c][0][0] != before[c][1][0] for c in pairs), before
    samples = []

    async def sample() -> None:
        while True:
            samples.append(await _motors(d))
            await asyncio.sleep(0.05)

    sampler = asyncio.get_running_loop().create_task(sample())
    try:
        await simrun.calibrate(d)
    finally:
        sampler.cancel()
    after = await _motors(d)
    for c in pairs:
        # Square in the stop: both racks on one step, at a travel end.
        lo, hi = d.service.controller.steps.channel_limits_steps[c]
        square = [s for s in samples if s[c][0][0] == s[c][1][0] and not lo <= s[c][0][0] <= hi]
        assert square, f"channel {c}: never square in an end stop ({before[c]} -> {after[c]})"
        # From there on they part only by what a motor lost on its own (the motors lose a
        # step now and then, 0.2 % of steps at this rate).
        (_a0, la0), (_b0, lb0) = square[-1][c]
        (a1, la1), (b1, lb1) = after[c]
        assert abs(a1 - b1) <= (la1 - la0) + (lb1 - lb0), (square[-1][c], after[c])
    # And the zeros found after it hold the joints where the simulator has them.
    errors = await simrun.calibration_errors(d)
    for c in pairs:
        assert abs(errors[d.service.controller.steps.channels[c].joint]) < 2e-3
    # Calibrated again from READY: the travel limits the MCU holds then are released for
    # the end stops (they were refused: OUT_OF_RANGE), and the position is not trusted
    # from the first step into a stop.
    await simrun.calibrate(d)
    assert d.service.calibration is not None and d.service.controller.calibrated
