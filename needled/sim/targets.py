"""MCU targets on a pseudo-terminal, for the conformance suite and the link bench.

Every target offers the same surface: :attr:`port_path` (connect there as to
/dev/ttyACM0), :meth:`set_estop`, :meth:`reset` and :attr:`valve_log` (every valve-byte
change seen, as (target ms, byte)). Targets: ``sim`` (the simulated MCU in this process),
``simavr`` (the AVR build in simavr, via firmware/sim/harness) and ``host`` (the portable
core built for this machine, firmware/build/host/fw_pty).
"""

from __future__ import annotations

import asyncio
import contextlib
import pathlib
import shutil
import subprocess

import numpy as np

from needled.sim.mcu import SimMcu
from needled.sim.motors import SimMotors
from needled.sim.settings import SimMotorsConfig

FIRMWARE_DIR = pathlib.Path(__file__).resolve().parents[2] / "firmware"
ELF = FIRMWARE_DIR / "build" / "needled.elf"
HARNESS = FIRMWARE_DIR / "build" / "sim" / "harness"
HOST_FW = FIRMWARE_DIR / "build" / "host" / "fw_pty"


def build_firmware(kind: str) -> str | None:
    """Build what target ``kind`` needs with make; returns None or why it cannot be built."""
    if shutil.which("make") is None:
        return "make not installed"
    if kind == "simavr":
        for tool in ("avr-g++", "avr-objcopy"):
            if shutil.which(tool) is None:
                return f"{tool} not installed (Debian gcc-avr, binutils-avr, avr-libc)"
        if not pathlib.Path("/usr/include/simavr/sim_avr.h").exists():
            return "simavr headers not installed (Debian libsimavr-dev, libsimavrparts1)"
        targets = ["all", "simavr"]
    elif kind == "host":
        if shutil.which("g++") is None:
            return "g++ not installed"
        targets = ["host"]
    else:
        raise ValueError(kind)
    r = subprocess.run(
        ["make", "-C", str(FIRMWARE_DIR), *targets], capture_output=True, text=True, check=False
    )
    if r.returncode != 0:
        return f"make {' '.join(targets)} failed: {r.stderr[-2000:]}"
    return None


class SimTarget:
    """The simulated MCU on a pty, in this event loop."""

    name = "sim"

    def __init__(self, seed: int = 1, config: SimMotorsConfig | None = None) -> None:
        cfg = config or SimMotorsConfig()
        rng = np.random.default_rng(seed)
        self.mcu = SimMcu(cfg, rng, SimMotors.of_default_robot(cfg, rng))
        self.valve_log: list[tuple[int, int]] = []
        self.port_path = ""

    async def start(self) -> None:
        await self.mcu.start()
        assert self.mcu.port_path is not None
        self.port_path = self.mcu.port_path
        self.mcu.valve_listeners.append(lambda ms, v: self.valve_log.append((ms, v)))

    async def stop(self) -> None:
        await self.mcu.stop()

    def set_estop(self, pressed: bool) -> None:
        self.mcu.set_estop(pressed)

    def reset(self) -> None:
        self.mcu.reset()


class ProcessTarget:
    """A firmware build in a child process that prints ``PTY <path>`` (simavr or host)."""

    def __init__(self, name: str, elf: pathlib.Path = ELF) -> None:
        if name not in ("simavr", "host"):
            raise ValueError(name)
        self.name = name
        self._elf = elf
        self.valve_log: list[tuple[int, int]] = []
        self.port_path = ""
        self._proc: asyncio.subprocess.Process | None = None
        self._reader: asyncio.Task[None] | None = None

    async def start(self) -> None:
        argv = [str(HARNESS), str(self._elf)] if self.name == "simavr" else [str(HOST_FW)]
        self._proc = await asyncio.create_subprocess_exec(
            *argv,
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.DEVNULL,
        )
        assert self._proc.stdout is not None
        while True:
            line = (await asyncio.wait_for(self._proc.stdout.readline(), 10)).decode()
            if not line:
                raise RuntimeError(f"{self.name} target exited before opening its pty")
            if line.startswith("PTY "):
                self.port_path = line.split()[1]
                break
        self._reader = asyncio.create_task(self._read_valves(), name=f"{self.name}.valves")

    async def _read_valves(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        while line := await self._proc.stdout.readline():
            parts = line.decode().split()
            if len(parts) == 3 and parts[0] == "V":
                self.valve_log.append((int(parts[1]), int(parts[2], 16)))

    def _send(self, cmd: str) -> None:
        assert self._proc is not None and self._proc.stdin is not None
        self._proc.stdin.write(cmd.encode() + b"\n")

    def set_estop(self, pressed: bool) -> None:
        self._send(f"estop {int(pressed)}")

    def reset(self) -> None:
        self._send("reset")

    async def stop(self) -> None:
        if self._proc is None:
            return
        with contextlib.suppress(ProcessLookupError, BrokenPipeError, ConnectionResetError):
            self._send("quit")
        try:
            await asyncio.wait_for(self._proc.wait(), 3)
        except TimeoutError:
            self._proc.kill()
            await self._proc.wait()
        if self._reader is not None:
            self._reader.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._reader
        self._proc = None


Target = SimTarget | ProcessTarget


def make_target(name: str, seed: int = 1) -> Target:
    return SimTarget(seed) if name == "sim" else ProcessTarget(name)
