from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Callable

import httpx
import pytest

from needled import config
from needled.daemon import Daemon

PLANNER = {"Authorization": "Bearer planner-dev"}
CLINICIAN = {"Authorization": "Bearer clinician-dev"}
SERVICE = {"Authorization": "Bearer service-dev"}


@pytest.mark.asyncio
async def test_missing_and_unknown_tokens_are_401(client: httpx.AsyncClient) -> None:
    r = await client.get("/api/v1/procedure")
    assert r.status_code == 401 and r.json()["detail"] == "missing bearer token"
    r = await client.get("/api/v1/procedure", headers={"Authorization": "Bearer nope"})
    assert r.status_code == 401 and r.json()["detail"] == "unknown bearer token"
    assert r.headers["www-authenticate"] == "Bearer"


@pytest.mark.asyncio
async def test_allowed_actions_follow_the_role(client: httpx.AsyncClient) -> None:
    planner = (await client.get("/api/v1/procedure", headers=PLANNER)).json()
    clinician = (await client.get("/api/v1/procedure", headers=CLINICIAN)).json()
    assert planner["state"] == "UNCALIBRATED"
    assert "calibrate" not in planner["allowed_actions"]
    assert "calibrate" in clinician["allowed_actions"]
    assert "estop" in planner["allowed_actions"]


@pytest.mark.asyncio
async def test_stop_from_any_role_latches_and_only_clinician_resets(
    daemon: Daemon, client: httpx.AsyncClient
) -> None:
    r = await client.post("/api/v1/stop", headers=PLANNER, json={"reason": "patient moved"})
    assert r.status_code == 200 and r.json()["state"] == "ESTOP"
    assert "patient moved" in r.json()["latched_reason"]
    r = await client.post("/api/v1/reset", headers=PLANNER)
    assert r.status_code == 403 and "clinician role" in r.json()["detail"]
    assert daemon.state == "ESTOP"  # a refused request changes nothing
    r = await client.post("/api/v1/reset", headers=CLINICIAN)
    assert r.status_code == 200 and r.json()["state"] == "UNCALIBRATED"
    r = await client.post("/api/v1/reset", headers=CLINICIAN)
    assert r.status_code == 409
    assert r.json() == {
        "detail": "cannot reset in state UNCALIBRATED; allowed here: calibrate, estop",
        "state": "UNCALIBRATED",
    }
    records = (await client.get("/api/v1/journal?kind=procedure", headers=PLANNER)).json()
    assert [x["payload"]["trigger"] for x in records["records"]] == [
        "estop",
        "reset_uncalibrated",
    ]


@pytest.mark.asyncio
@pytest.mark.parametrize(
    ("body", "reason"),
    [
        (b'{"reason": 5, "extra": 1}', "without a text reason"),
        (b"\xff not json", "not JSON"),
        (b"", "STOP pressed"),
    ],
)
async def test_stop_works_whatever_the_body(
    daemon: Daemon, client: httpx.AsyncClient, body: bytes, reason: str
) -> None:
    """STOP always works: a malformed body is noted, never a reason not to stop."""
    r = await client.post(
        "/api/v1/stop", headers={**PLANNER, "Content-Type": "application/json"}, content=body
    )
    assert r.status_code == 200 and r.json()["state"] == "ESTOP"
    assert reason in r.json()["latched_reason"]
    assert daemon.state == "ESTOP"


_NESTED = b"[" * 1000 + b"]" * 1000  # 2 kB, nested past what the JSON parser recurses


