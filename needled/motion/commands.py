"""The link's sequenced commands: one in flight at a time, retransmitted with the SAME seq
every ``ack_timeout_ms`` until ACK/NAK (the MCU re-answers a duplicate and never executes
it twice); STOP goes ahead of everything queued and abandons the command in flight (never
retransmitted again, so a stale copy can only arrive before the STOP). An ACK whose CRC is
not the frame's means the MCU executed something else: :class:`WrongExecution`.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from needled.motion import protocol as proto
from needled.motion.errors import (
    CommandAborted,
    CommandRefused,
    LinkDown,
    LinkStats,
    WrongExecution,
)
from needled.motion.settings import MotionConfig


@dataclass(eq=False)
class _Pending:
    name: str
    body: bytes
    priority: bool
    future: asyncio.Future[proto.Message]
    seq: int = -1
    crc: int = -1
    answer: asyncio.Future[proto.Message] | None = field(default=None)

    def settle(self, msg: proto.Message | None = None, exc: Exception | None = None) -> None:
        """Give the caller its answer, unless it stopped waiting: a task cancelled while its
        command was in flight (a STOP ending the calibration awaiting a MOVE) cancelled
        this future, and the MCU's answer must then go nowhere. Setting it anyway raised
        InvalidStateError in the queue's own task, which took the link down mid-STOP."""
        if self.future.done():
            return
        if exc is not None:
            self.future.set_exception(exc)
        else:
            assert msg is not None
            self.future.set_result(msg)


class CommandQueue:
    def __init__(
        self,
        cfg: MotionConfig,
        stats: LinkStats,
        write_frame: Callable[[str, int, bytes], int],
        lose: Callable[[str], None],
        mcu_reset: Callable[[str], None],
    ) -> None:
        """``write_frame(name, seq, body)`` sends one frame and returns its CRC; ``lose``
        ends the session (no answer after every retransmit); ``mcu_reset`` reports an MCU
        that answers NOT_IDENTIFIED."""
        self.cfg = cfg
        self.stats = stats
        self._write_frame = write_frame
        self._lose = lose
        self._mcu_reset = mcu_reset
        self._seq = 0
        self._queue: deque[_Pending] = deque()
        self._prio: deque[_Pending] = deque()
        self._wake = asyncio.Event()
        self._interrupt = asyncio.Event()
        self.inflight: _Pending | None = None

    def next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFF
        return self._seq

    def submit(self, name: str, body: bytes, priority: bool) -> asyncio.Future[proto.Message]:
        fut: asyncio.Future[proto.Message] = asyncio.get_running_loop().create_future()
        (self._prio if priority else self._queue).append(_Pending(name, body, priority, fut))
        self._wake.set()
        return fut

    def preempt_for_stop(self) -> None:
        """Abandon the command in flight; nothing queued before the STOP may run after it
        (a MOVE for the next channel of a multi-channel move would start it moving again)."""
        inflight = self.inflight
        if inflight is not None and not inflight.priority:
            self._interrupt.set()
        while self._queue:
            queued = self._queue.popleft()
            if not queued.future.done():
                self.stats.aborted += 1
                queued.settle(exc=CommandAborted(f"{queued.name} pre-empted by STOP"))

    def fail_all(self, reason: str) -> None:
        """The session ended: everything pending fails with LinkDown."""
        for p in [*self._prio, *self._queue]:
            p.settle(exc=LinkDown(reason))
        self._prio.clear()
        self._queue.clear()
        if self.inflight is not None:
            self.inflight.settle(exc=LinkDown(reason))
        self.inflight = None

    def answer(self, msg: proto.Message) -> None:
        """An ACK or NAK from the MCU: it answers the command in flight, or nothing."""
        p = self.inflight
        if p is None or msg.seq != p.seq or p.answer is None or p.answer.done():
            return  # an answer to an abandoned or already answered command
        p.answer.set_result(msg)

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            while not (self._prio or self._queue):
                self._wake.clear()
                await self._wake.wait()
            p = self._prio.popleft() if self._prio else self._queue.popleft()
            if p.future.done():
                continue
            if not p.priority:
                self._interrupt.clear()
            p.seq = self.next_seq()
            p.answer = loop.create_future()
            self.inflight = p
            self.stats.commands += 1
            try:
                ok = await self._exchange(p)
            except asyncio.CancelledError:
                p.settle(exc=LinkDown("link lost while waiting for the answer"))
                raise
            finally:
                self.inflight = None
            if not ok:
                return

    async def _exchange(self, p: _Pending) -> bool:
        """Send p until answered; False if the link is lost for want of an answer."""
        assert p.answer is not None
        for attempt in range(self.cfg.max_retransmits + 1):
            if attempt:
                self.stats.retransmits += 1
            p.crc = self._write_frame(p.name, p.seq, p.body)
            waiters: set[asyncio.Future[Any]] = {p.answer}
            intr: asyncio.Task[bool] | None = None
            if not p.priority:
                intr = asyncio.ensure_future(self._interrupt.wait())
                waiters.add(intr)
            try:
                await asyncio.wait(
                    waiters,
                    timeout=self.cfg.ack_timeout_ms / 1000.0,
                    return_when=asyncio.FIRST_COMPLETED,
                )
            finally:
                if intr is not None:
                    intr.cancel()
            if p.answer.done():
                self._resolve(p, p.answer.result())
                return True
            if not p.priority and self._interrupt.is_set():
                self.stats.aborted += 1
                p.settle(exc=CommandAborted(f"{p.name} pre-empted by STOP"))
                return True
        reason = f"{p.name} unanswered after {self.cfg.max_retransmits} retransmits"
        p.settle(exc=LinkDown(reason))
        self._lose(reason)
        return False

    def _resolve(self, p: _Pending, msg: proto.Message) -> None:
        if msg.name == "ACK":
            if msg["cmd_crc"] != p.crc:
                self.stats.wrong_acks += 1
                p.settle(
                    exc=WrongExecution(f"{p.name}: MCU executed frame crc 0x{msg['cmd_crc']:04x}")
                )
                return
            self.stats.acks += 1
            p.settle(msg)
            return
        self.stats.naks += 1
        err = proto.ERROR_NAMES.get(msg["error"], str(msg["error"]))
        if err == "NOT_IDENTIFIED":
            p.settle(exc=LinkDown("MCU reset (no session): command not executed"))
            self._mcu_reset("MCU answered NOT_IDENTIFIED")
            return
        p.settle(exc=CommandRefused(p.name, err))
