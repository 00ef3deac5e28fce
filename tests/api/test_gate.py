"""The API's front door (needled/api/gate.py): a bounded number of ordinary requests at
once, STOP never waiting behind them, and a crash answered as a 500 with an id."""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Any

import httpx
import pytest

from needled.api.gate import RequestGate


def _app(release: asyncio.Event, seen: list[str]) -> Any:
    async def app(scope: Any, receive: Any, send: Any) -> None:
        path = scope["path"]
        seen.append(path)
        if path == "/boom":
            raise RuntimeError("a handler bug")
        if path == "/slow":
            await release.wait()
        body = json.dumps({"path": path}).encode()
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": body})

    return app


@pytest.mark.asyncio
async def test_stop_passes_a_full_gate_and_ordinary_requests_wait(
    caplog: pytest.LogCaptureFixture,
) -> None:
    release, seen = asyncio.Event(), []
    gate = RequestGate(_app(release, seen), limit=1)
    transport = httpx.ASGITransport(app=gate)
    async with httpx.AsyncClient(transport=transport, base_url="http://t") as c:
        slow = asyncio.create_task(c.get("/slow"))  # holds the one slot
        await asyncio.sleep(0.05)
        waiting = asyncio.create_task(c.get("/api/v1/status"))
        await asyncio.sleep(0.05)
        assert seen == ["/slow"]  # the second ordinary request waits at the gate
        stop = await asyncio.wait_for(c.post("/api/v1/stop"), 1.0)  # ...STOP does not
        assert stop.status_code == 200 and seen == ["/slow", "/api/v1/stop"]
        release.set()
        assert (await slow).status_code == 200 and (await waiting).status_code == 200
        with caplog.at_level(logging.INFO, logger="needled.api"):
            r = await c.get("/boom")
    assert r.status_code == 500 and r.json()["detail"] == "internal error"
    failed = [rec for rec in caplog.records if rec.getMessage() == "request failed"]
    assert failed and failed[0].__dict__["error_id"] == r.json()["error_id"]
