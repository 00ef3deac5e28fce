from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from needled import config
from needled.daemon import FAULT_TOPIC, Daemon
from needled.journal import JournalError, JournalStore
from needled.sim.device import SimDevice
from needled.supervisor import Supervisor

REPO = Path(__file__).resolve().parents[2]


class CrashingComponent:
    """A component whose background task fails after a moment, like a broken device reader."""

    name = "crasher"

    def __init__(self, supervisor: Supervisor, delay_s: float = 0.05) -> None:
        self._supervisor = supervisor
        self._delay_s = delay_s
        self.stopped = False

    async def start(self) -> None:
        self._supervisor.spawn("crasher.reader", self._read())

    async def _read(self) -> None:
        await asyncio.sleep(self._delay_s)
        raise OSError("device vanished")

    async def stop(self) -> None:
        self.stopped = True


@pytest.mark.asyncio
async def test_health_and_status(client: httpx.AsyncClient) -> None:
    health = (await client.get("/api/v1/health")).json()
    assert health == {"status": "ok", "state": "UNCALIBRATED"}
    status = (await client.get("/api/v1/status")).json()
    assert status["state"] == "UNCALIBRATED" and status["mode"] == "simulation"
    assert status["lifecycle"] == "RUNNING" and status["position_known"] is False
    assert status["fault_reason"] is None
    assert status["components"]["api"]["ok"] and status["components"]["journal"]["ok"]
    assert set(status["loop_lag"]) == {"last_ms", "p50_ms", "p99_ms", "max_ms"}
    assert (await client.get("/docs")).status_code == 200
    assert "/api/v1/status" in (await client.get("/openapi.json")).json()["paths"]


@pytest.mark.asyncio
async def test_simulated_mcu_connects_over_its_pty(daemon: Daemon) -> None:
    for _ in range(100):
        motion = daemon.component_health()["motion"]
        if motion["ok"]:
            break
        await asyncio.sleep(0.05)
    assert motion["ok"] and motion["detail"] == "connected"
    assert motion["calibrated"] is False  # no encoder: unknown until calibrated
    # The simulator is a device of its own: a pseudo-terminal, reached through its path.
    assert daemon.sim is not None and daemon.sim.pid not in (None, os.getpid())
    pty = await asyncio.to_thread(os.path.realpath, daemon.sim.motion_port)
    assert pty.startswith("/dev/pts/")


@pytest.mark.asyncio
async def test_loop_lag_probe_sees_a_blocked_loop(
    daemon: Daemon, client: httpx.AsyncClient
) -> None:
    await asyncio.sleep(0.15)
    time.sleep(0.12)  # noqa: ASYNC251 - block the loop on purpose; the probe must see it
    await asyncio.sleep(0.15)
    lag = (await client.get("/api/v1/status")).json()["loop_lag"]
    assert lag["max_ms"] >= 60.0
    metrics = (await client.get("/metrics")).text
    assert "needled_loop_lag_max_ms" in metrics and "needled_up 1.0" in metrics


@pytest.mark.asyncio
async def test_crashing_task_latches_fault_and_daemon_keeps_serving(
    test_config: config.Config,
) -> None:
    d = Daemon(test_config)
    crasher = CrashingComponent(d.supervisor)
    d.components.append(crasher)
    faults = d.bus.subscribe(FAULT_TOPIC.name)
    await d.start()
    try:
        event = await asyncio.wait_for(faults.get(), 2.0)
        assert event.payload.source == "crasher.reader"
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{d.api.port}") as c:
            status = (await c.get("/api/v1/status")).json()
            assert status["state"] == "FAULT"
            assert status["fault_reason"] == "crasher.reader: OSError: device vanished"
            assert status["components"]["crasher"]["ok"] is False
            # latched: still FAULT a moment later, and still serving
            await asyncio.sleep(0.1)
            assert (await c.get("/api/v1/health")).json()["state"] == "FAULT"
            metrics = (await c.get("/metrics")).text
            assert "needled_fault_latched 1.0" in metrics
    finally:
        await d.stop()
    assert crasher.stopped
    store = JournalStore(test_config.journal.path)
    store.open()
    kinds = [r.kind for r in store.iter_all()]
    assert kinds == [
        "daemon.start",
        "procedure.transition",
        "shutdown",
        "daemon.halted",
        "daemon.stop",
    ]
    store.close()