@pytest.mark.asyncio
@pytest.mark.parametrize(
    ("headers", "body", "role"),
    [
        ({}, b"", None),  # no token at all
        ({"Authorization": "Bearer nope"}, b"", None),  # a wrong token
        ({"Authorization": "Basic Zm9vOmJhcg=="}, b"", None),  # another scheme
        ({**PLANNER, "Content-Type": "application/json"}, _NESTED, "planner"),
        ({"Content-Type": "application/json"}, b'{"reason": "' + b"x" * 1_000_000 + b'"}', None),
        ({"Content-Type": "text/plain"}, b"\x00\xff STOP!", None),
        ({**CLINICIAN, "Content-Type": "multipart/form-data; boundary=x"}, b"--x--", "clinician"),
    ],
)
async def test_stop_latches_whatever_the_token_and_body(
    daemon: Daemon, client: httpx.AsyncClient, headers: dict[str, str], body: bytes, role: str
) -> None:
    """STOP can't fail: no token, a wrong one, any body, any size, any content type."""
    r = await client.post("/api/v1/stop", headers=headers, content=body)
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "ESTOP" and daemon.state == "ESTOP"
    assert r.json()["role"] == (role or "anonymous")
    # Journaled with its source: the interface, the caller's address, the token's role.
    record = (await daemon.journal.query(kind="stop.request"))[-1].payload
    assert record["interface"] == "rest" and record["role"] == role
    assert record["address"].startswith("127.0.0.1:")
    shutdown = (await daemon.journal.query(kind="shutdown"))[-1].payload
    assert shutdown["kind"] == "estop" and shutdown["source"] == "rest"


@pytest.mark.asyncio
async def test_the_latched_reason_goes_with_the_latch(client: httpx.AsyncClient) -> None:
    await client.post("/api/v1/stop", json={"reason": "patient coughed"})
    status = (await client.get("/api/v1/status")).json()
    assert "patient coughed" in status["latched_reason"]
    r = await client.post("/api/v1/reset", headers=CLINICIAN)
    assert r.json()["latched_reason"] is None  # READY/UNCALIBRATED names no old STOP
    assert (await client.get("/api/v1/status")).json()["latched_reason"] is None


@pytest.mark.asyncio
async def test_journal_query_validation_paging_and_export(
    daemon: Daemon, client: httpx.AsyncClient
) -> None:
    for i in range(5):
        await daemon.journal.append("command.test", {"i": i})
    r = await client.get("/api/v1/journal?kind=command&limit=2", headers=PLANNER)
    page = r.json()
    assert [x["payload"]["i"] for x in page["records"]] == [0, 1]
    r = await client.get(
        f"/api/v1/journal?kind=command&limit=2&after_id={page['next_after_id']}", headers=PLANNER
    )
    assert [x["payload"]["i"] for x in r.json()["records"]] == [2, 3]
    assert (await client.get("/api/v1/journal?limit=0", headers=PLANNER)).status_code == 422
    bad = await client.get("/api/v1/journal?kind=DROP%20TABLE", headers=PLANNER)
    assert bad.status_code == 422
    nan = await client.get("/api/v1/journal?since_unix_s=nan", headers=PLANNER)
    assert nan.status_code == 422
    export = await client.get("/api/v1/journal/export", headers=PLANNER)
    lines = [json.loads(x) for x in export.text.splitlines()]
    assert lines[0]["kind"] == "daemon.start"
    assert [x["payload"]["i"] for x in lines if x["kind"] == "command.test"] == list(range(5))


@pytest.mark.asyncio
async def test_transition_table_is_served(client: httpx.AsyncClient) -> None:
    table = (await client.get("/api/v1/procedure/table", headers=PLANNER)).json()
    assert "ESTOP" in table["states"]
    assert any(t["trigger"] == "approve" for t in table["transitions"])


@pytest.mark.asyncio
async def test_sse_streams_state_changes(daemon: Daemon, client: httpx.AsyncClient) -> None:
    r = await client.get("/api/v1/events")
    assert r.status_code == 401
    got: list[dict[str, object]] = []

    async def listen() -> None:
        async with client.stream("GET", "/api/v1/events?topic=procedure&token=planner-dev") as s:
            assert s.status_code == 200
            async for line in s.aiter_lines():
                if line.startswith("data: "):
                    got.append(json.loads(line[6:]))
                    return

    task = asyncio.create_task(listen())
    await asyncio.sleep(0.2)
    await client.post("/api/v1/stop", headers=SERVICE)
    await asyncio.wait_for(task, 5.0)
    assert got[0]["topic"] == "procedure.state"
    assert got[0]["payload"]["state"] == "ESTOP"  # type: ignore[index]


