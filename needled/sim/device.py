"""The simulator as the daemon sees it: a device it finds running or switches on.

``SimDevice.start()`` attaches to the simulator serving the state folder (one left running
by ``needled sim``, or one that outlived a kill -9 of the last daemon) or starts one in a
new session, and waits until it serves. The daemon then opens the simulator's MCU and
camera exactly as it opens hardware (``motion_port``, ``frames_path``) and keeps one
control connection, whose presence tells a simulator it started that a daemon still wants
it. ``stop()`` switches off a simulator the daemon started (its world is saved first) and
leaves one it found running.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import logging
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from needled.config import Config
from needled.sim.control import SimClient, SimError
from needled.sim.paths import SimPaths, write_atomic

log = logging.getLogger("needled.sim")

START_TIMEOUT_S = 60.0


def state_folder(cfg: Config) -> Path:
    """``[sim] state_dir`` (relative to the config's folder), else ``sim`` beside the journal."""
    d = cfg.sim.state_dir
    if d is None:
        return cfg.journal.path.parent / "sim"
    return d


class SimDevice:
    name = "sim"

    def __init__(self, cfg: Config, base_dir: Path | None) -> None:
        self._cfg = cfg
        self._base_dir = base_dir
        folder = state_folder(cfg)
        if not folder.is_absolute():
            folder = (base_dir or Path.cwd()) / folder
        self.paths = SimPaths(folder.resolve())
        self.client: SimClient | None = None
        self.pid: int | None = None
        self.started_here = False
        self._proc: subprocess.Popen[bytes] | None = None

    @property
    def motion_port(self) -> str:
        return str(self.paths.tty)

    @property
    def frames_path(self) -> str:
        return str(self.paths.frames)

    async def start(self) -> None:
        endpoint = self.paths.read_endpoint()
        if endpoint is None:
            self._spawn()
            endpoint = await self._wait_endpoint()
        client = SimClient(endpoint["control_host"], int(endpoint["control_port"]))
        hello = await client.request("hello")
        self.client, self.pid = client, int(hello["pid"])
        # A simulator that exits when orphaned was started by a daemon: this one owns it now.
        self.started_here = hello.get("orphan_timeout_s") is not None
        log.info(
            "simulator attached",
            extra={
                "pid": self.pid,
                "restored": hello.get("restored"),
                "spawned": self._proc is not None,
            },
        )

    def _spawn(self) -> None:
        self.paths.folder.mkdir(parents=True, exist_ok=True)
        spec = self.paths.folder / "config.json"
        write_atomic(
            spec,
            json.dumps(
                {
                    "config": self._cfg.model_dump(mode="json"),
                    "base_dir": str(self._base_dir) if self._base_dir else None,
                }
            ),
        )
        with open(self.paths.log, "ab") as out:
            # A session of its own: a signal to the daemon's process group (Ctrl-C, a kill
            # of the unit's main process) does not reach the robot's world.
            self._proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "needled",
                    "sim",
                    "--spec",
                    str(spec),
                    "--orphan-timeout-s",
                    str(self._cfg.sim.orphan_timeout_s),
                ],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=out,
                start_new_session=True,
            )

    async def _wait_endpoint(self) -> dict[str, Any]:
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            endpoint = self.paths.read_endpoint()
            if endpoint is not None:
                return endpoint
            if self._proc is not None and self._proc.poll() is not None:
                raise RuntimeError(
                    f"the simulator exited with {self._proc.returncode} before serving "
                    f"(see {self.paths.log})"
                )
            await asyncio.sleep(0.05)
        raise RuntimeError(f"the simulator did not serve within {START_TIMEOUT_S:.0f} s")

    @property
    def spawned(self) -> bool:
        """Whether this object started the simulator process (not found it running)."""
        return self._proc is not None

    async def detach(self) -> None:
        """Let go of the simulator, leaving it as it is (a tool beside a running daemon)."""
        client, self.client = self.client, None
        if client is not None:
            await client.close()

    async def stop(self) -> None:
        client, self.client = self.client, None
        if client is None:
            return
        if self.started_here:
            with contextlib.suppress(SimError):
                await client.request("shutdown")
            await self._wait_exit(5.0)
        await client.close()

    async def _wait_exit(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._proc is not None:
                if self._proc.poll() is not None:
                    return
            elif self.paths.read_endpoint() is None:
                return
            await asyncio.sleep(0.02)
        log.warning("simulator did not exit in time", extra={"pid": self.pid})

    def health(self) -> dict[str, Any]:
        return {"ok": self.client is not None, "detail": f"simulator pid {self.pid}"}


def main(argv: list[str]) -> int:
    """``needled sim``: the simulator in the foreground (``--spec``: started by a daemon)."""
    import argparse

    from needled import config, logs, realtime
    from needled.sim.world import SimWorld

    ap = argparse.ArgumentParser(prog="needled sim", description="run the simulated robot")
    ap.add_argument("--config", default=None, help="config file (default as for needled run)")
    ap.add_argument("--spec", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--orphan-timeout-s", type=float, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.spec:
        data = json.loads(Path(args.spec).read_text())
        cfg = config.Config.model_validate(data["config"])
        base = Path(data["base_dir"]) if data["base_dir"] else None
    else:
        try:
            cfg, path = config.load(args.config)
        except config.ConfigError as exc:
            print(f"needled sim: {exc}", file=sys.stderr)
            return 2
        base = path.parent
    logs.setup(cfg.daemon.log_level)
    # The simulator is another device, not part of the control loop: never its priority.
    realtime.reset_to_normal()
    # OpenCV on one thread, set before any OpenCV call and so before the camera process is
    # forked: its pool split millisecond operations over the cores with workers spinning
    # between them (4-12 % of a core at 30 fps, measured). Set in the forked camera itself,
    # it hung whenever this process's pool already had workers (fork keeps none of them).
    import cv2

    cv2.setNumThreads(1)
    device = SimDevice(cfg, base)
    endpoint = device.paths.read_endpoint()
    if endpoint is not None:
        print(f"needled sim: already running (pid {endpoint['pid']})", file=sys.stderr)
        return 1
    world = SimWorld(cfg, base, device.paths, args.orphan_timeout_s)
    # The world's heap (its robot models, kinematics) is built once: frozen out of the
    # collector, so the MCU clock's loop never waits on a full collection sweeping it (as
    # the daemon does, needled/daemon.py).
    gc.collect()
    gc.freeze()
    asyncio.run(world.run())
    return 0
