"""``needled bench planning`` and ``needled bench cpu``: each prints its figures as JSON,
measured from a client in a process of its own against a whole simulated daemon."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import time

import pytest

from needled.bench import cpu, planning

from .bench_output import what_went_wrong

pytestmark = [pytest.mark.slow]


@pytest.mark.timeout(240)
def test_planning_bench_times_rest_submissions(
    no_squaring: None, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = planning.main(["--rows", "nominal", "--requests", "12", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0, what_went_wrong(out)
    row = out["rows"]["nominal"]
    assert row["requests"] == 12 and row["failures"] == [] and row["faults"] == []
    assert 0 < row["reachable"] <= 12  # targets in and around the workspace
    lat = row["latency_ms"]
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    # The daemon's own share, from its Server-Timing header on every request: never more
    # than what the client waited.
    server = row["server_ms"]
    assert server["n"] == 12 and 0 < server["p50"] <= lat["p50"] and server["max"] <= lat["max"]
    assert out["error_model"]["sim_build"]


@pytest.mark.timeout(180)
def test_cpu_bench_measures_the_daemon_apart_from_the_simulator(
    capsys: pytest.CaptureFixture[str],
) -> None:
    rc = cpu.main(["--duration-s", "12", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0, what_went_wrong(out)
    assert out["faults"] == []
    assert 0 < out["daemon_cpu_percent_of_one_core"] < 200
    assert out["sim_cpu_percent_of_one_core"] > 0  # the renderer runs in its own process
    assert 7.5 <= out["measured_wall_s"] <= 10.0
    # The panel's traffic really flowed: frames over MJPEG, the status polls answered.
    panel = out["panel"]
    assert panel["mjpeg_frames"] > 10 and panel["polls_ok"] >= 10 and panel["polls_failed"] == 0
    assert out["camera_fps_processed"] > 5
    # The daemon's memory is in the figures: this process's, now and at its peak.
    assert 50 < out["daemon_rss_mib"] <= out["daemon_peak_rss_mib"]
    # And where its CPU goes, by thread: the vision thread works every frame, and the
    # threads' shares add up to the daemon's (other: ended threads and tick rounding).
    threads = out["daemon_threads_percent_of_one_core"]
    assert threads["needled-vision"] > 0 and "MainThread" in threads
    assert sum(threads.values()) == pytest.approx(out["daemon_cpu_percent_of_one_core"], abs=0.2)
    assert abs(threads["other"]) < 0.5 * out["daemon_cpu_percent_of_one_core"]


@pytest.mark.timeout(240)
def test_abuse_bench_times_stop_under_a_crowd_and_a_flood(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from needled.bench import abuse

    argv = ["--duration-s", "5", "--rest-clients", "6", "--igtl-connections", "40"]
    rc = abuse.main([*argv, "--client-rate-hz", "3", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0, what_went_wrong(out)
    assert set(out["phases"]) == {"crowd", "flood"}
    for name, phase in out["phases"].items():
        assert phase["faults"] == [] and phase["stop_errors"] == [], (name, phase)
        stop = phase["stop_ms"]
        assert stop["n"] >= 3 and 0 < stop["p50"] <= stop["p99"] <= stop["max"], (name, stop)
        # 6 clients at 3 Hz: ~18 requests a second, paced, not as fast as answered.
        assert 5 < phase["requests_per_s"] < 30, (name, phase)
        # Both loops' lag sampled: the control loop's, and the API's own where it is served.
        for lag in (phase["loop_lag_ms"], phase["api_loop_lag_ms"]):
            assert 0 <= lag["p50"] <= lag["p99"] <= lag["max"], (name, phase)
    flood = out["phases"]["flood"]
    # [igtl] max_connections (8) held, the rest of the 40 closed as they arrived.
    assert flood["igtl_connections_opened"] == 40 and flood["igtl_refused"] >= 30, flood
    assert out["setup"]["client_rate_hz"] == 3


@pytest.mark.asyncio
async def test_abuse_bench_times_no_stop_on_its_clients_first_request() -> None:
    # A process's first HTTP request costs its client 107-120 ms of its own code (httpx,
    # httpcore, anyio): timed, it was each phase's slowest STOP, and so its p99.
    from needled.bench import abuse

    seen: list[tuple[int, bytes]] = []  # (connection, request line)
    # Numbered, not id(writer): a closed connection's writer, collected, may lend its id to
    # the next one.
    connections = itertools.count()

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        conn = next(connections)
        with contextlib.suppress(asyncio.IncompleteReadError, ConnectionError):
            await answer(conn, reader, writer)
        writer.close()

    async def answer(conn: int, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while head := await reader.readuntil(b"\r\n\r\n"):
            line = head.split(b"\r\n", 1)[0]
            seen.append((conn, line))
            length = next(
                (
                    int(h.split(b":")[1])
                    for h in head.lower().split(b"\r\n")
                    if h.startswith(b"content-length:")
                ),
                0,
            )
            await reader.readexactly(length)
            body = b'{"state": "ESTOP"}'
            writer.write(b"HTTP/1.1 200 OK\r\ncontent-length: %d\r\n\r\n%s" % (len(body), body))
            await writer.drain()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    stops_ms: list[float] = []
    errors: list[str] = []
    async with server:
        await abuse._stopper(f"http://127.0.0.1:{port}", time.monotonic() + 0.2, stops_ms, errors)
    assert errors == [] and len(stops_ms) == 1
    (warm_conn, warm), *rest = seen
    assert warm.startswith(b"GET /api/v1/health ")
    assert [line.split(b" ")[1] for _, line in rest] == [b"/api/v1/stop", b"/api/v1/reset"]
    # The warm-up's connection is not the one the timed STOP used.
    assert all(conn != warm_conn for conn, _ in rest)
