"""A needled daemon in its own process, as systemd runs it: the shipped config with this
test's ports and journal, driven over REST, killed or signalled like a real one."""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

from needled.bench import simrun
from needled.sim.paths import SimPaths

REPO = Path(__file__).resolve().parents[2]
CLINICIAN = {"Authorization": "Bearer clinician-dev"}
PLANNER = {"Authorization": "Bearer planner-dev"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_config(folder: Path, api_port: int, igtl_port: int) -> Path:
    """The shipped config.toml with this test's ports and journal; paths made absolute."""
    text = (REPO / "config.toml").read_text()
    subs = [
        (r"(?m)^port = 8470$", f"port = {api_port}"),
        (r"(?m)^port = 18944$", f"port = {igtl_port}"),
        (r'(?m)^static_dir = "static"$', f'static_dir = "{REPO / "static"}"'),
        (r'(?m)^path = "var/journal.sqlite3"$', f'path = "{folder / "journal.sqlite3"}"'),
        (r'(?m)^urdf_path = "urdf/', f'urdf_path = "{REPO}/urdf/'),
        (r"(?ms)^(\[view\][^\[]*?)^enabled = true$", r"\1enabled = false"),
        # These daemons test processes, signals and restarts, each calibrating many times:
        # squaring the coupled pairs (10-20 s a calibration) is tested in test_squaring.py.
        (r"(?m)^square_overdrive_steps = 6$", "square_overdrive_steps = 0"),
        # ... and zero every joint at once (the shipped order is tested in test_calibrate.py
        # and run by the benches; see tests/conftest.py).
        (
            r"(?m)^calibration_order = .*$",
            'calibration_order = [["Joint_0", "Joint_1_1", "Joint_3_1", "Joint_1_2"]]',
        ),
    ]
    for pattern, repl in subs:
        text, n = re.subn(pattern, repl, text, count=1)
        assert n == 1, f"config.toml no longer has {pattern!r}"
    path = folder / "needled.toml"
    path.write_text(text)
    return path


def _running(pid: int) -> bool:
    """Alive and not a zombie (an orphan's parent may never reap it in a container)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


class DaemonProcess:
    """``needled run`` in a child process; ``kill()`` is SIGKILL (kill -9)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.api_port = free_port()
        self.igtl_port = free_port()
        self.config = write_config(folder, self.api_port, self.igtl_port)
        self.proc: subprocess.Popen[str] | None = None
        self.base_url = f"http://127.0.0.1:{self.api_port}"

    def _spawn(self) -> subprocess.Popen[str]:
        with (self.folder / "stderr.log").open("a") as log:
            return subprocess.Popen(
                [sys.executable, "-m", "needled", "--config", str(self.config), "run"],
                cwd=REPO,
                stdout=subprocess.DEVNULL,
                stderr=log,
                text=True,
                env={**os.environ, "PYTHONPATH": str(REPO)},
            )

    async def start(self, timeout_s: float = 60.0) -> None:
        self.proc = self._spawn()
        async with httpx.AsyncClient(base_url=self.base_url, timeout=2.0) as c:
            async with asyncio.timeout(timeout_s):
                while True:
                    assert self.proc.poll() is None, self.log_tail()
                    try:
                        # Ready, not only alive: the MCU identified and the camera
                        # streaming, so a calibration asked for next is accepted.
                        if (await c.get("/api/v1/ready")).status_code == 200:
                            return
                    except httpx.TransportError:
                        pass
                    await asyncio.sleep(0.2)

    def log_tail(self, lines: int = 30) -> str:
        path = self.folder / "stderr.log"
        return "\n".join(path.read_text().splitlines()[-lines:]) if path.exists() else ""

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def terminate(self, timeout_s: float = 30.0) -> int:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout_s)

    def ensure_dead(self) -> None:
        """The daemon and the simulator it left running (a kill -9 leaves it on, as it
        would leave a robot): both gone when the test ends."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        paths = SimPaths(self.folder / "sim")
        endpoint = paths.read_endpoint()
        if endpoint is not None:
            # Switched off as a robot is: SIGTERM (its world saved, its frame ring removed),
            # SIGKILL only if it does not go.
            pid = int(endpoint["pid"])
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGTERM)
                for _ in range(100):
                    if not _running(pid):
                        break
                    time.sleep(0.05)
                else:
                    os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(FileNotFoundError):
            paths.frames.unlink()

    def sim_pid(self) -> int | None:
        endpoint = SimPaths(self.folder / "sim").read_endpoint()
        return None if endpoint is None else int(endpoint["pid"])

    def client(self) -> httpx.AsyncClient:
        return httpx.AsyncClient(base_url=self.base_url, timeout=20.0)


async def state(c: httpx.AsyncClient) -> str:
    return str((await c.get("/api/v1/procedure", headers=PLANNER)).json()["state"])


async def wait_state(c: httpx.AsyncClient, leave: str, timeout_s: float = 90.0) -> str:
    async with asyncio.timeout(timeout_s):
        while (now := await state(c)) == leave:  # noqa: ASYNC110 - another process's state
            await asyncio.sleep(0.1)
    return now


async def why(c: httpx.AsyncClient) -> str:
    """The daemon's state and, latched in FAULT, its cause: what a failed wait says (and
    what the rerun policy in tests/conftest.py reads)."""
    status = (await c.get("/api/v1/status")).json()
    late = (await c.get("/api/v1/sim/truth", headers=PLANNER)).json()["lateness"]
    lateness = simrun.describe_lateness(status["loop_lag"]["max_ms"], late)
    return f"{status['state']}: {status['fault_reason'] or 'no fault'} ({lateness})"


async def start_calibration(c: httpx.AsyncClient) -> None:
    # No retry: a daemon that said it is ready (/ready, DaemonProcess.start) has a camera.
    r = await c.post("/api/v1/calibration", headers=CLINICIAN)
    assert r.status_code == 202, r.text


async def calibrate(c: httpx.AsyncClient) -> None:
    await start_calibration(c)
    assert await wait_state(c, "CALIBRATING") == "READY", await why(c)


async def plan(
    c: httpx.AsyncClient,
    target_mm: tuple[float, float, float],
    entry_mm: tuple[float, float, float] | None = None,
) -> dict[str, Any]:
    body: dict[str, Any] = {"frame": "robot", "target_mm": target_mm}
    if entry_mm is not None:
        body["entry_mm"] = entry_mm
    r = await c.post("/api/v1/targets", headers=PLANNER, json=body)
    assert r.status_code == 200 and r.json()["reachable"], r.text
    return dict(r.json())


async def approve(c: httpx.AsyncClient, plan_id: str) -> None:
    r = await c.post(f"/api/v1/plans/{plan_id}/approve", headers=CLINICIAN)
    assert r.status_code == 202, r.text


async def insertion(c: httpx.AsyncClient, action: str) -> None:
    r = await c.post(f"/api/v1/insertion/{action}", headers=CLINICIAN)
    assert r.status_code == 200, r.text
