"""Multi-electrode IRE over HTTP against the simulated robot, MCU and camera: a set laid out
and checked, its electrodes positioned and inserted one after another, each left in the
patient as an obstacle that later plans keep clear of, what sweeps the frame refused while
any is in, and a restart that remembers them."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

import httpx
import numpy as np
import pytest
import pytest_asyncio

from needled import config
from needled.bench import simrun
from needled.daemon import Daemon

CLINICIAN = {"Authorization": "Bearer clinician-dev"}
PLANNER = {"Authorization": "Bearer planner-dev"}

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


@pytest_asyncio.fixture
async def sim(exact_config: config.Config) -> AsyncIterator[tuple[Daemon, httpx.AsyncClient]]:
    d = Daemon(exact_config)
    await d.start()
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{d.api.port}", timeout=20) as c:
        yield d, c
    await d.stop()


async def _wait(d: Daemon, leave: str, timeout_s: float = 90.0) -> str:
    async with asyncio.timeout(timeout_s):
        while d.state == leave:  # noqa: ASYNC110 - the daemon's own state
            await asyncio.sleep(0.1)
    return d.state


async def _calibrate(d: Daemon, c: httpx.AsyncClient) -> None:
    async with asyncio.timeout(20):
        while (await c.post("/api/v1/calibration", headers=CLINICIAN)).status_code != 202:  # noqa: ASYNC110
            await asyncio.sleep(0.3)
    assert await _wait(d, "CALIBRATING") == "READY", await simrun.why(d)


async def _insert_and_leave(d: Daemon, c: httpx.AsyncClient, plan: dict[str, Any]) -> None:
    r = await c.post(f"/api/v1/plans/{plan['plan_id']}/approve", headers=CLINICIAN)
    assert r.status_code == 202, r.text
    assert await _wait(d, "POSITIONING") == "POSITIONED", await simrun.why(d)
    for action, state in (("start", "INSERTING"), ("complete", "INSERTED"), ("release", "READY")):
        r = await c.post(f"/api/v1/insertion/{action}", headers=CLINICIAN)
        assert r.status_code == 200 and r.json()["state"] == state, r.text


@pytest.mark.asyncio
async def test_a_pair_inserted_in_turn_each_an_obstacle_after(
    sim: tuple[Daemon, httpx.AsyncClient], exact_config: config.Config
) -> None:
    d, c = sim
    await _calibrate(d, c)
    # Refused with reasons, nothing kept: spacing outside 10-20 mm (422 by the model) and a
    # layout whose second electrode the first one's frame would sweep through.
    r = await c.post(
        "/api/v1/electrode-sets",
        headers=PLANNER,
        json={"frame": "robot", "pattern": "pair", "centre_mm": [0, 0, -40], "spacing_mm": 30},
    )
    assert r.status_code == 422
    across = {
        "frame": "robot",
        "targets_mm": [[-7.5, 0, -40], [7.5, 0, -40]],
        "entry_mm": [0, 0, 10],
    }
    r = await c.post("/api/v1/electrode-sets", headers=PLANNER, json=across)
    refused = r.json()
    assert r.status_code == 200 and not refused["feasible"] and refused["set_id"] is None
    assert "electrode" in refused["reasons"][0] and "clearance" in refused["reasons"][0]

    body = {
        "frame": "robot",
        "pattern": "pair",
        "centre_mm": [0, 0, -40],
        "spacing_mm": 15,
        "entry_mm": [0, 0, 10],
    }
    r = await c.post("/api/v1/electrode-sets", headers=PLANNER, json=body)
    eset = r.json()
    assert r.status_code == 200 and eset["feasible"], eset
    assert eset["nearest_spacing_mm"] == pytest.approx([15.0, 15.0])
    planned = [np.array(e["target_robot_mm"]) for e in eset["electrodes"]]
    truths = []
    for k in range(2):
        r = await c.post(f"/api/v1/electrode-sets/{eset['set_id']}/next", headers=PLANNER)
        plan = r.json()
        assert r.status_code == 200 and plan["reachable"], plan["reason"]
        assert plan["electrode"] == f"{eset['set_id']}/{k + 1}"
        await _insert_and_leave(d, c, plan)
        left = (await c.get("/api/v1/journal?kind=electrode.left_in", headers=PLANNER)).json()
        record = left["records"][-1]["payload"]
        truths.append(np.array(record["sim_true_tip_mm"]))
        # The obstacle is on the MCU's counts; where the camera saw the needle is kept
        # beside it, within the positioning's tolerance of it.
        assert np.linalg.norm(np.subtract(record["camera_tip_mm"], record["tip_mm"])) < 2.0
        # With an electrode in, nothing sweeps the frame through its travel.
        r = await c.post("/api/v1/calibration", headers=CLINICIAN)
        assert r.status_code == 409 and "electrode" in r.json()["detail"], r.text
    # Spacing as the simulator's truth has it, against the plan (needle play included).
    true_spacing = float(np.linalg.norm(truths[0] - truths[1]))
    assert abs(true_spacing - float(np.linalg.norm(planned[0] - planned[1]))) < 1.5
    r = await c.post(f"/api/v1/electrode-sets/{eset['set_id']}/next", headers=PLANNER)
    assert r.status_code == 409 and "every electrode" in r.json()["detail"]
    # A plan whose frame would pass through an inserted electrode is refused, with why.
    r = await c.post(
        "/api/v1/targets",
        headers=PLANNER,
        json={"frame": "robot", "target_mm": [15, 0, -40], "entry_mm": [15, 0, 10]},
    )
    blocked = r.json()
    assert r.status_code == 200 and not blocked["reachable"], blocked
    assert "electrode" in blocked["reason"] and "clearance" in blocked["reason"]
    # A plan beside them (along y, away from both) is drawn with them in it.
    r = await c.post(
        "/api/v1/targets",
        headers=PLANNER,
        json={"frame": "robot", "target_mm": [0, -25, -40], "entry_mm": [0, -25, 10]},
    )
    beside = r.json()
    assert beside["reachable"], beside["reason"]
    pic = (await c.get(f"/api/v1/plans/{beside['plan_id']}/picture", headers=PLANNER)).json()
    assert [e["name"] for e in pic["electrodes_in_patient"]] == [
        e["name"] for e in eset["electrodes"]
    ]
    r = await c.post(f"/api/v1/plans/{beside['plan_id']}/cancel", headers=PLANNER)
    assert r.status_code == 200
    assert d.state == "READY", await simrun.why(d)
    view = (await c.get("/api/v1/electrodes", headers=PLANNER)).json()
    assert [e["name"] for e in view["in_patient"]] == [e["name"] for e in eset["electrodes"]]

    # A restart remembers them: calibration is still refused.
    await d.stop()  # (the fixture's stop is then a no-op)
    d2 = Daemon(exact_config)
    await d2.start()
    try:
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{d2.api.port}", timeout=20) as c2:
            assert len(d2.service.in_patient.electrodes) == 2
            r = await c2.post("/api/v1/calibration", headers=CLINICIAN)
            assert r.status_code == 409 and "electrode" in r.json()["detail"]
            r = await c2.post("/api/v1/electrodes/removed", headers=PLANNER)
            assert r.status_code == 403  # the clinician confirms it
            r = await c2.post("/api/v1/electrodes/removed", headers=CLINICIAN)
            assert r.json() == {"removed": 2}
            assert (await c2.get("/api/v1/electrodes", headers=PLANNER)).json()["in_patient"] == []
    finally:
        await d2.stop()
