"""A bench's client in a process of its own (spawned), so that what it times is the daemon's
answer and not its own event loop competing with the daemon's in one process."""

from __future__ import annotations

import asyncio
import multiprocessing as mp
from collections.abc import Awaitable, Callable
from typing import Any

Client = Callable[[dict[str, Any]], Awaitable[dict[str, Any]]]


def _entry(fn: Client, spec: dict[str, Any], queue: Any) -> None:
    try:
        queue.put(asyncio.run(fn(spec)))  # type: ignore[arg-type]
    except Exception as exc:  # the bench reports it; a traceback here would be lost
        queue.put({"client_error": repr(exc)})


async def run_client(fn: Client, spec: dict[str, Any], timeout_s: float) -> dict[str, Any]:
    """Run the module-level coroutine function ``fn(spec)`` in a spawned process; its result
    (a JSON-able dict), or ``{"client_error": ...}``."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_entry, args=(fn, spec, queue), daemon=True)
    proc.start()
    try:
        result: dict[str, Any] = await asyncio.to_thread(queue.get, True, timeout_s)
        return result
    except Exception as exc:  # queue.Empty: the client hung
        return {"client_error": f"no result in {timeout_s:.0f} s ({exc!r})"}
    finally:
        await asyncio.to_thread(proc.join, 10.0)
        if proc.is_alive():
            proc.kill()
