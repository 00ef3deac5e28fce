"""McuLink against the simulated MCU: handshake, retransmit, STOP pre-emption, faults."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from needled.motion import protocol as proto
from needled.motion import protocol_table as T
from needled.motion.link import CommandAborted, CommandRefused, LinkDown, McuLink
from needled.sim.faults import ByteFaults

from .helpers import FAST, memory_link, sim_mcu


@pytest.mark.asyncio
async def test_handshake_and_commands() -> None:
    mcu = sim_mcu()
    await mcu.start(pty=False)
    link = memory_link(mcu)
    await link.start()
    try:
        await link.wait_connected(2)
        assert link.identity is not None and link.identity["table_crc"] == T.TABLE_CRC
        ack = await link.command("SET_ZERO", channel=2, position_steps=9)
        st = await link.wait_state(lambda s: True, 1, after_seq=ack.seq)
        assert st.position_steps[2] == 9
        with pytest.raises(CommandRefused) as exc:
            await link.command("MOVE", channel=0, target_steps=999, rate_chz=100)
        assert exc.value.error == "OUT_OF_RANGE"
    finally:
        await link.stop()
        await mcu.stop()


@pytest.mark.asyncio
async def test_corruption_every_command_executed_exactly_once() -> None:
    mcu = sim_mcu()
    await mcu.start(pty=False)
    rng = np.random.default_rng(7)
    # 1 % of the bytes damaged each way (half dropped, half flipped), as in the bench.
    tx = ByteFaults(rng, drop_probability=0.005, corrupt_probability=0.005)
    rx = ByteFaults(rng, drop_probability=0.005, corrupt_probability=0.005)
    cfg = FAST.model_copy(update={"max_retransmits": 30, "state_timeout_ms": 500.0})
    link = memory_link(mcu, cfg, tx_filter=tx, rx_filter=rx)
    await link.start()
    try:
        await link.wait_connected(2)
        sent = []
        for i in range(300):
            fields = {"channel": i % 4, "position_steps": int(rng.integers(-300, 300))}
            await link.command("SET_ZERO", **fields)
            sent.append(fields)
        executed = [f for _, name, f in mcu.logic.executed if name == "SET_ZERO"]
        assert executed == sent, "each command ran once, in order, with the bytes sent"
        assert link.stats.retransmits > 0 and link.stats.parse_errors > 0
        assert link.stats.wrong_acks == 0
        assert tx.corrupted + tx.dropped > 0
    finally:
        await link.stop()
        await mcu.stop()


@pytest.mark.asyncio
async def test_stop_preempts_unanswered_command() -> None:
    mcu = sim_mcu()
    await mcu.start(pty=False)
    link = memory_link(mcu, FAST.model_copy(update={"ack_timeout_ms": 200.0}))
    await link.start()
    try:
        await link.wait_connected(2)
        mcu.rx_faults.drop_next(14)  # the MOVE frame vanishes on the wire
        move = asyncio.create_task(link.command("MOVE", channel=0, target_steps=5, rate_chz=800))
        await asyncio.sleep(0.02)
        ack = await link.stop_motion()
        assert ack.name == "ACK"
        with pytest.raises(CommandAborted):
            await move
        await asyncio.sleep(0.3)  # longer than a retransmit: none may follow
        names = [n for _, n, _ in mcu.logic.executed]
        assert names == ["STOP"], names
    finally:
        await link.stop()
        await mcu.stop()


@pytest.mark.asyncio
async def test_mcu_reset_is_reported_and_link_recovers() -> None:
    mcu = sim_mcu()
    await mcu.start(pty=False)
    link = memory_link(mcu)
    events: list[str] = []
    link.listeners.append(lambda e: events.append(f"{e.kind}: {e.reason}"))
    await link.start()
    try:
        await link.wait_connected(2)
        await asyncio.sleep(0.1)
        mcu.reset()
        await asyncio.sleep(0.3)
        assert any(e.startswith("mcu_reset") for e in events), events
        await link.wait_connected(2)
        assert link.session == 2 and link.stats.mcu_resets == 1, events
        await link.command("STOP", channel_mask=0xFF)
    finally:
        await link.stop()
        await mcu.stop()


@pytest.mark.asyncio
async def test_a_reset_while_the_link_was_down_is_told_by_the_boot_id() -> None:
    mcu = sim_mcu()
    await mcu.start(pty=False)
    link = memory_link(mcu)
    events: list[str] = []
    link.listeners.append(lambda e: events.append(f"{e.kind}: {e.reason}"))
    await link.start()
    try:
        await link.wait_connected(2)
        first = link.boot_id
        st = await link.wait_state(lambda s: True, 1)
        assert first == mcu.boot_id == st.boot_id
        # The line goes dead, the MCU reboots meanwhile; nothing of it reaches the host
        # until the link identifies the MCU again.
        mcu.tx_faults.drop_probability = 1.0
        await asyncio.sleep(0.5)
        assert not link.connected.is_set()
        mcu.reset()
        mcu.tx_faults.drop_probability = 0.0
        await link.wait_connected(3)
        resets = [e for e in events if e.startswith("mcu_reset")]
        assert resets == [
            f"mcu_reset: MCU rebooted while disconnected (boot id {first} -> {mcu.boot_id})"
        ], events
        assert link.boot_id == mcu.boot_id != first and link.stats.mcu_resets == 1
    finally:
        await link.stop()
        await mcu.stop()


@pytest.mark.asyncio
async def test_silent_mcu_fails_pending_and_reconnects() -> None:
    mcu = sim_mcu()
    await mcu.start(pty=False)
    link = memory_link(mcu)
    await link.start()
    try:
        await link.wait_connected(2)
        mcu.rx_faults.drop_probability = 1.0
        mcu.tx_faults.drop_probability = 1.0
        # The command fails with the link's own reason, whichever watchdog saw it first.
        with pytest.raises(LinkDown, match=r"no STATE report for \d+ ms|unanswered after"):
            await link.command("STOP", channel_mask=0xFF)
        assert not link.connected.is_set()
        await asyncio.sleep(0.7)  # longer than the MCU's 500 ms host watchdog
        mcu.rx_faults.drop_probability = 0.0
        mcu.tx_faults.drop_probability = 0.0
        await link.wait_connected(3)
        assert link.stats.reconnects >= 1
        # The MCU watchdog tripped while we were away; the host sees it reported.
        st = await link.wait_state(lambda s: True, 1)
        assert "WATCHDOG" in st.faults
    finally:
        await link.stop()
        await mcu.stop()


class _WrongFirmware:
    """A port whose 'MCU' answers IDENTIFY with another protocol table."""

    def __init__(self, reader: asyncio.StreamReader, old: bool = False) -> None:
        self.reader = reader
        self.old = old

    def write(self, data: bytes) -> None:
        from needled.motion.framing import FrameDecoder, pack_frame

        for f in FrameDecoder().feed(data):
            if f.type == proto.SPECS["IDENTIFY"].id:
                reply, _ = proto.encode(
                    "IDENTIFY_REPLY",
                    f.seq,
                    protocol_version=1 if self.old else T.PROTOCOL_VERSION,
                    table_crc=T.TABLE_CRC ^ 0x1234,
                    firmware_version=0x0100,
                    channels=4,
                    max_rate_chz=3000,
                    report_period_ms=20,
                    host_watchdog_ms=500,
                    reset_cause=1,
                    boot_id=7,
                )
                if self.old:
                    # Version 1's reply: the same fields but the boot id (2 bytes shorter).
                    frame = FrameDecoder().feed(reply)[0]
                    body = frame.body[:-2]
                    reply = pack_frame(frame.type, frame.seq, body)[0]
                self.reader.feed_data(reply)

    async def drain(self) -> None:
        return None

    def close(self) -> None:
        return None


@pytest.mark.asyncio
@pytest.mark.parametrize("old", [False, True], ids=["other table", "version 1 reply"])
async def test_version_mismatch_latches_fault(old: bool) -> None:
    async def opener():  # type: ignore[no-untyped-def]
        reader = asyncio.StreamReader()
        return reader, _WrongFirmware(reader, old)

    link = McuLink(FAST, opener=opener)
    kinds: list[str] = []
    link.listeners.append(lambda e: kinds.append(e.kind))
    await link.start()
    try:
        await asyncio.sleep(0.2)
        assert link.fault is not None and "table" in link.fault
        assert ("MCU protocol v1" in link.fault) == old and "flash the firmware" in link.fault
        assert kinds == ["fault"]
        with pytest.raises(LinkDown):
            await link.command("STOP", channel_mask=0xFF)
    finally:
        await link.stop()


@pytest.mark.asyncio
async def test_socket_url_transport() -> None:
    """pyserial URLs work: socket:// to a TCP bridge in front of the sim MCU's pty."""
    mcu = sim_mcu()
    await mcu.start()
    import serial_asyncio

    async def bridge(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        pr, pw = await serial_asyncio.open_serial_connection(url=mcu.port_path, baudrate=115200)

        async def pump(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
            while data := await src.read(512):
                dst.write(data)

        await asyncio.gather(pump(r, pw), pump(pr, w), return_exceptions=True)

    server = await asyncio.start_server(bridge, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    link = McuLink(FAST, url=f"socket://127.0.0.1:{port}")
    await link.start()
    try:
        await link.wait_connected(3)
        ack = await link.command("SET_ZERO", channel=1, position_steps=-3)
        assert ack.name == "ACK"
    finally:
        await link.stop()
        server.close()
        await mcu.stop()


@pytest.mark.asyncio
async def test_duplicated_and_delayed_bytes_still_execute_once() -> None:
    mcu = sim_mcu()
    await mcu.start(pty=False)
    for f in (mcu.rx_faults, mcu.tx_faults):
        f.duplicate_probability = 0.02
        f.delay_s = 0.005
    # A line this bad loses most STATE reports (a 44-byte frame survives 2 % duplicated
    # bytes 41 % of the time), and late ones queue behind the delay: 150 ms without one
    # dropped the link before the 100th command in two full suites (both tries) and in 1
    # of 4 runs alone beside two busy loops. Exactly-once execution is what is tested
    # here; the STATE timeout is tested below.
    cfg = FAST.model_copy(update={"max_retransmits": 30, "state_timeout_ms": 1000.0})
    link = memory_link(mcu, cfg)
    await link.start()
    try:
        await link.wait_connected(2)
        sent = [{"channel": i % 4, "position_steps": i - 50} for i in range(100)]
        for fields in sent:
            await link.command("SET_ZERO", **fields)
        executed = [f for _, name, f in mcu.logic.executed if name == "SET_ZERO"]
        assert executed == sent
        assert mcu.rx_faults.duplicated + mcu.tx_faults.duplicated > 0
    finally:
        await link.stop()
        await mcu.stop()


@pytest.mark.asyncio
async def test_the_simulated_mcu_counts_its_boots_like_the_firmware_eeprom() -> None:
    from needled.motion.framing import FrameDecoder
    from needled.sim.mcu import SimMcu
    from needled.sim.motors import SimMotors
    from needled.sim.settings import SimMotorsConfig

    cfg, rng = SimMotorsConfig(), np.random.default_rng(3)
    motors = SimMotors.of_default_robot(cfg, rng)
    # Started again on a saved world: the boot after the saved one (a u16, as the EEPROM's).
    mcu = SimMcu(cfg, rng, motors, last_boot_id=0xFFFF)
    assert mcu.boot_id == 0 == mcu.logic.boot_id
    mcu.logic.tick(20, False)
    report = proto.decode(FrameDecoder().feed(mcu.logic.tx.popleft())[0])
    assert report.name == "STATE" and report["boot_id"] == 0
    await mcu.start(pty=False)
    try:
        mcu.reset()
        assert mcu.boot_id == 1 == mcu.logic.boot_id
    finally:
        await mcu.stop()