@pytest.mark.asyncio
async def test_task_that_returns_early_is_a_fault_too(test_config: config.Config) -> None:
    d = Daemon(test_config)
    await d.start()
    try:

        async def quits() -> None:
            await asyncio.sleep(0)

        d.supervisor.spawn("quitter", quits())
        await asyncio.sleep(0.05)
        assert d.state == "FAULT" and d.lifecycle == "RUNNING"
        assert d.faults[0].reason == "task exited unexpectedly"
    finally:
        await d.stop()


@pytest.mark.asyncio
async def test_failed_start_component_is_not_stopped_and_start_raises(
    test_config: config.Config,
) -> None:
    class Broken:
        name = "broken"

        async def start(self) -> None:
            raise RuntimeError("no camera")

        async def stop(self) -> None:
            raise AssertionError("never started, must not be stopped")

    d = Daemon(test_config, extra_components=[Broken()])
    with pytest.raises(RuntimeError, match="no camera"):
        await d.start()
    await d.stop()
    assert d.lifecycle == "STOPPED"


@pytest.mark.asyncio
async def test_the_api_is_built_before_the_mcu_link_starts(
    test_config: config.Config, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Built after the link's IDENTIFY, FastAPI's app and uvicorn's loading (~0.5 s of the
    # loop here) kept the heartbeat from running past the MCU's 500 ms watchdog.
    d = Daemon(test_config)
    motion = next(c for c in d.components if c.name == "motion")
    seen: list[bool] = []
    start = motion.start

    async def recording_start() -> None:
        seen.append(d.api is not None and d.api._config.loaded)
        await start()

    monkeypatch.setattr(motion, "start", recording_start)
    await d.start()
    try:
        assert seen == [True]
    finally:
        await d.stop()


@pytest.mark.asyncio
async def test_busy_port_fails_start_clearly(test_config: config.Config) -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
        cfg = test_config.model_copy(update={"api": config.ApiConfig(port=port)})
        d = Daemon(cfg)
        with pytest.raises(RuntimeError, match=f"cannot listen on 127.0.0.1:{port}"):
            await d.start()
        await d.stop()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_run_serves_health_quickly_and_exits_0_on_signal(tmp_path: Path, sig: int) -> None:
    port = _free_port()
    cfg_file = tmp_path / "c.toml"
    # Every section has safe defaults, so a file naming only what differs is a full config
    # (but for a token: a daemon no client could even STOP is refused).
    cfg_file.write_text(
        f"[api]\nport = {port}\n[view]\nenabled = false\n[igtl]\nenabled = false\n"
        f'[journal]\npath = "{tmp_path / "j.sqlite3"}"\n'
        f'[[auth.tokens]]\nrole = "planner"\nsha256 = "{"0" * 64}"\n'
    )
    start = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "needled", "--config", str(cfg_file), "run"],
        cwd=REPO,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    try:
        while True:
            assert time.monotonic() - start < 10.0, "health not up within 10 s"
            try:
                r = httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=0.5)
                if r.status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.1)
        # Alive is not ready: /ready waits for the MCU and the (simulated) camera.
        while (
            r := httpx.get(f"http://127.0.0.1:{port}/api/v1/ready", timeout=1.0)
        ).status_code != 200:
            assert r.status_code == 503 and r.json()["missing"], r.text
            assert time.monotonic() - start < 30.0, f"not ready within 30 s: {r.text}"
            time.sleep(0.1)
        assert r.json() == {"ready": True, "missing": {}}
        proc.send_signal(sig)
        t_sig = time.monotonic()
        rc = proc.wait(timeout=10)
        stop_s = time.monotonic() - t_sig
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.stderr is not None
    err = proc.stderr.read()
    assert rc == 0, err
    assert stop_s < 5.0
    # "needled ready" may not be logged yet: the announcer polls, /ready answers at once.
    assert "needled serving" in err and "stop requested" in err


@pytest.mark.asyncio
async def test_daemon_serves_the_3d_view_from_the_urdf(test_config: config.Config) -> None:
    port = _free_port()
    cfg = test_config.model_copy(update={"view": config.ViewConfig(enabled=True, port=port)})
    d = Daemon(cfg)
    await d.start()
    try:
        health = d.component_health()
        assert health["kinematics"]["ok"] and health["view"]["ok"]
        async with httpx.AsyncClient() as c:
            assert (await c.get(f"http://127.0.0.1:{port}/")).status_code == 200
        d._view_request("stop", {})  # the view's STOP button, as handed over from viser
        await asyncio.sleep(0.05)
        assert d.state == "ESTOP"
    finally:
        await d.stop()


