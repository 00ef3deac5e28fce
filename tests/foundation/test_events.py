from __future__ import annotations

import asyncio
import sys
import threading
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


@pytest.mark.asyncio
async def test_a_subscriber_on_another_loop_is_woken_on_its_own_loop() -> None:
    """The API's loop reads event streams published on the control loop (needled/api/loops.py):
    each event wakes the reader by a callback on the reader's loop, never by setting its
    waiter from the publisher's thread."""
    reader = asyncio.get_running_loop()
    bus = EventBus()
    sub = bus.subscribe("motion", loop=reader)
    ready = threading.Event()

    def publisher() -> None:
        async def publish() -> None:
            ready.wait(5.0)
            for n in range(3):
                bus.publish(TICK, Tick(n))
                await asyncio.sleep(0.01)
            sub.close()

        asyncio.run(publish())

    thread = threading.Thread(target=publisher)
    thread.start()
    got: list[int] = []

    async def consume() -> None:
        ready.set()
        while (event := await sub.next_or_none()) is not None:
            got.append(event.payload.n)

    await asyncio.wait_for(consume(), 5.0)
    thread.join(5.0)
    assert got == [0, 1, 2]


def test_subscribers_going_on_another_thread_never_cost_a_steady_one_an_event() -> None:
    """A stream closed on the API's thread while the control loop publishes: the list
    publish() walks is never changed under it (changed in place, a removal ahead of the
    walk made it skip the next subscriber)."""
    bus = EventBus()
    ahead = [bus.subscribe("motion") for _ in range(3000)]
    steady = bus.subscribe("motion")
    started = threading.Event()

    def leave() -> None:
        started.wait(5.0)
        for sub in ahead:
            sub.close()

    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # interleave the two threads as often as they can be
    thread = threading.Thread(target=leave)
    thread.start()
    try:

        async def publish() -> None:
            started.set()
            for n in range(200):
                bus.publish(TICK, Tick(n))

        asyncio.run(publish())
    finally:
        thread.join(10.0)
        sys.setswitchinterval(switch)
    assert [steady.get_nowait().payload.n for _ in range(steady.pending())] == list(range(200))