async def _sse(
    client: httpx.AsyncClient,
    headers: dict[str, str],
    until: Callable[[list[dict[str, str]]], bool],
) -> list[dict[str, str]]:
    """SSE messages (id, event, data) until ``until`` holds of those read."""
    messages: list[dict[str, str]] = []
    current: dict[str, str] = {}
    url = "/api/v1/events?topic=procedure&token=planner-dev"
    async with client.stream("GET", url, headers=headers) as s:
        assert s.status_code == 200
        async for line in s.aiter_lines():
            if not line:
                if "event" in current:
                    messages.append(current)
                    if until(messages):
                        return messages
                current = {}
                continue
            field, _, value = line.partition(": ")
            current[field] = value
    return messages


def _states(messages: list[dict[str, str]]) -> list[str]:
    return [
        json.loads(m["data"])["payload"]["state"]
        for m in messages
        if m["event"] == "procedure.state"
    ]


@pytest.mark.asyncio
async def test_sse_ids_resume_after_last_event_id(
    daemon: Daemon, client: httpx.AsyncClient
) -> None:
    first = asyncio.create_task(_sse(client, {}, lambda m: len(_states(m)) == 1))
    await asyncio.sleep(0.2)
    await client.post("/api/v1/stop", headers=SERVICE, json={"reason": "one"})
    stop = (await asyncio.wait_for(first, 5.0))[-1]
    assert stop["event"] == "procedure.state" and stop["id"].startswith(daemon.bus.boot + "-")
    # While no client listens: a reset (ESTOP -> UNCALIBRATED) and a second STOP.
    await client.post("/api/v1/reset", headers=CLINICIAN)
    await client.post("/api/v1/stop", headers=SERVICE, json={"reason": "two"})
    # Reconnecting with the last id seen: the missed changes, in order, then the live one.
    again = asyncio.create_task(
        _sse(client, {"Last-Event-ID": stop["id"]}, lambda m: len(_states(m)) == 3)
    )
    await asyncio.sleep(0.3)
    await client.post("/api/v1/reset", headers=CLINICIAN)
    messages = await asyncio.wait_for(again, 5.0)
    states = _states(messages)
    assert states == ["UNCALIBRATED", "ESTOP", "UNCALIBRATED"], states
    seqs = [int(m["id"].rsplit("-", 1)[1]) for m in messages]
    assert seqs == sorted(set(seqs)) and seqs[0] > int(stop["id"].rsplit("-", 1)[1])
    # Another daemon's id (a restart) or a forged one: told to read the state afresh.
    for stale in ("0badc0de-3", f"{daemon.bus.boot}-999999999"):
        [resync] = await asyncio.wait_for(_sse(client, {"Last-Event-ID": stale}, bool), 5.0)
        assert resync["event"] == "resync"


@pytest.mark.asyncio
async def test_config_is_readable_by_the_service_role_only_and_hides_token_hashes(
    client: httpx.AsyncClient,
) -> None:
    for headers, code in ((PLANNER, 403), (CLINICIAN, 403), ({}, 401), (SERVICE, 200)):
        assert (await client.get("/api/v1/config", headers=headers)).status_code == code
    body = (await client.get("/api/v1/config", headers=SERVICE)).json()
    assert body["config"]["api"]["host"] == "127.0.0.1"
    assert body["config"]["kinematics"]["motors"][0]["name"] == "rotation"
    assert "sha256" not in str(body)


