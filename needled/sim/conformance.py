"""Protocol conformance scenarios, run against every MCU target through its pty.

Each scenario drives a raw protocol client (:class:`RawClient`: exact frames, including
damaged ones, over pyserial-asyncio as the daemon opens /dev/ttyACM0) against a fresh
target (:mod:`needled.sim.targets`) and raises AssertionError on any deviation from
firmware/PROTOCOL.md. tests/motion and tests/firmware run the same list against the
simulated MCU, the host build and the AVR build in simavr.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from typing import Any

import serial_asyncio

from needled.motion import protocol as proto
from needled.motion import protocol_table as T
from needled.motion.framing import FrameDecoder, cobs_encode, crc16, pack_frame
from needled.sim.targets import Target

E = T.ERRORS


class RawClient:
    """Frames in, decoded messages out; no retransmits, no policy."""

    def __init__(self, port: str) -> None:
        self._port = port
        self._decoder = FrameDecoder()
        self._queue: asyncio.Queue[proto.Message] = asyncio.Queue()
        self.state: proto.Message | None = None
        self.seq = 0
        self._tasks: set[asyncio.Task[None]] = set()
        self._writer: Any = None

    async def open(self) -> None:
        reader, self._writer = await serial_asyncio.open_serial_connection(
            url=self._port, baudrate=115200
        )
        t = asyncio.create_task(self._read(reader), name="raw.read")
        self._tasks.add(t)

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._tasks.clear()
        if self._writer is not None:
            self._writer.close()

    async def _read(self, reader: asyncio.StreamReader) -> None:
        while data := await reader.read(512):
            for frame in self._decoder.feed(data):
                msg = proto.decode(frame)
                if msg.name == "STATE":
                    self.state = msg
                await self._queue.put(msg)

    def heartbeat_forever(self, period_s: float = 0.1) -> None:
        async def beat() -> None:
            while True:
                self.send("HEARTBEAT", 0)
                await asyncio.sleep(period_s)

        t = asyncio.create_task(beat(), name="raw.heartbeat")
        self._tasks.add(t)

    def stop_heartbeat(self) -> None:
        for t in list(self._tasks):
            if t.get_name() == "raw.heartbeat":
                t.cancel()
                self._tasks.discard(t)

    def next_seq(self) -> int:
        self.seq = (self.seq + 1) & 0xFFFF
        return self.seq

    def send(self, name: str, seq: int, **fields: Any) -> int:
        data, crc = proto.encode(name, seq, **fields)
        self._writer.write(data)
        return crc

    def send_raw(self, data: bytes) -> None:
        self._writer.write(data)

    async def expect(
        self, pred: Callable[[proto.Message], bool], timeout_s: float = 1.0
    ) -> proto.Message:
        """The next message satisfying ``pred`` (others are skipped)."""

        async def wait() -> proto.Message:
            while True:
                m = await self._queue.get()
                if pred(m):
                    return m

        return await asyncio.wait_for(wait(), timeout_s)

    async def answer(self, seq: int, timeout_s: float = 1.0) -> proto.Message:
        return await self.expect(lambda m: m.name in ("ACK", "NAK") and m.seq == seq, timeout_s)

    async def state_where(
        self, pred: Callable[[proto.Message], bool], timeout_s: float = 2.0
    ) -> proto.Message:
        return await self.expect(lambda m: m.name == "STATE" and pred(m), timeout_s)

    async def fresh_state(self) -> proto.Message:
        """A report made after everything sent so far was processed (one period later)."""
        await asyncio.sleep(0.05)
        while not self._queue.empty():
            self._queue.get_nowait()
        return await self.state_where(lambda m: True)

    async def command(self, name: str, **fields: Any) -> proto.Message:
        seq = self.next_seq()
        self.send(name, seq, **fields)
        return await self.answer(seq)

    async def identify(self) -> proto.Message:
        seq = self.next_seq()
        self.send("IDENTIFY", seq, host_protocol_version=T.PROTOCOL_VERSION)
        return await self.expect(lambda m: m.name == "IDENTIFY_REPLY" and m.seq == seq)


def nak(m: proto.Message, error: str) -> bool:
    return m.name == "NAK" and m["error"] == E[error]


# --- scenarios ------------------------------------------------------------------------


async def handshake(c: RawClient, t: Target) -> None:
    m = await c.command("MOVE", channel=0, target_steps=1, rate_chz=100)
    assert nak(m, "NOT_IDENTIFIED"), m
    seq = c.next_seq()
    c.send("IDENTIFY", seq, host_protocol_version=T.PROTOCOL_VERSION + 1)
    r = await c.expect(lambda m: m.name == "IDENTIFY_REPLY" and m.seq == seq)
    assert r["protocol_version"] == T.PROTOCOL_VERSION
    m = await c.command("STOP", channel_mask=0xFF)
    assert nak(m, "NOT_IDENTIFIED"), "a wrong-version IDENTIFY must not open a session"
    r = await c.identify()
    assert r["table_crc"] == T.TABLE_CRC and r["channels"] == T.CHANNELS
    assert r["host_watchdog_ms"] == T.HOST_WATCHDOG_MS
    m = await c.command("STOP", channel_mask=0xFF)
    assert m.name == "ACK" and m["cmd"] == proto.SPECS["STOP"].id
    st = await c.state_where(lambda m: True)
    assert st["last_seq"] == m.seq and st["faults"] == 0


async def move(c: RawClient, t: Target) -> None:
    await c.identify()
    c.heartbeat_forever()
    assert nak(await c.command("MOVE", channel=0, target_steps=4, rate_chz=900), "RATE_TOO_HIGH")
    m = await c.command("MOVE", channel=0, target_steps=-6, rate_chz=800)
    assert m.name == "ACK"
    st = await c.state_where(lambda m: m["moving_mask"] & 1)
    assert st["target_steps"][0] == -6
    st = await c.state_where(lambda m: m["position_steps"][0] == -6 and not m["moving_mask"], 3)
    assert st["stop_reason"] == T.STOP_REASONS["REACHED"]
    await asyncio.sleep(0.05)
    ch0 = [v & 0x3 for _, v in t.valve_log]
    # T-26 Gray sequence backwards from phase 0: 00 -> 10 -> 11 -> 01 -> 00 ... (B A bits)
    assert ch0[-6:] == [0b10, 0b11, 0b01, 0b00, 0b10, 0b11], ch0
    for (_, a), (_, b) in zip(t.valve_log, t.valve_log[1:], strict=False):
        x = a ^ b
        assert x and not x & (x - 1), "one valve changes per step"
    assert st["valves"] & 0x3 == 0b11, "valves hold the last phase"


async def stop_mid_move(c: RawClient, t: Target) -> None:
    await c.identify()
    c.heartbeat_forever()
    await c.command("MOVE", channel=3, target_steps=40, rate_chz=800)
    await c.state_where(lambda m: m["position_steps"][3] >= 2)
    ack = await c.command("STOP", channel_mask=0xFF)
    assert ack.name == "ACK"
    st = await c.state_where(lambda m: m["last_seq"] == ack.seq and not m["moving_mask"])
    assert st["stop_reason"] == T.STOP_REASONS["STOP_COMMAND"]
    held = st["position_steps"][3]
    assert st["target_steps"][3] == held and 2 <= held < 40
    await asyncio.sleep(0.3)
    st = await c.fresh_state()
    assert st["position_steps"][3] == held and not st["moving_mask"], "holds after STOP"


async def watchdog(c: RawClient, t: Target) -> None:
    await c.identify()
    c.heartbeat_forever()
    await c.command("MOVE", channel=1, target_steps=-40, rate_chz=800)
    await c.state_where(lambda m: m["moving_mask"] & 2)
    c.stop_heartbeat()
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    st = await c.state_where(lambda m: m["faults"] & T.FAULTS["WATCHDOG"], 3)
    elapsed = loop.time() - t0
    assert elapsed > 0.4, f"watchdog tripped after {elapsed * 1000:.0f} ms"
    assert not st["moving_mask"] and st["stop_reason"] == T.STOP_REASONS["WATCHDOG"]
    m = await c.command("MOVE", channel=1, target_steps=0, rate_chz=800)
    assert nak(m, "FAULT_LATCHED")
    assert (await c.command("CLEAR_FAULTS")).name == "ACK"
    c.heartbeat_forever()
    assert (await c.command("MOVE", channel=1, target_steps=0, rate_chz=800)).name == "ACK"


async def estop(c: RawClient, t: Target) -> None:
    await c.identify()
    c.heartbeat_forever()
    await c.command("MOVE", channel=2, target_steps=30, rate_chz=800)
    await c.state_where(lambda m: m["moving_mask"] & 4)
    t.set_estop(True)
    st = await c.state_where(lambda m: m["faults"] & T.FAULTS["ESTOP"])
    assert not st["moving_mask"] and st["stop_reason"] == T.STOP_REASONS["ESTOP"]
    assert nak(await c.command("MOVE", channel=2, target_steps=0, rate_chz=800), "FAULT_LATCHED")
    assert nak(await c.command("CLEAR_FAULTS"), "ESTOP_ACTIVE")
    t.set_estop(False)
    await asyncio.sleep(0.1)
    st = await c.fresh_state()
    assert st["faults"] & T.FAULTS["ESTOP"], "e-stop stays latched after release"
    assert (await c.command("CLEAR_FAULTS")).name == "ACK"
    st = await c.fresh_state()
    assert st["faults"] == 0
    assert (await c.command("MOVE", channel=2, target_steps=0, rate_chz=800)).name == "ACK"


async def corrupted_frames(c: RawClient, t: Target) -> None:
    await c.identify()
    c.heartbeat_forever()
    before = (await c.fresh_state())["rx_errors"]
    seq = c.next_seq()
    data, crc = proto.encode("SET_ZERO", seq, channel=1, position_steps=77)
    for bad in (
        bytes([data[0], data[1] ^ 0x04]) + data[2:],  # bit flip
        data[:3] + data[4:],  # dropped byte
        b"\x05\x11\x22\x00",  # too short
        bytes(range(1, 60)) + b"\x00",  # overlong garbage
    ):
        c.send_raw(bad)
    await asyncio.sleep(0.1)
    st = await c.fresh_state()
    assert st["position_steps"][1] != 77 and st["cmd_count"] == 0, "damaged frames never run"
    assert st["rx_errors"] - before >= 4
    c.send_raw(data)
    m = await c.answer(seq)
    assert m.name == "ACK" and m["cmd_crc"] == crc
    st = await c.fresh_state()
    assert st["position_steps"][1] == 77 and st["cmd_count"] == 1


async def duplicates(c: RawClient, t: Target) -> None:
    await c.identify()
    c.heartbeat_forever()
    seq = c.next_seq()
    data, crc = proto.encode("MOVE", seq, channel=0, target_steps=2, rate_chz=800)
    c.send_raw(data + data)
    a1 = await c.answer(seq)
    a2 = await c.answer(seq)
    assert a1.name == a2.name == "ACK" and a1["cmd_crc"] == a2["cmd_crc"] == crc
    st = await c.state_where(lambda m: m["position_steps"][0] == 2 and not m["moving_mask"], 3)
    assert st["cmd_count"] == 1, "a duplicate is answered, never executed"
    c.send_raw(data)  # late retransmit after the move finished: must not move again
    assert (await c.answer(seq)).name == "ACK"
    stale_seq = (seq - 1) & 0xFFFF
    c.send("SET_ZERO", stale_seq, channel=0, position_steps=50)
    assert nak(await c.answer(stale_seq), "STALE_SEQ")
    st = await c.fresh_state()
    assert st["cmd_count"] == 1 and st["position_steps"][0] == 2


async def out_of_range(c: RawClient, t: Target) -> None:
    await c.identify()
    c.heartbeat_forever()
    ok = await c.command("SET_LIMITS", channel=0, min_steps=-10, max_steps=10, max_rate_chz=1000)
    assert ok.name == "ACK"
    assert nak(await c.command("MOVE", channel=0, target_steps=11, rate_chz=500), "OUT_OF_RANGE")
    assert nak(await c.command("MOVE", channel=0, target_steps=-11, rate_chz=500), "OUT_OF_RANGE")
    assert nak(await c.command("MOVE", channel=0, target_steps=5, rate_chz=1001), "RATE_TOO_HIGH")
    assert nak(await c.command("MOVE", channel=0, target_steps=5, rate_chz=0), "RATE_TOO_HIGH")
    assert nak(await c.command("MOVE", channel=4, target_steps=5, rate_chz=500), "BAD_CHANNEL")
    assert nak(await c.command("SET_ZERO", channel=9, position_steps=0), "BAD_CHANNEL")
    bad = await c.command("SET_LIMITS", channel=1, min_steps=5, max_steps=-5, max_rate_chz=500)
    assert nak(bad, "BAD_LIMITS")
    bad = await c.command("SET_LIMITS", channel=1, min_steps=0, max_steps=5, max_rate_chz=3001)
    assert nak(bad, "BAD_LIMITS")
    st = await c.fresh_state()
    assert st["target_steps"] == (0, 0, 0, 0) and st["cmd_count"] == 1


async def unknown_messages(c: RawClient, t: Target) -> None:
    await c.identify()
    c.heartbeat_forever()
    seq = c.next_seq()
    c.send_raw(pack_frame(0x7E, seq, b"\x01\x02")[0])
    assert nak(await c.answer(seq), "UNKNOWN_MESSAGE")
    seq = c.next_seq()
    c.send_raw(pack_frame(proto.SPECS["STATE"].id, seq, b"")[0])  # MCU-to-host type
    assert nak(await c.answer(seq), "UNKNOWN_MESSAGE")
    seq = c.next_seq()
    c.send_raw(pack_frame(proto.SPECS["MOVE"].id, seq, b"\x00\x05")[0])
    assert nak(await c.answer(seq), "BAD_LENGTH")
    st = await c.fresh_state()
    assert st["cmd_count"] == 0 and st["target_steps"] == (0, 0, 0, 0)
    assert (await c.command("SET_ZERO", channel=3, position_steps=-5)).name == "ACK"


async def mcu_reset(c: RawClient, t: Target) -> None:
    boot = (await c.identify())["boot_id"]
    c.heartbeat_forever()
    assert (await c.command("SET_ZERO", channel=2, position_steps=12)).name == "ACK"
    assert (await c.fresh_state())["boot_id"] == boot
    t.reset()
    # The boot id tells the reports of the new boot from the old (no uptime guessing).
    st = await c.state_where(lambda m: m["boot_id"] != boot)
    assert st["position_steps"] == (0, 0, 0, 0), "a reset loses the position"
    assert nak(await c.command("STOP", channel_mask=0xFF), "NOT_IDENTIFIED")
    r = await c.identify()
    assert r["boot_id"] == st["boot_id"]
    assert r["reset_cause"] != T.RESET_CAUSES["POWER_ON"] or t.name == "simavr"


def _intact_frame(msg_type: int, seq: int, length: int) -> bytes:
    """A frame of ``length`` decoded bytes (zero body), CRC right, on the wire."""
    raw = bytes([msg_type, seq & 0xFF, seq >> 8]) + bytes(length - 5)
    return cobs_encode(raw + crc16(raw).to_bytes(2, "little")) + b"\x00"


async def oversize_and_odd_frames(c: RawClient, t: Target) -> None:
    """Frames at the length limit and past it, a STOP naming no channel, and the IDENTIFY's
    own seq (PROTOCOL.md's rules for each)."""
    seq0 = c.next_seq()
    c.send("IDENTIFY", seq0, host_protocol_version=T.PROTOCOL_VERSION)
    await c.expect(lambda m: m.name == "IDENTIFY_REPLY" and m.seq == seq0)
    c.heartbeat_forever()
    # The IDENTIFY's seq is taken: a command with it is stale, never executed.
    c.send("SET_ZERO", seq0, channel=1, position_steps=9)
    assert nak(await c.answer(seq0), "STALE_SEQ")
    # 48 bytes decoded (the limit): answered; 49: dropped and counted, never answered.
    seq = c.next_seq()
    c.send_raw(_intact_frame(proto.SPECS["MOVE"].id, seq, T.MAX_FRAME_BYTES))
    assert nak(await c.answer(seq), "BAD_LENGTH")
    before = int((await c.fresh_state())["rx_errors"])
    c.send_raw(_intact_frame(proto.SPECS["MOVE"].id, c.next_seq(), T.MAX_FRAME_BYTES + 1))
    st = await c.state_where(lambda m: int(m["rx_errors"]) > before)
    assert st["rx_errors"] == before + 1
    # A STOP is never refused: mask bits of channels that do not exist are ignored.
    assert (await c.command("STOP", channel_mask=0xF0)).name == "ACK"
    st = await c.fresh_state()
    assert st["cmd_count"] == 1 and st["tx_dropped"] == 0


Scenario = Callable[[RawClient, Target], Awaitable[None]]
SCENARIOS: dict[str, Scenario] = {
    f.__name__: f
    for f in (
        handshake,
        move,
        stop_mid_move,
        watchdog,
        estop,
        corrupted_frames,
        duplicates,
        out_of_range,
        unknown_messages,
        mcu_reset,
        oversize_and_odd_frames,
    )
}


async def run_scenario(name: str, target: Target) -> None:
    """Start ``target``, run scenario ``name`` against it over its pty, stop everything."""
    await target.start()
    client = RawClient(target.port_path)
    try:
        await client.open()
        await SCENARIOS[name](client, target)
    finally:
        await client.close()
        await target.stop()
