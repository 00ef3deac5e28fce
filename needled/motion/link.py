"""The serial link to the valve MCU: connect, identify, heartbeat, and the sequenced
commands of :mod:`needled.motion.commands` (one in flight, same-seq retransmits, STOP first).

Transport: pyserial-asyncio on a device (``/dev/ttyACM0``), a pty path or any pyserial URL
(``socket://host:port``); tests may pass an ``opener`` returning (reader, writer).

Rules (firmware/PROTOCOL.md): a heartbeat feeds the MCU's 500 ms watchdog; damaged or
unknown frames are counted in ``stats.parse_errors`` and never acted upon. No answer after
``max_retransmits``, no STATE for ``state_timeout_ms`` or a closed port = link lost:
everything pending fails with :class:`LinkDown` and the link reconnects with exponential
backoff. An MCU reset (a new boot id in IDENTIFY_REPLY or STATE, or NOT_IDENTIFIED) is
reported as a ``mcu_reset`` event. A protocol or table mismatch at IDENTIFY latches
``fault`` and stops reconnecting.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from typing import Any, Protocol

from needled.events import EventBus
from needled.motion import events as ev
from needled.motion import protocol as proto
from needled.motion import protocol_table as T
from needled.motion.commands import CommandQueue
from needled.motion.errors import (
    CommandAborted,
    CommandRefused,
    LinkDown,
    LinkStats,
    WrongExecution,
)
from needled.motion.framing import FrameDecoder
from needled.motion.settings import MotionConfig

__all__ = [
    "CommandAborted",
    "CommandRefused",
    "LinkDown",
    "LinkStats",
    "McuLink",
    "WrongExecution",
]


class ByteFilter(Protocol):
    """Anything that maps bytes sent to bytes received (fault injection in benches)."""

    def apply(self, data: bytes) -> bytes: ...


Opener = Callable[[], Awaitable[tuple[asyncio.StreamReader, Any]]]


class _Lost(Exception):
    pass


class McuLink:
    """Owns the serial port. Only the event loop touches it."""

    def __init__(
        self,
        config: MotionConfig,
        *,
        url: str | None = None,
        opener: Opener | None = None,
        bus: EventBus | None = None,
        tx_filter: ByteFilter | None = None,
        rx_filter: ByteFilter | None = None,
    ) -> None:
        self.cfg = config
        self._url = url or config.port
        self._opener = opener
        self._bus = bus
        self._tx_filter = tx_filter
        self._rx_filter = rx_filter
        self.stats = LinkStats()
        self.state: ev.McuState | None = None
        self.identity: proto.Message | None = None
        self.session = 0
        self.fault: str | None = None
        self.connected = asyncio.Event()
        #: Called (on the loop) with every LinkEvent: connected, lost, mcu_reset, fault.
        self.listeners: list[Callable[[ev.LinkEvent], None]] = []
        self._decoder = FrameDecoder()
        self._commands = CommandQueue(
            config, self.stats, self._write_frame, self._lose, self._mcu_reset
        )
        self._identify: tuple[int, asyncio.Future[proto.Message]] | None = None
        self._state_cond = asyncio.Condition()
        self._writer: Any = None
        self._lost: asyncio.Future[str] | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._crash: asyncio.Task[None] | None = None
        # The MCU's boot id as this link last saw it: it changes on every MCU boot, so a
        # reset while connected or while we were away shows without guessing from uptimes.
        self.boot_id: int | None = None
        self._handshaken = False  # this connection's IDENTIFY answered

    # --- lifecycle ------------------------------------------------------------------
    async def start(self) -> None:
        self._spawn(self._supervise(), "link.supervise")

    async def stop(self) -> None:
        tasks = list(self._tasks)
        for t in tasks:
            t.cancel()
        results = await asyncio.gather(*tasks, return_exceptions=True)
        for r in results:
            if isinstance(r, Exception):
                raise r  # a crashed background task: the daemon must see it
        self._tasks.clear()
        self._close("link stopped")

    def _spawn(self, coro: Any, name: str) -> asyncio.Task[None]:
        task: asyncio.Task[None] = asyncio.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task[None]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            # A bug in a helper ends the session; the session's finally re-raises it and
            # the supervisor task dies with it, visible to whoever awaits supervise().
            self._lose(f"internal error in {task.get_name()}")
            if self._crash is None:
                self._crash = task

    async def supervise(self) -> None:
        """Wait until a background task crashes and raise its exception (for the daemon)."""
        while True:
            if self._crash is not None:
                self._crash.result()
            await asyncio.sleep(0.1)

    async def wait_connected(self, timeout_s: float) -> None:
        async with asyncio.timeout(timeout_s):
            await self.connected.wait()

    # --- public API -----------------------------------------------------------------
    async def command(self, name: str, **fields: Any) -> proto.Message:
        """Send a sequenced command; returns its ACK. Raises CommandRefused (NAK),
        LinkDown, CommandAborted (pre-empted by STOP) or WrongExecution."""
        return await self._submit(name, proto.body(name, **fields), priority=False)

    async def stop_motion(self, channel_mask: int = 0xFF) -> proto.Message:
        """STOP, ahead of anything queued; the command in flight is abandoned."""
        self._commands.preempt_for_stop()
        return await self._submit("STOP", proto.body("STOP", channel_mask=channel_mask), True)

    async def wait_state(
        self,
        predicate: Callable[[ev.McuState], bool],
        timeout_s: float,
        after_seq: int | None = None,
    ) -> ev.McuState:
        """Wait for a STATE report satisfying ``predicate``. With ``after_seq`` (a command's
        seq, e.g. ``ack.seq``) only reports the MCU made after executing it count."""

        def ok() -> bool:
            s = self.state
            if s is None:
                return False
            if after_seq is not None and (s.last_seq - after_seq) & 0xFFFF >= 0x8000:
                return False
            return predicate(s)

        async def _wait() -> ev.McuState:
            async with self._state_cond:
                await self._state_cond.wait_for(ok)
                assert self.state is not None
                return self.state

        async with asyncio.timeout(timeout_s):
            return await _wait()

    def send_raw(self, data: bytes) -> None:
        """Write bytes as they are (tests: corrupted or unknown frames). Not for control."""
        if self._writer is not None:
            self._writer.write(data)

    # --- internals ------------------------------------------------------------------
    async def _submit(self, name: str, body: bytes, priority: bool) -> proto.Message:
        if self.fault is not None:
            raise LinkDown(f"link fault: {self.fault}")
        if not self.connected.is_set():
            raise LinkDown("MCU not connected")
        return await self._commands.submit(name, body, priority)

    def _write_frame(self, name: str, seq: int, body: bytes) -> int:
        data, crc = proto.pack_frame(proto.SPECS[name].id, seq, body)
        if self._tx_filter is not None:
            data = self._tx_filter.apply(data)
        if self._writer is not None and data:
            self._writer.write(data)
        return crc

    def _publish(self, kind: str, reason: str) -> None:
        event = ev.LinkEvent(kind, reason, self.session)
        for listener in self.listeners:
            listener(event)
        if self._bus is not None:
            self._bus.publish(ev.LINK, event)

    def _close(self, reason: str) -> None:
        self.connected.clear()
        if self._writer is not None:
            with contextlib.suppress(Exception):
                self._writer.close()
            self._writer = None
        self._commands.fail_all(reason)

    def _lose(self, reason: str) -> None:
        if self._lost is not None and not self._lost.done():
            self._lost.set_result(reason)

    async def _open(self) -> tuple[asyncio.StreamReader, Any]:
        if self._opener is not None:
            return await self._opener()
        import serial_asyncio

        return await serial_asyncio.open_serial_connection(url=self._url, baudrate=self.cfg.baud)

    async def _supervise(self) -> None:
        backoff = self.cfg.reconnect_backoff_min_ms / 1000.0
        first = True
        while self.fault is None:
            try:
                reader, self._writer = await self._open()
            except (OSError, ValueError) as exc:
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2, self.cfg.reconnect_backoff_max_ms / 1000.0)
                if first:
                    self._publish("lost", f"cannot open {self._url}: {exc}")
                    first = False
                continue
            session_before = self.session
            reason = await self._session(reader)
            self._close(reason)
            if self.fault is not None:
                self._publish("fault", self.fault)
                return
            self._publish("lost", reason)
            self.stats.reconnects += 1
            if self.session != session_before:
                # That connection worked: retry promptly; only repeated failures back off.
                backoff = self.cfg.reconnect_backoff_min_ms / 1000.0
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, self.cfg.reconnect_backoff_max_ms / 1000.0)

    async def _session(self, reader: asyncio.StreamReader) -> str:
        """One connection: returns why it ended."""
        loop = asyncio.get_running_loop()
        self._lost = loop.create_future()
        self._decoder = FrameDecoder()
        # Reports of an earlier connection say nothing about this one (the MCU may have
        # reset meanwhile: the IDENTIFY_REPLY's boot id says).
        self.state = None
        self._handshaken = False
        reading = self._spawn(self._read(reader), "link.read")
        helpers: list[asyncio.Task[None]] = [reading]
        try:
            await self._handshake()
            if self.fault is not None:
                return self.fault
            helpers.append(self._spawn(self._commands.run(), "link.send"))
            helpers.append(self._spawn(self._heartbeat(), "link.heartbeat"))
            helpers.append(self._spawn(self._watch_states(), "link.watch"))
            self.connected.set()
            self._publish("connected", f"session {self.session}")
            return await self._lost
        except _Lost as exc:
            return str(exc)
        finally:
            self.connected.clear()
            if self._lost.done():
                # What waits learns why the link went (a STATE timeout, a closed port), not
                # only that it did: cancelling the sender would fail it with no reason.
                self._commands.fail_all(self._lost.result())
            for t in helpers:
                t.cancel()
            # gather, not `suppress(CancelledError): await t`: that would also swallow a
            # cancel of this task (stop()) arriving meanwhile, and the link would live on.
            await asyncio.gather(*helpers, return_exceptions=True)

    async def _handshake(self) -> None:
        fut: asyncio.Future[proto.Message] = asyncio.get_running_loop().create_future()
        seq = self._commands.next_seq()
        self._identify = (seq, fut)
        body = proto.body("IDENTIFY", host_protocol_version=T.PROTOCOL_VERSION)
        deadline = asyncio.get_running_loop().time() + self.cfg.identify_timeout_ms / 1000.0
        while not fut.done():
            self._write_frame("IDENTIFY", seq, body)
            left = deadline - asyncio.get_running_loop().time()
            if left <= 0:
                raise _Lost("no IDENTIFY_REPLY")
            # asyncio.wait, not wait_for: 3.11's wait_for can swallow a cancel that races
            # with the reply, and stop() must always win.
            await asyncio.wait({fut}, timeout=min(left, self.cfg.ack_timeout_ms / 1000.0))
        reply = fut.result()
        self._identify = None
        if reply["protocol_version"] != T.PROTOCOL_VERSION or reply["table_crc"] != T.TABLE_CRC:
            self.fault = (
                f"MCU protocol v{reply['protocol_version']} table 0x{reply['table_crc']:04x}, "
                f"host expects v{T.PROTOCOL_VERSION} table 0x{T.TABLE_CRC:04x}: "
                "flash the firmware built from this tree"
            )
            return
        if self.boot_id is not None and reply["boot_id"] != self.boot_id:
            self.stats.mcu_resets += 1
            self._publish(
                "mcu_reset",
                f"MCU rebooted while disconnected (boot id {self.boot_id} -> {reply['boot_id']})",
            )
        self.boot_id = reply["boot_id"]
        self.identity = reply
        self.session += 1
        self.state = None
        self._handshaken = True

    async def _read(self, reader: asyncio.StreamReader) -> None:
        while True:
            try:
                data = await reader.read(512)
            except (OSError, asyncio.IncompleteReadError) as exc:
                self._lose(f"read failed: {exc}")
                return
            if not data:
                self._lose("port closed")
                return
            if self._rx_filter is not None:
                data = self._rx_filter.apply(data)
            before = self._decoder.errors
            frames = self._decoder.feed(data)
            self.stats.parse_errors += self._decoder.errors - before
            for frame in frames:
                try:
                    msg = proto.decode(frame)
                except ValueError:
                    foreign = proto.decode_foreign_identify(frame)
                    if foreign is None:
                        self.stats.parse_errors += 1
                        continue
                    msg = foreign  # another firmware's reply: the handshake names it
                await self._dispatch(msg)

    async def _dispatch(self, msg: proto.Message) -> None:
        if msg.name == "STATE":
            await self._on_state(msg)
        elif msg.name == "IDENTIFY_REPLY":
            ident = self._identify
            if ident is not None and msg.seq == ident[0] and not ident[1].done():
                ident[1].set_result(msg)
        elif msg.name in ("ACK", "NAK"):
            self._commands.answer(msg)
        else:
            self.stats.parse_errors += 1  # a host-to-MCU message coming back: ignore

    async def _on_state(self, msg: proto.Message) -> None:
        f = msg.fields
        now = asyncio.get_running_loop().time()
        if not self._handshaken:
            return  # before IDENTIFY's answer: which boot it comes from is not known yet
        if f["boot_id"] != self.boot_id:
            # A report from another boot: the MCU reset under us (its counts are gone).
            seen, self.boot_id = self.boot_id, f["boot_id"]
            self._mcu_reset(f"MCU rebooted (boot id {seen} -> {f['boot_id']})")
            return
        st = ev.McuState(
            uptime_ms=f["uptime_ms"],
            last_seq=f["last_seq"],
            cmd_count=f["cmd_count"],
            rx_errors=f["rx_errors"],
            faults=proto.fault_names(f["faults"]),
            moving_mask=f["moving_mask"],
            stop_reason=proto.STOP_REASON_NAMES.get(f["stop_reason"], str(f["stop_reason"])),
            valves=f["valves"],
            position_steps=tuple(f["position_steps"]),
            target_steps=tuple(f["target_steps"]),
            received_s=now,
            boot_id=f["boot_id"],
            tx_dropped=f["tx_dropped"],
        )
        self.stats.states += 1
        self.stats.mcu_tx_dropped = f["tx_dropped"]
        async with self._state_cond:
            self.state = st
            self._state_cond.notify_all()
        if self._bus is not None:
            self._bus.publish(ev.STATE, st)

    def _mcu_reset(self, reason: str) -> None:
        self.stats.mcu_resets += 1
        self._publish("mcu_reset", reason)
        self._lose(f"MCU reset: {reason}")

    async def _heartbeat(self) -> None:
        body = proto.body("HEARTBEAT")
        while True:
            self._write_frame("HEARTBEAT", 0, body)
            await asyncio.sleep(self.cfg.heartbeat_interval_ms / 1000.0)

    async def _watch_states(self) -> None:
        timeout = self.cfg.state_timeout_ms / 1000.0
        loop = asyncio.get_running_loop()
        started = loop.time()
        while True:
            await asyncio.sleep(timeout / 4)
            last = self.state.received_s if self.state is not None else started
            if loop.time() - last > timeout:
                self._lose(f"no STATE report for {self.cfg.state_timeout_ms:.0f} ms")
                return