@pytest.mark.asyncio
@pytest.mark.parametrize(
    ("method", "path", "needs"),
    [
        ("POST", "/api/v1/calibration", "clinician"),
        ("POST", "/api/v1/plans/0123456789ab/approve", "clinician"),
        ("POST", "/api/v1/insertion/start", "clinician"),
        ("POST", "/api/v1/reset", "clinician"),
        ("POST", "/api/v1/sim/faults", "service"),
        ("GET", "/api/v1/config", "service"),
    ],
)
async def test_every_role_gets_exactly_what_it_may(
    daemon: Daemon, client: httpx.AsyncClient, method: str, path: str, needs: str
) -> None:
    """Too low a role is 403 and changes nothing; no token is 401."""
    rank = {"planner": 1, "clinician": 2, "service": 3}
    for role, headers in (("planner", PLANNER), ("clinician", CLINICIAN), ("service", SERVICE)):
        r = await client.request(method, path, headers=headers, json={"kind": "mcu_reset"})
        if rank[role] < rank[needs]:
            assert r.status_code == 403, (role, path)
            assert daemon.state == "UNCALIBRATED"
        else:
            assert r.status_code not in (401, 403), (role, path, r.text)
            assert r.status_code < 500
    assert (await client.request(method, path)).status_code == 401


@pytest.mark.asyncio
async def test_journal_after_id_past_sqlite_range_is_422(client: httpx.AsyncClient) -> None:
    """SQLite ids are signed 64-bit: 2^63 used to reach SQLite and come back as a 500."""
    for too_big in (2**63, 2**64):
        r = await client.get(f"/api/v1/journal?after_id={too_big}", headers=PLANNER)
        assert r.status_code == 422, (too_big, r.text)
        assert r.json()["detail"][0]["loc"] == ["query", "after_id"]
    r = await client.get(f"/api/v1/journal?after_id={2**63 - 1}", headers=PLANNER)
    assert r.status_code == 200 and r.json()["records"] == []


@pytest.mark.asyncio
async def test_a_refused_sim_fault_is_a_422_in_the_declared_shape(
    client: httpx.AsyncClient,
) -> None:
    r = await client.post("/api/v1/sim/faults", headers=SERVICE, json={"kind": "motor_stall"})
    assert r.status_code == 422, r.text
    [err] = r.json()["detail"]
    assert set(err) == {"loc", "msg", "type"} and err["msg"], err
    schema = (await client.get("/openapi.json")).json()
    declared = schema["paths"]["/api/v1/sim/faults"]["post"]["responses"]["422"]
    assert declared["content"]["application/json"]["schema"]["$ref"].endswith("HTTPValidationError")


@pytest.mark.asyncio
async def test_public_status_shows_no_file_paths(daemon: Daemon, client: httpx.AsyncClient) -> None:
    """/status needs no token: it names the URDF and calibration files, not where they lie."""
    text = (await client.get("/api/v1/status")).text
    urdf = daemon.kinematics.model.urdf_path  # type: ignore[union-attr]
    assert urdf.name in text
    assert str(urdf.parent) not in text, text


@pytest.mark.asyncio
async def test_stopping_with_an_event_stream_open_is_clean(
    test_config: object, caplog: pytest.LogCaptureFixture
) -> None:
    """The stream ends with the daemon (a last comment, then EOF): no ERROR, no traceback,
    and the stop does not wait out the server's 3 s grace."""
    import logging
    import time

    d = Daemon(test_config)  # type: ignore[arg-type]
    await d.start()
    stopped_s = 0.0
    try:
        async with (
            httpx.AsyncClient(base_url=f"http://127.0.0.1:{d.api.port}", timeout=10.0) as c,
            c.stream("GET", "/api/v1/events?token=planner-dev") as s,
        ):
            lines = s.aiter_lines()
            # The reconnection delay first (routes/events.py), then the greeting.
            assert [await anext(lines), await anext(lines)] == ["retry: 2000", ": connected"]
            caplog.clear()
            with caplog.at_level(logging.WARNING):
                t0 = time.monotonic()
                stop = asyncio.create_task(d.stop())
                rest = [line async for line in lines]
                await stop
                stopped_s = time.monotonic() - t0
            assert ": daemon stopping" in rest, rest
    finally:
        await d.stop()
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR or r.exc_info]
    # With the reason each carries in its extra: a log line alone did not say why (CI, stop 31).
    assert not errors, [(r.name, r.getMessage(), getattr(r, "reason", None)) for r in errors]
    assert stopped_s < 2.5, stopped_s


