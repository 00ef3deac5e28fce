"""The API's own loop and its hop to the control loop (needled/api/loops.py)."""

from __future__ import annotations

import asyncio
import inspect
import threading
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from needled.api.loops import (
    ApiLoop,
    ControlRoute,
    any_loop,
    in_control,
    in_control_async,
    on_control_loop,
    start_in_control,
)


@pytest.fixture
def on_api_loop() -> Iterator[tuple[Callable[[Any], Any], int]]:
    """Run a coroutine on an ApiLoop whose control loop runs in a thread of its own."""
    control = asyncio.new_event_loop()
    thread = threading.Thread(target=control.run_forever)
    thread.start()
    api = ApiLoop(control)
    try:
        assert thread.ident is not None
        yield api.run_until_complete, thread.ident
    finally:
        api.close()
        control.call_soon_threadsafe(control.stop)
        thread.join(5.0)
        control.close()


def test_calls_run_on_the_control_loop_and_errors_come_back(
    on_api_loop: tuple[Callable[[Any], Any], int],
) -> None:
    run, control_thread = on_api_loop

    async def where() -> int:
        return threading.get_ident()

    async def calls() -> None:
        assert await in_control(threading.get_ident) == control_thread
        assert await in_control_async(where) == control_thread
        assert await start_in_control(where) == control_thread
        assert await on_control_loop(where)() == control_thread
        with pytest.raises(ZeroDivisionError):
            await in_control(lambda: 1 / 0)

    run(calls())


def test_a_caller_gone_before_the_call_runs_runs_nothing(
    on_api_loop: tuple[Callable[[Any], Any], int],
) -> None:
    run, _ = on_api_loop
    ran: list[int] = []
    hold = threading.Event()

    async def scenario() -> None:
        # The control loop held by a blocking call: the next call waits there, queued,
        # when its caller goes.
        blocker = asyncio.ensure_future(in_control(hold.wait, 5.0))
        await asyncio.sleep(0.05)
        call = asyncio.ensure_future(in_control(ran.append, 1))
        await asyncio.sleep(0.05)
        call.cancel()
        await asyncio.sleep(0.05)
        hold.set()
        await blocker
        await in_control(lambda: None)  # everything queued before it has run

    run(scenario())
    assert ran == []


def test_on_the_control_loop_itself_nothing_hops() -> None:
    async def calls() -> None:
        me = threading.get_ident()
        assert await in_control(threading.get_ident) == me

    asyncio.run(calls())


def test_a_wrapped_endpoint_keeps_its_signature_and_a_plain_function_is_refused() -> None:
    async def endpoint(a: int, b: str = "x") -> dict[str, Any]:
        return {}

    assert inspect.signature(on_control_loop(endpoint)) == inspect.signature(endpoint)
    assert on_control_loop(endpoint).__name__ == "endpoint"

    def plain() -> None:
        return None

    with pytest.raises(TypeError, match="must be async"):
        ControlRoute("/x", plain)
    ControlRoute("/x", any_loop(plain))  # marked: FastAPI runs it as it would
