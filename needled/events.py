"""Typed in-process publish/subscribe.

Each topic carries one payload type, checked at publish time, so a subscriber can rely on
what it receives. Every subscriber has its own bounded queue: a slow subscriber loses its
own oldest events (counted in ``dropped``) and never blocks the publisher or other
subscribers. Only the event loop publishes; threads hand results over with
``loop.call_soon_threadsafe(bus.publish, topic, payload)``.
"""

from __future__ import annotations

import asyncio
import contextlib
import secrets
import threading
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
    """One published event: the topic name, its payload, the loop time it was published and
    its place in the bus's order (1, 2, ... since the bus was made)."""

    topic: str
    payload: T
    monotonic_s: float
    seq: int = 0


def _under(prefix: str, topic: str) -> bool:
    """``topic`` is ``prefix`` or one of its sub-topics (every topic is under "")."""
    return prefix == "" or topic == prefix or topic.startswith(prefix + ".")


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
    # The loop that reads it, when that is not the publisher's (the API's own loop, see
    # needled/api/loops.py): its waiter is then woken by a callback on that loop, never set
    # from the publisher's thread.
    loop: asyncio.AbstractEventLoop | None = None

    def matches(self, topic: str) -> bool:
        return _under(self.prefix, topic)

    def _offer(self, event: Event[Any]) -> None:
        if len(self._queue) >= self.maxsize:
            # Drop the oldest: a late subscriber wants the freshest state, and the
            # publisher must never wait for it.
            self._queue.popleft()
            self.dropped += 1
            self._bus.dropped_total += 1
        self._queue.append(event)
        self._wake()

    def _wake(self) -> None:
        loop = self.loop
        if loop is None or _running_loop() is loop:
            self._waiter.set()
            return
        with contextlib.suppress(RuntimeError):  # that loop is closed: nobody is left to wake
            loop.call_soon_threadsafe(self._waiter.set)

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
        self._wake()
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

    def __init__(self, default_maxsize: int = 256, history_per_prefix: int = 256) -> None:
        if default_maxsize < 1:
            raise ValueError("default_maxsize must be >= 1")
        self.default_maxsize = default_maxsize
        # Replaced, never changed in place, under the lock: a subscriber on another thread
        # may come or go while publish() walks the list it read.
        self._subs: list[Subscription] = []
        self._subs_lock = threading.Lock()
        self.published_total = 0
        self.dropped_total = 0
        # Names this bus's numbering: a client's "last seen" from another bus (a daemon
        # before its restart) cannot be resumed, only resynchronised.
        self.boot = secrets.token_hex(4)
        # The latest events of each top-level topic ("procedure", "motion", ...), so a
        # client that lost its stream can be given what it missed; and per prefix, the seq
        # of the newest event that has fallen out of it (what can no longer be given).
        self._history_len = history_per_prefix
        self._recent: dict[str, deque[Event[Any]]] = {}
        self._evicted_seq: dict[str, int] = {}

    def subscribe(
        self,
        prefix: str = "",
        maxsize: int | None = None,
        loop: asyncio.AbstractEventLoop | None = None,
    ) -> Subscription:
        """Subscribe to ``prefix`` and its sub-topics (``"motion"`` gets ``"motion.status"``);
        ``loop``: the loop that will read it, when not the publisher's."""
        size = self.default_maxsize if maxsize is None else maxsize
        if size < 1:
            raise ValueError("maxsize must be >= 1")
        sub = Subscription(prefix=prefix, maxsize=size, _bus=self, loop=loop)
        with self._subs_lock:
            self._subs = [*self._subs, sub]
        return sub

    def publish(self, topic: Topic[T], payload: T) -> int:
        """Deliver ``payload`` to every matching subscriber; returns how many got it."""
        if not isinstance(payload, topic.payload_type):
            raise TypeError(
                f"topic {topic.name!r} carries {topic.payload_type.__name__}, "
                f"got {type(payload).__name__}"
            )
        self.published_total += 1
        event = Event(topic.name, payload, asyncio.get_running_loop().time(), self.published_total)
        head = topic.name.split(".", 1)[0]
        recent = self._recent.get(head)
        if recent is None:
            recent = self._recent[head] = deque(maxlen=self._history_len)
        if len(recent) == recent.maxlen:
            self._evicted_seq[head] = recent[0].seq
        recent.append(event)
        delivered = 0
        for sub in self._subs:
            if sub.matches(topic.name):
                sub._offer(event)
                delivered += 1
        return delivered

    def since(self, prefix: str, seq: int) -> list[Event[Any]] | None:
        """The events under ``prefix`` published after ``seq``, oldest first; None when some
        of them are no longer held (the caller must resynchronise instead)."""
        out: list[Event[Any]] = []
        for head, recent in self._recent.items():
            if not (_under(prefix, head) or head == prefix.split(".", 1)[0]):
                continue
            if self._evicted_seq.get(head, 0) > seq:
                return None
            out.extend(e for e in recent if e.seq > seq and _under(prefix, e.topic))
        return sorted(out, key=lambda e: e.seq)

    def _remove(self, sub: Subscription) -> None:
        with self._subs_lock:
            self._subs = [s for s in self._subs if s is not sub]

    @property
    def subscriber_count(self) -> int:
        return len(self._subs)


def _running_loop() -> asyncio.AbstractEventLoop | None:
    try:
        return asyncio.get_running_loop()
    except RuntimeError:
        return None