@pytest.mark.asyncio
async def test_ready_is_the_mcu_and_camera_health_is_the_process(
    client: httpx.AsyncClient,
) -> None:
    """The panel and systemd wait for /ready; /health stays 200 while the process lives."""
    deadline = asyncio.get_running_loop().time() + 10.0
    while (r := await client.get("/api/v1/ready")).status_code != 200:
        assert asyncio.get_running_loop().time() < deadline, r.text
        await asyncio.sleep(0.05)
    assert r.json() == {"ready": True, "missing": {}}
    # The MCU's link goes silent (every byte dropped): not ready, still alive.
    fault = {"kind": "link_bytes", "drop_probability": 1.0}
    assert (await client.post("/api/v1/sim/faults", headers=SERVICE, json=fault)).status_code == 200
    deadline = asyncio.get_running_loop().time() + 10.0
    while (r := await client.get("/api/v1/ready")).status_code != 503:
        assert asyncio.get_running_loop().time() < deadline, r.text
        await asyncio.sleep(0.05)
    assert r.json()["ready"] is False and "mcu" in r.json()["missing"], r.text
    assert (await client.get("/api/v1/health")).status_code == 200
    fault["drop_probability"] = 0.0
    await client.post("/api/v1/sim/faults", headers=SERVICE, json=fault)


@pytest.mark.asyncio
async def test_every_refusal_a_route_gives_is_in_its_openapi(client: httpx.AsyncClient) -> None:
    """Each route called without a token, then with the planner's (the lowest role): any
    401, 403 or 409 it answers must be declared for it, in the one error shape."""
    spec = (await client.get("/openapi.json")).json()
    fill = {"{plan_id}": "0123456789ab", "{action}": "start"}
    seen: dict[str, set[str]] = {}
    for path, ops in spec["paths"].items():
        url = path
        for k, v in fill.items():
            url = url.replace(k, v)
        for method, op in ops.items():
            if path in ("/api/v1/stop", "/api/v1/events", "/api/v1/camera/stream.mjpeg"):
                continue  # STOP latches for anyone; streams never end (their 401 is below)
            for headers in ({}, PLANNER):
                r = await client.request(method.upper(), url, headers=headers, json={})
                if r.status_code in (401, 403, 409):
                    assert str(r.status_code) in op["responses"], (method, path, r.status_code)
                    body = r.json()
                    assert isinstance(body["detail"], str), (path, body)
                    assert set(body) <= {"detail", "state", "error_id"}, (path, body)
                    seen.setdefault(str(r.status_code), set()).add(path)
    assert {"401", "403", "409"} <= set(seen), seen  # the probe reached every kind
    ref = "#/components/schemas/ErrorBody"
    for path in ("/api/v1/events", "/api/v1/camera/stream.mjpeg"):
        r = await client.get(path)
        assert r.status_code == 401 and "401" in spec["paths"][path]["get"]["responses"]
    for status, body in spec["paths"]["/api/v1/reset"]["post"]["responses"].items():
        if status in ("401", "403", "409"):
            assert body["content"]["application/json"]["schema"]["$ref"] == ref


