"""Typed in-process publish/subscribe.

Each topic carries one payload type, checked at publish time, so a subscriber can rely on
what it receives. Every subscriber has its own bounded queue: a slow subscriber loses its
own oldest events (counted in ``dropped``) and never blocks the publisher or other
subscribers. Only the event loop publishes; threads hand results over with
``loop.call_soon_threadsafe(bus.publish, topic, payload)``.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class Topic(Generic[T]):
    """A named channel whose payloads are instances of ``payload_type``."""

    name: str
    payload_type: type[T]


@dataclass(frozen=True)
class Event(Generic[T]):
    """One published event: the topic name, its payload and the loop time it was published."""

    topic: str
    payload: T
    monotonic_s: float


@dataclass(eq=False)
class Subscription:
    """A subscriber's bounded queue. Iterate it, or ``await get()``."""

    prefix: str
    maxsize: int
    _bus: EventBus
    _queue: deque[Event[Any]] = field(default_factory=deque)
    _waiter: asyncio.Event = field(default_factory=asyncio.Event)
    dropped: int = 0
    closed: bool = False

    def matches(self, topic: str) -> bool:
        return self.prefix == "" or topic == self.prefix or topic.startswith(self.prefix + ".")

    def _offer(self, event: Event[Any]) -> None:
        if len(self._queue) >= self.maxsize:
            # Drop the oldest: a late subscriber wants the freshest state, and the
            # publisher must never wait for it.
            self._queue.popleft()
            self.dropped += 1
            self._bus.dropped_total += 1
        self._queue.append(event)
        self._waiter.set()

    def get_nowait(self) -> Event[Any] | None:
        return self._queue.popleft() if self._queue else None

    async def get(self) -> Event[Any]:
        event = await self.next_or_none()
        if event is None:
            raise asyncio.CancelledError("subscription closed")
        return event

    async def next_or_none(self) -> Event[Any] | None:
        """The next event, or None once the subscription is closed and drained (a reader
        that must end cleanly when its publisher goes, not be cancelled)."""
        while not self._queue:
            if self.closed:
                return None
            self._waiter.clear()
            await self._waiter.wait()
        return self._queue.popleft()

    def pending(self) -> int:
        return len(self._queue)

    def close(self) -> None:
        self.closed = True
        self._waiter.set()
        self._bus._remove(self)

    def __aiter__(self) -> AsyncIterator[Event[Any]]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[Event[Any]]:
        while True:
            try:
                yield await self.get()
            except asyncio.CancelledError:
                if self.closed:
                    return
                raise


class EventBus:
    """Fan-out of typed events to bounded per-subscriber queues."""

    def __init__(self, default_maxsize: int = 256) -> None:
        if default_maxsize < 1:
            raise ValueError("default_maxsize must be >= 1")
        self.default_maxsize = default_maxsize
        self._subs: list[Subscription] = []
        self.published_total = 0
        self.dropped_total = 0

    def subscribe(self, prefix: str = "", maxsize: int | None = None) -> Subscription:
        """Subscribe to ``prefix`` and its sub-topics (``"motion"`` gets ``"motion.status"``)."""
        size = self.default_maxsize if maxsize is None else maxsize
        if size < 1:
            raise ValueError("maxsize must be >= 1")
        sub = Subscription(prefix=prefix, maxsize=size, _bus=self)
        self._subs.append(sub)
        return sub

    def publish(self, topic: Topic[T], payload: T) -> int:
        """Deliver ``payload`` to every matching subscriber; returns how many got it."""
        if not isinstance(payload, topic.payload_type):
            raise TypeError(
                f"topic {topic.name!r} carries {topic.payload_type.__name__}, "
                f"got {type(payload).__name__}"
            )
        event = Event(topic.name, payload, asyncio.get_running_loop().time())
        self.published_total += 1
        delivered = 0
        for sub in self._subs:
            if sub.matches(topic.name):
                sub._offer(event)
                delivered += 1
        return delivered

    def _remove(self, sub: Subscription) -> None:
        if sub in self._subs:
            self._subs.remove(sub)

    @property
    def subscriber_count(self) -> int:
        return len(self._subs)
