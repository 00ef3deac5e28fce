"""The link's command queue on its own (no MCU): what happens when a caller stops waiting."""

from __future__ import annotations

import asyncio

import pytest

from needled.motion import protocol as proto
from needled.motion.commands import CommandQueue
from needled.motion.errors import LinkStats
from needled.motion.settings import MotionConfig

CRC = 0x1234


class _Wire:
    """Frames the queue sends, each (name, seq); an event per frame."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, int]] = []
        self.new = asyncio.Event()
        self.lost: list[str] = []

    def write(self, name: str, seq: int, body: bytes) -> int:
        self.sent.append((name, seq))
        self.new.set()
        return CRC

    async def next_frame(self) -> tuple[str, int]:
        count = len(self.sent)
        async with asyncio.timeout(1.0):
            while len(self.sent) == count:
                self.new.clear()
                await self.new.wait()
        return self.sent[-1]


def _queue() -> tuple[CommandQueue, _Wire]:
    wire = _Wire()
    queue = CommandQueue(
        MotionConfig(), LinkStats(), wire.write, wire.lost.append, wire.lost.append
    )
    return queue, wire


def _ack(seq: int) -> proto.Message:
    return proto.Message("ACK", seq, {"cmd_crc": CRC})


async def _end(runner: asyncio.Task[None]) -> None:
    assert not runner.done(), runner  # it would hold the exception that ended it
    runner.cancel()
    with pytest.raises(asyncio.CancelledError):
        await runner


@pytest.mark.asyncio
async def test_an_answer_to_a_command_whose_caller_was_cancelled_goes_nowhere() -> None:
    """A STOP cancels the task awaiting a MOVE while the MOVE is in flight: the MCU's ACK
    then arrives for a cancelled future. It once raised InvalidStateError in the queue's
    task and took the link down in the middle of the STOP."""
    queue, wire = _queue()
    runner = asyncio.create_task(queue.run())
    move = queue.submit("MOVE", b"", priority=False)
    _, seq = await wire.next_frame()
    move.cancel()
    queue.answer(_ack(seq))
    # The queue goes on: the next command is sent and answered.
    clear = queue.submit("CLEAR_FAULTS", b"", priority=False)
    name, seq2 = await wire.next_frame()
    assert name == "CLEAR_FAULTS" and seq2 != seq
    queue.answer(_ack(seq2))
    assert (await asyncio.wait_for(clear, 1.0)).seq == seq2
    assert wire.lost == []
    await _end(runner)


@pytest.mark.asyncio
async def test_a_command_cancelled_while_queued_is_never_sent() -> None:
    queue, wire = _queue()
    runner = asyncio.create_task(queue.run())
    first = queue.submit("MOVE", b"", priority=False)
    _, seq = await wire.next_frame()
    second = queue.submit("MOVE", b"", priority=False)
    second.cancel()
    third = queue.submit("CLEAR_FAULTS", b"", priority=False)
    queue.answer(_ack(seq))
    assert (await asyncio.wait_for(first, 1.0)).seq == seq
    name, seq3 = await wire.next_frame()
    assert name == "CLEAR_FAULTS"
    queue.answer(_ack(seq3))
    assert (await asyncio.wait_for(third, 1.0)).seq == seq3
    assert [n for n, _ in wire.sent].count("MOVE") == 1  # the cancelled one never left
    await _end(runner)
