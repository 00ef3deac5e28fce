"""The AVR hardware watchdog: a hung firmware is reset and says so (simavr)."""

from __future__ import annotations

import asyncio

import pytest

from needled.motion import protocol_table as T
from needled.sim.conformance import RawClient
from needled.sim.targets import FIRMWARE_DIR, ProcessTarget, build_firmware

pytestmark = pytest.mark.firmware


@pytest.mark.asyncio
async def test_hung_firmware_is_reset_by_the_hardware_watchdog() -> None:
    why = build_firmware("simavr")
    if why is not None:
        pytest.skip(f"simavr firmware unavailable: {why}")
    make = await asyncio.create_subprocess_exec(
        "make", "-C", str(FIRMWARE_DIR), "wdt-test", stdout=asyncio.subprocess.DEVNULL
    )
    assert await make.wait() == 0
    target = ProcessTarget("simavr", FIRMWARE_DIR / "build" / "wdt_test.elf")
    await target.start()
    client = RawClient(target.port_path)
    try:
        await client.open()
        # The test build hangs 300 ms after boot; 120 ms later the watchdog resets it.
        first = await client.state_where(lambda m: True)
        up, boot = first["uptime_ms"], first["boot_id"]
        while True:
            st = await client.state_where(lambda m: True, 2.0)
            if st["boot_id"] != boot:
                break  # reset: the EEPROM boot counter moved on
            up = st["uptime_ms"]
        assert st["boot_id"] == (boot + 1) & 0xFFFF and st["uptime_ms"] < up
        assert 300 - 20 <= up < 300, "the last report came just before the hang"
        reply = await client.identify()
        assert reply["reset_cause"] & T.RESET_CAUSES["WATCHDOG"]
        assert reply["boot_id"] == st["boot_id"]
        await asyncio.sleep(0.5)  # and it runs on normally after the reset
        st2 = await client.fresh_state()
        assert st2["uptime_ms"] > st["uptime_ms"] + 300
    finally:
        await client.close()
        await target.stop()
