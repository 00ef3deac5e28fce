"""The API's own event loop, and the hop from it to the control loop.

HTTP is served on a loop of its own, in a thread of its own (``[api] own_loop``): parsing,
validation, JSON encoding and the sockets of a crowd of clients then never run between the
control loop's callbacks (the MCU link's reads and heartbeat, the watchdogs, STOP). Measured
with everything on one loop (``needled bench abuse``, 50 clients at 3 Hz, 2 cores): the loop's
rounds grew to 6-10 ms of requests when the clients' polls met, and a wake-up waits two rounds
(a timer, then the task it resumes), so the control loop's lag p99 was 7-10 ms.

What a route does to the procedure still happens on the control loop, one call at a time as
before: every route's endpoint is run there (:class:`ControlRoute`), its answer encoded back on
the API's loop. A route marked :func:`any_loop` runs where it is called; it may only touch what
is safe from another thread (the journal's reader, a frame's bytes) or hop itself
(:func:`in_control`). Called on the control loop itself (tests, ``own_loop = false``) nothing
hops.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import functools
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

from fastapi.routing import APIRoute

T = TypeVar("T")

_ANY_LOOP = "__needled_any_loop__"


class ApiLoop(asyncio.SelectorEventLoop):
    """The API's loop; ``control`` is the loop whose state its routes read and change."""

    def __init__(self, control: asyncio.AbstractEventLoop) -> None:
        super().__init__()
        self.control = control


def control_loop() -> asyncio.AbstractEventLoop | None:
    """The control loop to hop to, or None when already on it."""
    loop = asyncio.get_running_loop()
    return loop.control if isinstance(loop, ApiLoop) else None


async def in_control(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` (not a coroutine) run on the control loop, its result here."""
    control = control_loop()
    if control is None:
        return fn(*args)
    done: concurrent.futures.Future[T] = concurrent.futures.Future()

    def call() -> None:
        if not done.set_running_or_notify_cancel():  # the caller is gone: nothing to do
            return
        try:
            done.set_result(fn(*args))
        except BaseException as exc:  # the caller's to handle, as if called here
            done.set_exception(exc)

    control.call_soon_threadsafe(call)
    return await asyncio.wrap_future(done)


async def in_control_async(fn: Callable[..., Awaitable[T]], *args: Any, **kwargs: Any) -> T:
    """``await fn(*args, **kwargs)`` on the control loop, its result here. A cancelled
    caller (the server stopping) cancels it there too."""
    control = control_loop()
    if control is None:
        return await fn(*args, **kwargs)
    return await asyncio.wrap_future(
        asyncio.run_coroutine_threadsafe(_call(fn, args, kwargs), control)
    )


def start_in_control(fn: Callable[..., Awaitable[T]], *args: Any) -> asyncio.Future[T]:
    """Begin ``await fn(*args)`` on the control loop now (as a task when this is that loop:
    it runs once the caller next yields); the returned future is its result, here."""
    control = control_loop()
    if control is None:
        return asyncio.ensure_future(fn(*args))
    return asyncio.wrap_future(asyncio.run_coroutine_threadsafe(_call(fn, args, {}), control))


async def _call(fn: Callable[..., Awaitable[T]], args: Any, kwargs: Any) -> T:
    return await fn(*args, **kwargs)


def on_control_loop(endpoint: Callable[..., Awaitable[T]]) -> Callable[..., Awaitable[T]]:
    """``endpoint`` run on the control loop whichever loop calls it. FastAPI reads the
    wrapped function's signature and annotations (``inspect.unwrap``): same parameters, same
    OpenAPI. It must not read the request's body itself (its stream belongs to the API's
    loop); FastAPI reads declared bodies before the call."""

    @functools.wraps(endpoint)
    async def hop(*args: Any, **kwargs: Any) -> T:
        return await in_control_async(endpoint, *args, **kwargs)

    return hop


def any_loop(endpoint: Callable[..., T]) -> Callable[..., T]:
    """Mark ``endpoint`` as safe on the API's loop (see the module's note)."""
    setattr(endpoint, _ANY_LOOP, True)
    return endpoint


class ControlRoute(APIRoute):
    """A route whose endpoint runs on the control loop unless marked :func:`any_loop`."""

    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        if not getattr(endpoint, _ANY_LOOP, False):
            if not asyncio.iscoroutinefunction(endpoint):
                # FastAPI would run a plain function in its thread pool: on no loop at all.
                raise TypeError(f"route {path}: endpoint {endpoint.__name__} must be async")
            endpoint = on_control_loop(endpoint)
        super().__init__(path, endpoint, **kwargs)
