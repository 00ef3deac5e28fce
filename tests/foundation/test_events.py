from __future__ import annotations

import asyncio
from dataclasses import dataclass

import pytest

from needled.events import EventBus, Topic


@dataclass(frozen=True)
class Tick:
    n: int


TICK = Topic("motion.tick", Tick)
OTHER = Topic("vision.frame", Tick)


@pytest.mark.asyncio
async def test_prefix_subscription_receives_matching_topics_only() -> None:
    bus = EventBus()
    motion = bus.subscribe("motion")
    everything = bus.subscribe()
    bus.publish(TICK, Tick(1))
    bus.publish(OTHER, Tick(2))
    assert (await motion.get()).payload == Tick(1)
    assert motion.pending() == 0
    assert [e.topic for e in (await everything.get(), await everything.get())] == [
        "motion.tick",
        "vision.frame",
    ]


@pytest.mark.asyncio
async def test_prefix_does_not_match_a_longer_word() -> None:
    bus = EventBus()
    sub = bus.subscribe("motion.ti")
    assert bus.publish(TICK, Tick(1)) == 0
    assert sub.pending() == 0


@pytest.mark.asyncio
async def test_wrong_payload_type_is_refused() -> None:
    bus = EventBus()
    with pytest.raises(TypeError, match="carries Tick"):
        bus.publish(TICK, "not a tick")  # type: ignore[arg-type]


@pytest.mark.asyncio
async def test_slow_subscriber_is_bounded_and_never_blocks_the_publisher() -> None:
    bus = EventBus()
    slow = bus.subscribe("motion", maxsize=10)
    fast = bus.subscribe("motion", maxsize=10_000)
    for n in range(1000):  # the publisher never awaits: all 1000 go out immediately
        bus.publish(TICK, Tick(n))
    assert slow.pending() == 10
    assert slow.dropped == 990
    assert bus.dropped_total == 990
    # the slow one keeps the freshest events
    assert [(await slow.get()).payload.n for _ in range(10)] == list(range(990, 1000))
    assert fast.pending() == 1000 and fast.dropped == 0


@pytest.mark.asyncio
async def test_waiting_subscriber_wakes_on_publish_and_close_ends_iteration() -> None:
    bus = EventBus()
    sub = bus.subscribe("motion")
    got: list[int] = []

    async def consume() -> None:
        async for event in sub:
            got.append(event.payload.n)

    task = asyncio.create_task(consume())
    await asyncio.sleep(0)
    bus.publish(TICK, Tick(7))
    await asyncio.sleep(0.01)
    sub.close()
    await asyncio.wait_for(task, 1.0)
    assert got == [7]
    assert bus.subscriber_count == 0


def test_bad_sizes_refused() -> None:
    with pytest.raises(ValueError):
        EventBus(default_maxsize=0)
    with pytest.raises(ValueError):
        EventBus().subscribe("x", maxsize=0)