@pytest.mark.asyncio
async def test_the_journal_export_documents_its_ndjson(client: httpx.AsyncClient) -> None:
    spec = (await client.get("/openapi.json")).json()
    ok = spec["paths"]["/api/v1/journal/export"]["get"]["responses"]["200"]["content"]
    assert ok["application/x-ndjson"]["schema"]["$ref"] == "#/components/schemas/JournalRecord"
    assert "JournalRecord" in spec["components"]["schemas"]  # the $ref resolves
    r = await client.get("/api/v1/journal/export", headers=PLANNER)
    first = json.loads(r.text.splitlines()[0])
    assert set(first) == set(spec["components"]["schemas"]["JournalRecord"]["properties"])


@pytest.mark.asyncio
async def test_a_method_not_allowed_names_every_method_the_path_serves(
    client: httpx.AsyncClient,
) -> None:
    """405's Allow lists what the path serves (schemathesis ST205): /calibration takes GET
    and POST, /targets only POST; the panel's static mount (GET, HEAD) never answers for
    an API path."""
    r = await client.request("OPTIONS", "/api/v1/calibration")
    assert r.status_code == 405 and r.headers["allow"] == "GET, POST", r.headers
    r = await client.put("/api/v1/targets")
    assert r.status_code == 405 and r.headers["allow"] == "POST", r.headers
    # GET too (the static mount would answer it 404), on a templated path as well.
    r = await client.get("/api/v1/targets")
    assert r.status_code == 405 and r.headers["allow"] == "POST", r.headers
    r = await client.get("/api/v1/plans/abc/approve")
    assert r.status_code == 405 and r.headers["allow"] == "POST", r.headers
    # Not an API path: the panel's own 404.
    assert (await client.get("/no-such-page.html")).status_code == 404


@pytest.mark.asyncio
async def test_a_body_that_is_not_text_is_the_documented_422(client: httpx.AsyncClient) -> None:
    r = await client.post(
        "/api/v1/targets",
        content=b"\xff\xfe\x00",
        headers={**PLANNER, "Content-Type": "application/json"},
    )
    assert r.status_code == 422, r.text
    [err] = r.json()["detail"]
    assert err["loc"] == ["body"] and err["type"] == "json_invalid" and "UTF-8" in err["msg"]


@pytest.mark.parametrize(
    ("path", "body"),
    [
        ("/api/v1/targets", {"frame": "robot", "target_mm": [0.0, 0.0, -30.0]}),
        (
            "/api/v1/targets",
            {"frame": "robot", "target_mm": [0.0, 0.0, -30.0], "entry_mm": [0.0, 0.0, 0.0]},
        ),
        (
            "/api/v1/registration",
            {
                "frame": "scanner_lps",
                "fiducials": [
                    {"robot_mm": [0.0, 0.0, 0.0], "scanner_mm": [1.0, 2.0, 3.0]},
                    {"robot_mm": [50.0, 0.0, 0.0], "scanner_mm": [51.0, 2.0, 3.0]},
                    {"robot_mm": [0.0, 50.0, 0.0], "scanner_mm": [1.0, 52.0, 3.0]},
                ],
                "fle_mm": 0,
            },
        ),
        (
            "/api/v1/electrode-sets",
            {"frame": "robot", "pattern": "row", "count": 0, "centre_mm": [0.0, 0.0, -40.0]},
        ),
    ],
)
@pytest.mark.asyncio
async def test_true_or_false_for_a_number_is_a_422_and_changes_nothing(
    client: httpx.AsyncClient, path: str, body: dict[str, object]
) -> None:
    # Schemathesis's find: "entry_mm": [0, 0, false] was read as 0 and planned a line. Each
    # body below is valid but for one number replaced by false (a zero there is no refusal).
    def with_false(value: object) -> object:
        if isinstance(value, dict):
            return {k: with_false(v) for k, v in value.items()}
        if isinstance(value, list):
            return [*value[:-1], with_false(value[-1])]
        return False if isinstance(value, int | float) else value

    numbers = {k for k, v in body.items() if isinstance(v, list | int | float)}
    before = (await client.get("/api/v1/plans/current", headers=PLANNER)).json()
    journal = (await client.get("/api/v1/journal?limit=1000", headers=PLANNER)).json()["records"]
    for key in sorted(numbers):
        bad = {**body, key: with_false(body[key])}
        r = await client.post(path, headers=CLINICIAN, json=bad)
        assert r.status_code == 422, (key, r.text)
        assert "not true or false" in r.text, r.text
    assert (await client.get("/api/v1/plans/current", headers=PLANNER)).json() == before
    after = (await client.get("/api/v1/journal?limit=1000", headers=PLANNER)).json()["records"]
    assert [r["kind"] for r in after] == [r["kind"] for r in journal]


