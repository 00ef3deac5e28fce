"""The simulated MCU's host watchdog judges the host, not the simulator's own scheduling."""

from __future__ import annotations

import asyncio
import os
import threading
import time

import pytest

from needled import realtime
from needled.motion import protocol as proto
from needled.motion import protocol_table as T

from .helpers import sim_mcu


class _Host(threading.Thread):
    """A host on the pty's far side, in a thread of its own: IDENTIFY, then a HEARTBEAT every
    100 ms (as the link sends them) until ``quiet`` is set, whatever the simulator's loop does."""

    def __init__(self, port: str) -> None:
        super().__init__(daemon=True)
        self.fd = os.open(port, os.O_RDWR | os.O_NOCTTY)
        self.quiet = threading.Event()
        self.done = threading.Event()

    def run(self) -> None:
        os.write(self.fd, proto.encode("IDENTIFY", 0, host_protocol_version=T.PROTOCOL_VERSION)[0])
        beat = proto.encode("HEARTBEAT", 0)[0]
        while not self.done.is_set():
            if not self.quiet.is_set():
                os.write(self.fd, beat)
            time.sleep(0.1)
        os.close(self.fd)


@pytest.mark.asyncio
async def test_a_stalled_simulator_does_not_fault_a_host_that_kept_beating() -> None:
    mcu = sim_mcu()
    await mcu.start(pty=True)
    assert mcu.port_path is not None
    host = _Host(mcu.port_path)
    host.start()
    try:
        async with asyncio.timeout(3):
            while not mcu.logic.identified:  # noqa: ASYNC110 - the firmware's own flag
                await asyncio.sleep(0.01)
        # The simulator's process does not run for 700 ms (its loop blocked, as a starved
        # process is): the heartbeats wait in the pty meanwhile.
        time.sleep(0.7)  # noqa: ASYNC251 - the stall is what is tested
        await asyncio.sleep(0.3)
        assert not mcu.logic.faults & T.FAULTS["WATCHDOG"]
        # The watchdog still watches the host: silent for 700 ms, it faults.
        host.quiet.set()
        await asyncio.sleep(0.7)
        assert mcu.logic.faults & T.FAULTS["WATCHDOG"]
    finally:
        host.done.set()
        host.join(2)
        await mcu.stop()


@pytest.mark.asyncio
async def test_a_stall_says_where_the_clock_s_time_went() -> None:
    """A late tick's anatomy, from the kernel's own accounting: blocked (the loop's thread
    slept in a call, as an fsync holds it) is told apart from running (its own work)."""
    mcu = sim_mcu()
    await mcu.start(pty=False)
    try:
        await asyncio.sleep(0.05)
        assert mcu.worst_stall is None and mcu.clock_stalls == 0
        time.sleep(0.3)  # noqa: ASYNC251 - a blocking call on the clock's loop is the case
        await asyncio.sleep(0.05)
        blocked = mcu.worst_stall
        assert blocked is not None and mcu.clock_stalls == 1
        assert blocked.wall_ms >= 300.0 and blocked.blocked_ms >= 250.0, blocked
        assert blocked.ran_ms < 50.0, blocked
        # Busy in its own work for longer: the worst stall is now one that ran.
        stolen0_ms = realtime.stolen_ms()
        until = time.monotonic() + 0.45
        while time.monotonic() < until:  # the loop's own work (a tick that ran late)
            pass
        await asyncio.sleep(0.05)
        busy = mcu.worst_stall
        # What the hypervisor took meanwhile reads as blocked (CI: ran 341 of 450 ms, waited
        # 0.1): allowed for, it is not the loop's sleep. A tick (10 ms) of rounding beside.
        stolen_ms = realtime.stolen_ms() - stolen0_ms + 10.0
        assert busy is not None and mcu.clock_stalls == 2
        assert busy.wall_ms >= 450.0, busy
        assert busy.ran_ms + busy.runnable_ms >= 400.0 - stolen_ms, (busy, stolen_ms)
        assert busy.blocked_ms < 50.0 + stolen_ms, (busy, stolen_ms)
        assert "ran " in busy.describe() and "blocked" in busy.describe()
    finally:
        await mcu.stop()
