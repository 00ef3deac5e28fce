"""A simulated valve MCU speaking the firmware's protocol over a pty (or in memory).

:class:`SimMcu` runs :class:`~needled.sim.mcu_logic.McuLogic` (the firmware core's
rules) on the event loop at a 1 kHz firmware clock, drives the simulated motors
(:mod:`needled.sim.motors`, the robot's truth) with its valve phases, and paces its output
to the configured baud rate like a real UART. Fault injection for tests and the sim API:
byte drop/corrupt/duplicate/delay on either direction (:attr:`rx_faults`,
:attr:`tx_faults`), :meth:`reset` (MCU reset: session lost, valves to phase 0),
:meth:`set_estop`.

``start()`` opens a pseudo-terminal: connect to :attr:`port_path` exactly as to
/dev/ttyACM0. Unit tests use :meth:`open_in_memory` instead (no pty, no thread).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import tty
from collections import deque
from collections.abc import Callable

import numpy as np

from needled import realtime
from needled.motion import protocol_table as T
from needled.sim.faults import ByteFaults
from needled.sim.mcu_logic import McuLogic
from needled.sim.motors import SimMotors
from needled.sim.settings import SimMotorsConfig

_TICK_S = 0.002  # how often the loop catches the firmware clock up (2 ms)
# A catch-up longer than this (ms) means the simulator itself did not run (see
# SimMcu._catch_up_stall); the host's heartbeat period is 100 ms.
_STALL_MS = 50


class _MemoryWriter:
    """The writer half of an in-memory link: bytes go straight into the sim MCU."""

    def __init__(self, mcu: SimMcu) -> None:
        self._mcu = mcu
        self._closed = False

    def write(self, data: bytes) -> None:
        if not self._closed:
            self._mcu._receive(bytes(data))

    async def drain(self) -> None:
        await asyncio.sleep(0)

    def close(self) -> None:
        self._closed = True
        self._mcu._memory_reader = None

    def is_closing(self) -> bool:
        return self._closed

    async def wait_closed(self) -> None:
        return None


class SimMcu:
    """Simulated Arduino Mega valve controller. Only the event loop touches it."""

    def __init__(
        self,
        config: SimMotorsConfig,
        rng: np.random.Generator,
        motors: SimMotors,
        last_boot_id: int | None = None,
    ) -> None:
        """``last_boot_id``: the boot counter as the previous boot left it (the world's
        saved "EEPROM"); a fresh MCU's counter starts anywhere."""
        self._cfg = config
        self._rng = rng
        self.motors = motors
        self.rx_faults = ByteFaults(
            rng,
            drop_probability=config.link_drop_byte_probability,
            corrupt_probability=config.link_corrupt_byte_probability,
        )
        self.tx_faults = ByteFaults(
            rng,
            drop_probability=config.link_drop_byte_probability,
            corrupt_probability=config.link_corrupt_byte_probability,
        )
        # The firmware's EEPROM boot counter: one more on every boot (power-up, reset).
        start = int(rng.integers(0, 0x10000)) if last_boot_id is None else last_boot_id
        self.boot_id = (start + 1) & 0xFFFF
        self.logic = McuLogic(T.RESET_CAUSES["POWER_ON"], self._on_phase, boot_id=self.boot_id)
        # Powered up, the valves show phase 0 and each motor follows at once, wherever the
        # last power-down left it (a restored world): one phase off it steps to it, two off it
        # stays, and then its first step may go either way. Without this a restored motor
        # kept its old phase under phase-0 valves, and its first step went wrong 3 times in 4.
        self._valves_to_phase_zero()
        self.port_path: str | None = None
        self.resets = 0
        #: Called with (uptime ms, valve byte) on every valve change (tests, the sim API).
        self.valve_listeners: list[Callable[[int, int], None]] = []
        self._estop = False
        # Every true step, counted, and the simulated time (loop clock) of the last: what a
        # STOP's latency is measured against.
        self.steps_total = 0
        self.last_step_s = -math.inf
        # The time of each recent step: what "did anything step after t" is answered from.
        self.step_times_s: deque[float] = deque(maxlen=100_000)
        self._master: int | None = None
        self._slave: int | None = None
        self._memory_reader: asyncio.StreamReader | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._t0 = 0.0
        self._done_ms = 0
        self._tx_credit = 0.0
        self._tx_pending = bytearray()
        self._last_tick = 0.0
        # How late this process ran its clock (the PC, not the firmware: a real MCU is its own
        # chip): the longest gap between ticks, and how many passed _STALL_MS. What a STATE
        # timeout on the host is told apart by (the simulator stalled, or the host did).
        self.clock_gap_max_ms = 0.0
        self.clock_stalls = 0
        # The longest stall's anatomy: whether this clock ran, waited for a CPU or was
        # blocked (an fsync, the GIL) meanwhile: the cause, not only the size.
        self.worst_stall: realtime.Stall | None = None

    # --- lifecycle ------------------------------------------------------------------
    async def start(self, *, pty: bool = True) -> None:
        loop = asyncio.get_running_loop()
        self._t0 = self._last_tick = loop.time()
        if pty:
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self.port_path = os.ttyname(self._slave)
            loop.add_reader(self._master, self._on_readable)
        task = asyncio.create_task(self._run(), name="sim_mcu.clock")
        self._tasks.add(task)

    async def stop(self) -> None:
        tasks = list(self._tasks)
        for t in tasks:
            t.cancel()
        for r in await asyncio.gather(*tasks, return_exceptions=True):
            if isinstance(r, Exception):
                raise r  # a crashed background task must not vanish
        self._tasks.clear()
        if self._master is not None:
            asyncio.get_running_loop().remove_reader(self._master)
            os.close(self._master)
            self._master = None
        if self._slave is not None:
            os.close(self._slave)
            self._slave = None

    def open_in_memory(self) -> tuple[asyncio.StreamReader, _MemoryWriter]:
        """A (reader, writer) pair connected to this MCU, for the link without a pty."""
        self._memory_reader = asyncio.StreamReader()
        return self._memory_reader, _MemoryWriter(self)

    # --- fault injection ------------------------------------------------------------
    def reset(self) -> None:
        """MCU reset (brown-out, watchdog): session and positions lost, valves to phase 0."""
        self.resets += 1
        self.boot_id = (self.boot_id + 1) & 0xFFFF
        self.logic = McuLogic(T.RESET_CAUSES["EXTERNAL"], self._on_phase, boot_id=self.boot_id)
        self._valves_to_phase_zero()
        self._t0 = asyncio.get_running_loop().time()
        self._done_ms = 0
        self._tx_pending.clear()

    def set_estop(self, pressed: bool) -> None:
        """Press or release the e-stop button (pressed = input high on the real pin)."""
        self._estop = pressed

    @property
    def uptime_ms(self) -> int:
        return self._done_ms

    # --- internals ------------------------------------------------------------------
    def _valves_to_phase_zero(self) -> None:
        for ch in range(min(T.CHANNELS, self.motors.channels)):
            self.motors.apply_phase(ch, 0, 0.0)

    def _on_phase(self, channel: int, phase: int, rate_hz: float) -> None:
        self.motors.apply_phase(channel, phase, rate_hz)
        self.steps_total += 1
        self.last_step_s = self._t0 + self._done_ms / 1000.0
        self.step_times_s.append(self.last_step_s)
        for listener in self.valve_listeners:
            listener(self._done_ms, self.logic.valves())

    def _on_readable(self) -> None:
        assert self._master is not None
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError:
            return  # the client closed the slave side; keep listening (a reopen works)
        self._receive(data)

    def _receive(self, data: bytes) -> None:
        data = self.rx_faults.apply(data)
        if not data:
            return
        self._catch_up_stall()
        if self.rx_faults.delay_s > 0:
            asyncio.get_running_loop().call_later(self.rx_faults.delay_s, self.logic.rx, data)
        else:
            self.logic.rx(data)

    def _emit(self, data: bytes) -> None:
        if self._memory_reader is not None:
            self._memory_reader.feed_data(data)
        elif self._master is not None:
            # A full pty buffer means nobody reads: those bytes are lost, as on a UART.
            with contextlib.suppress(BlockingIOError, OSError):
                os.write(self._master, data)

    def _catch_up_stall(self) -> None:
        """Bytes that waited in the pty while this process did not run (a busy machine,
        seen starving the simulator past 500 ms while a browser started): a UART takes them
        as they come, so the firmware's clock is brought to now with the host heard, and
        only then are they read. Read after a plain catch-up, they were stamped late and the
        host watchdog faulted a host that had sent every heartbeat on time. A gap no longer
        than the clock's own tick is no stall."""
        now_ms = int((asyncio.get_running_loop().time() - self._t0) * 1000.0)
        if now_ms - self._done_ms > _STALL_MS:
            self._tick_to(now_ms, host_heard=True)

    def _tick_to(self, now_ms: int, host_heard: bool = False) -> None:
        """The firmware's clock, one millisecond at a time, up to ``now_ms``."""
        while self._done_ms < now_ms:
            self._done_ms += 1
            self.logic.tick(self._done_ms, self._estop, host_heard)

    def _advance(self, now: float) -> None:
        now_ms = int((now - self._t0) * 1000.0)
        if now_ms - self._done_ms > _STALL_MS and self._master is not None:
            # This clock ran late (the loop stalled): what the host sent meanwhile is read
            # first, as a UART would have taken it (see _catch_up_stall).
            self._on_readable()
        self._tick_to(now_ms)
        # UART pacing: 10 bits per byte (8N1). A UART cannot bank the time it sat idle, so
        # line time is credited only while bytes were waiting; otherwise a burst after a
        # quiet spell would leave with no serialisation time at all.
        if self._tx_pending:
            self._tx_credit = min(
                self._tx_credit + (now - self._last_tick) * self._cfg.link_baud / 10.0, 512.0
            )
        else:
            self._tx_credit = 0.0
        self._last_tick = now
        while self.logic.tx:
            self._tx_pending += self.logic.tx.popleft()
        n = min(int(self._tx_credit), len(self._tx_pending))
        if n:
            chunk = bytes(self._tx_pending[:n])
            del self._tx_pending[:n]
            self._tx_credit -= n
            out = self.tx_faults.apply(chunk)
            if out:
                if self.tx_faults.delay_s > 0:
                    asyncio.get_running_loop().call_later(self.tx_faults.delay_s, self._emit, out)
                else:
                    self._emit(out)

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        clock = realtime.ThreadClock()
        before = loop.time()
        sampled = clock.sample()
        try:
            while True:
                await asyncio.sleep(_TICK_S)
                now = loop.time()
                sample = clock.sample()
                gap_ms = (now - before) * 1000.0
                self.clock_gap_max_ms = max(self.clock_gap_max_ms, gap_ms)
                if gap_ms > _STALL_MS:
                    self.clock_stalls += 1
                    stall = clock.between(sampled, sample)
                    if self.worst_stall is None or stall.wall_ms > self.worst_stall.wall_ms:
                        self.worst_stall = stall
                before, sampled = now, sample
                self._advance(now)
        finally:
            clock.close()