@pytest.mark.asyncio
async def test_http_has_its_own_loop_and_the_routes_run_on_the_control_loop(
    daemon: Daemon, client: httpx.AsyncClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A crowd's parsing, validation and encoding happen on the API's own loop; what a route
    reads of the procedure is read on the control loop (needled/api/loops.py)."""
    control_thread = threading.get_ident()
    seen: list[int] = []
    health = daemon.component_health

    def recorded() -> dict[str, dict[str, object]]:
        seen.append(threading.get_ident())
        return health()

    monkeypatch.setattr(daemon, "component_health", recorded)
    assert (await client.get("/api/v1/status")).status_code == 200
    assert seen == [control_thread]
    api_loop = daemon.api.loop
    assert api_loop is not None and api_loop is not asyncio.get_running_loop()
    # The API's loop held for a second, as a crowd's work would hold it: the control loop
    # (the MCU link, the watchdogs) goes on meanwhile, and the API answers after.
    api_loop.call_soon_threadsafe(time.sleep, 1.0)
    await asyncio.sleep(0.05)
    answer = asyncio.create_task(client.get("/api/v1/health"))
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    for _ in range(10):
        await asyncio.sleep(0.01)
    assert loop.time() - t0 < 0.6
    assert not answer.done()
    assert (await answer).status_code == 200
    assert daemon.state == "UNCALIBRATED" and not daemon.faults


@pytest.mark.asyncio
async def test_with_http_on_the_control_loop_the_api_works_the_same(
    test_config: config.Config,
) -> None:
    """``[api] own_loop = false``: one loop for all, nothing hops, the same answers."""
    api = test_config.api.model_copy(update={"own_loop": False})
    d = Daemon(test_config.model_copy(update={"api": api}))
    await d.start()
    try:
        assert d.api.loop is None
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{d.api.port}") as c:
            r = await c.post("/api/v1/stop", json={"reason": "patient moved"})
            assert r.status_code == 200 and "patient moved" in r.json()["latched_reason"]
            assert (await c.get("/api/v1/status")).json()["state"] == "ESTOP"
            page = (await c.get("/api/v1/journal?kind=stop.request", headers=PLANNER)).json()
            assert page["records"][-1]["payload"]["reason"] == "patient moved"
    finally:
        await d.stop()


@pytest.mark.asyncio
async def test_stop_latches_before_its_body_has_come(daemon: Daemon) -> None:
    """A STOP whose body never finishes arriving latches at once; the body is waited for
    (at most a second) only for the journal's reason."""
    reader, writer = await asyncio.open_connection("127.0.0.1", daemon.api.port)
    try:
        writer.write(
            b"POST /api/v1/stop HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b'Content-Length: 100\r\n\r\n{"reason": "cut'
        )
        await writer.drain()
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        while daemon.state != "ESTOP" and loop.time() - t0 < 0.8:  # noqa: ASYNC110 - its state
            await asyncio.sleep(0.01)
        assert daemon.state == "ESTOP"  # latched while the body still lacks 85 bytes
        head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5.0)
        assert head.startswith(b"HTTP/1.1 200")
        assert loop.time() - t0 >= 0.8  # answered only once the wait for the body ended
    finally:
        writer.close()
    record = (await daemon.journal.query(kind="stop.request"))[-1].payload
    assert record["reason"] == "STOP (request body unreadable)"