@pytest.mark.asyncio
async def test_a_journal_failure_latches_fault_through_the_one_shutdown_path(
    daemon: Daemon,
) -> None:
    journal = daemon.journal
    await journal._run(journal._store.close)  # the disk went away under the daemon
    try:
        with pytest.raises(JournalError):
            await journal.append("test.record", {})
        await asyncio.sleep(0.05)
        assert daemon.state == "FAULT"
        assert daemon.service.machine.latched_reason is not None
        assert daemon.service.machine.latched_reason.startswith("journal: ")
        # Tripped once: the shutdown's own record failing did not trip it again.
        await daemon.service.shutdown.settled()
        assert daemon.service.shutdown.trips == 1
        assert daemon.service.shutdown.journal_errors == 1
    finally:
        await journal._run(journal._store.open)


@pytest.mark.asyncio
async def test_a_failed_start_still_stops_every_channel_before_letting_go(
    test_config: config.Config,
) -> None:
    """A component after motion fails to start: the stop that follows STOPs every channel
    and waits for the MCU to report still before the port closes."""

    class FailsAfterTheMcuIsUp:
        name = "late"
        daemon: Daemon

        async def start(self) -> None:
            stack = self.daemon.motion.stack
            assert stack is not None
            await stack.link.wait_connected(5.0)
            raise RuntimeError("late component cannot start")

        async def stop(self) -> None:
            return None

    late = FailsAfterTheMcuIsUp()
    d = Daemon(test_config, extra_components=[late])
    late.daemon = d
    with pytest.raises(RuntimeError, match="late component"):
        await d.start()
    # Keep the simulated robot switched on after the daemon goes, to look at its MCU.
    assert d.sim is not None and d.sim.client is not None
    d.sim.started_here = False
    await d.stop()
    store = JournalStore(test_config.journal.path)
    store.open()
    halted = [r.payload for r in store.iter_all() if r.kind == "daemon.halted"]
    store.close()
    assert halted == [{"mcu_still": True}]
    again = SimDevice(test_config, None)
    await again.start()
    try:
        assert (await again.client.truth())["moving_mask"] == 0  # type: ignore[union-attr]
    finally:
        again.started_here = True
        await again.stop()


@pytest.mark.asyncio
async def test_the_daemon_hands_the_gil_over_at_its_interval_and_restores_python_s(
    test_config: config.Config,
) -> None:
    before_s = sys.getswitchinterval()
    daemon_cfg = test_config.daemon.model_copy(update={"gil_switch_interval_ms": 2.0})
    d = Daemon(test_config.model_copy(update={"daemon": daemon_cfg}))
    await d.start()
    try:
        assert sys.getswitchinterval() == pytest.approx(0.002)
    finally:
        await d.stop()
    assert sys.getswitchinterval() == before_s


@pytest.mark.asyncio
async def test_a_stop_before_the_mcu_ever_answers_sends_no_stop_and_says_so(
    test_config: config.Config, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Stopped before its MCU first answered (seen in CI: a stop right after the start, on a
    slow machine): no STOP is tried and none is reported lost; the journal says the MCU was
    not seen still, and the warning says why."""
    import logging

    motion = test_config.motion.model_copy(update={"port": str(tmp_path / "no-such-tty")})
    cfg = test_config.model_copy(
        update={"sim": test_config.sim.model_copy(update={"enabled": False}), "motion": motion}
    )
    d = Daemon(cfg)
    await d.start()
    assert d.motion.stack is not None and d.motion.stack.link.session == 0
    with caplog.at_level(logging.WARNING):
        await d.stop()
    errors = [(r.name, r.getMessage()) for r in caplog.records if r.levelno >= logging.ERROR]
    assert not errors, errors
    assert any("never connected" in r.getMessage() for r in caplog.records)
    store = JournalStore(cfg.journal.path)
    store.open()
    halted = [r.payload for r in store.iter_all() if r.kind == "daemon.halted"]
    store.close()
    assert halted == [{"mcu_still": False}]
