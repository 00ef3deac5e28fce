"""The simulator's control channel keeps each reply with its request."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from needled.sim.control import ControlServer, SimClient, SimError


@pytest.mark.asyncio
async def test_a_request_cancelled_before_its_reply_does_not_answer_the_next() -> None:
    release = asyncio.Event()

    async def slow(req: dict[str, Any]) -> dict[str, Any]:
        await release.wait()
        return {"which": "slow"}

    async def fast(req: dict[str, Any]) -> dict[str, Any]:
        return {"which": "fast"}

    server = ControlServer({"slow": slow, "fast": fast})
    await server.start()
    client = SimClient("127.0.0.1", server.port)
    try:
        pending = asyncio.create_task(client.request("slow"))
        await asyncio.sleep(0.1)  # sent, its reply not yet come
        pending.cancel()
        with pytest.raises(asyncio.CancelledError):
            await pending
        release.set()  # the slow reply now goes out on the old connection
        await asyncio.sleep(0.1)
        assert (await client.request("fast")) == {"which": "fast"}
        assert (await client.request("fast")) == {"which": "fast"}
        with pytest.raises(SimError, match="unknown op"):
            await client.request("nothing")
    finally:
        await client.close()
        await server.stop()
