"""The firmware's behaviour is written once in C (firmware/src/core.cpp) and ported once to
Python (mcu_logic.py, the simulated MCU). This module keeps the port honest: it draws
scripted sessions (sequenced commands with random arguments, duplicates, damaged frames,
garbage, frames split across reads, the e-stop, host silence past the watchdog, resets)
and runs each through both, the C core through its script host build
(firmware/build/host/fw_script), comparing every transmitted byte and every valve change.

A script is a list of steps: ``("init", cause, boot_id)``, ``("rx", bytes)``, ``("ticks", from_ms,
to_ms, estop)``. Each step's output is the valve changes during it and the bytes queued.
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

import numpy as np

from needled.motion import protocol as proto
from needled.motion import protocol_table as T
from needled.motion.framing import cobs_encode, crc16
from needled.sim.mcu_logic import McuLogic
from needled.sim.targets import FIRMWARE_DIR

SCRIPT_HOST = FIRMWARE_DIR / "build" / "host" / "fw_script"
Step = tuple[Any, ...]
Output = tuple[tuple[tuple[int, int], ...], bytes]


def draw_session(rng: np.random.Generator, events: int = 120) -> list[Step]:
    """One session: connect, then ``events`` random host actions with time between them."""
    boot_id = int(rng.integers(0, 0x10000))
    steps: list[Step] = [("init", T.RESET_CAUSES["POWER_ON"], boot_id)]
    now = 0
    seq = 0
    last_frame = b""

    def ticks(ms: int, estop: int = 0, beats: bool = True) -> None:
        """Time passing; a live host's heartbeat every 100 ms unless ``beats`` is off."""
        nonlocal now
        while ms > 0:
            chunk = min(ms, 100) if beats else ms
            steps.append(("ticks", now + 1, now + chunk, estop))
            now += chunk
            ms -= chunk
            if beats and ms > 0:
                steps.append(("rx", frame("HEARTBEAT", 0)))

    def frame(name: str, s: int, **fields: int) -> bytes:
        return proto.pack_frame(proto.SPECS[name].id, s, proto.body(name, **fields))[0]

    def send(name: str, **fields: int) -> bytes:
        nonlocal seq, last_frame
        if proto.SPECS[name].id >= 0x10 or name == "IDENTIFY":
            seq = (seq + 1) & 0xFFFF
        data, _ = proto.pack_frame(proto.SPECS[name].id, seq, proto.body(name, **fields))
        steps.append(("rx", data))
        last_frame = data
        return data

    def connect() -> None:
        """As the daemon does: IDENTIFY, then every channel's limits."""
        send("IDENTIFY", host_protocol_version=T.PROTOCOL_VERSION)
        ticks(2)
        for c in range(T.CHANNELS):
            send(
                "SET_LIMITS", channel=c, min_steps=-300, max_steps=300, max_rate_chz=T.MAX_RATE_CHZ
            )
            ticks(1)

    ticks(int(rng.integers(1, 40)))
    connect()
    for _ in range(events):
        ch = int(rng.integers(0, T.CHANNELS))
        kind = rng.choice(
            [
                "move",
                "stop",
                "zero",
                "limits",
                "clear",
                "beat",
                "dup",
                "damaged",
                "garbage",
                "split",
                "estop",
                "silence",
                "reset",
                "identify",
            ],
            p=[0.22, 0.07, 0.05, 0.07, 0.05, 0.2, 0.06, 0.06, 0.04, 0.05, 0.03, 0.03, 0.02, 0.05],
        )
        if kind == "move":
            send(
                "MOVE",
                channel=ch,
                target_steps=int(rng.integers(-120, 121)),
                rate_chz=int(rng.integers(1, T.MAX_RATE_CHZ + 1)),
            )
        elif kind == "stop":
            send("STOP", channel_mask=int(rng.integers(1, 256)))
        elif kind == "zero":
            send("SET_ZERO", channel=ch, position_steps=int(rng.integers(-100, 101)))
        elif kind == "limits":
            lo = int(rng.integers(-200, 1))
            send(
                "SET_LIMITS",
                channel=ch,
                min_steps=lo,
                max_steps=lo + int(rng.integers(0, 400)),
                max_rate_chz=int(rng.integers(1, T.MAX_RATE_CHZ + 1)),
            )
        elif kind == "clear":
            send("CLEAR_FAULTS")
        elif kind == "beat":
            send("HEARTBEAT")
        elif kind == "dup" and last_frame:
            steps.append(("rx", last_frame))  # a retransmit: same seq, same bytes
        elif kind == "damaged" and last_frame:
            bad = bytearray(last_frame)
            bad[int(rng.integers(0, len(bad) - 1))] ^= 1 << int(rng.integers(0, 8))
            steps.append(("rx", bytes(bad)))
        elif kind == "garbage" and rng.random() < 0.3:
            # An intact frame one byte longer than any frame may be: dropped, not answered.
            head = bytes([proto.SPECS["MOVE"].id, seq & 0xFF, seq >> 8])
            raw = head + bytes(T.MAX_FRAME_BYTES - 4)
            raw += crc16(raw).to_bytes(2, "little")
            steps.append(("rx", cobs_encode(raw) + b"\x00"))
        elif kind == "garbage":
            steps.append(("rx", bytes(rng.integers(0, 256, int(rng.integers(1, 40))).tolist())))
        elif kind == "split":
            data = send("HEARTBEAT")
            steps.pop()
            cut = int(rng.integers(1, len(data)))
            steps.append(("rx", data[:cut]))
            ticks(int(rng.integers(1, 5)))
            steps.append(("rx", data[cut:]))
        elif kind == "estop":
            ticks(int(rng.integers(5, 60)), estop=1)
            ticks(int(rng.integers(1, 30)))
            send("CLEAR_FAULTS")
        elif kind == "silence":
            ticks(T.HOST_WATCHDOG_MS + int(rng.integers(1, 200)), beats=False)
            send("CLEAR_FAULTS")
        elif kind == "reset":
            boot_id = (boot_id + 1) & 0xFFFF
            steps.append(("init", T.RESET_CAUSES["EXTERNAL"], boot_id))
            now = 0
            ticks(int(rng.integers(1, 20)))
            connect()
        elif kind == "identify":
            connect()
        ticks(int(rng.integers(1, 400)))
    return steps


def run_python(steps: list[Step]) -> list[Output]:
    logic = McuLogic(T.RESET_CAUSES["POWER_ON"])
    out: list[Output] = []
    for step in steps:
        changes: list[tuple[int, int]] = []
        if step[0] == "init":
            logic = McuLogic(int(step[1]), boot_id=int(step[2]))
        elif step[0] == "rx":
            logic.rx(bytes(step[1]))
        else:
            _, first, last, estop = step
            valves = logic.valves()
            for ms in range(first, last + 1):
                logic.tick(ms, bool(estop))
                now = logic.valves()
                if now != valves:
                    changes.append((ms, now))
                valves = now
        tx = b"".join(logic.tx)
        logic.tx.clear()
        out.append((tuple(changes), tx))
    return out


def run_c(steps: list[Step], host: Path = SCRIPT_HOST) -> list[Output]:
    lines = []
    for step in steps:
        if step[0] == "init":
            lines.append(f"init {int(step[1])} {int(step[2])}")
        elif step[0] == "rx":
            lines.append(f"rx {bytes(step[1]).hex()}")
        else:
            lines.append(f"ticks {step[1]} {step[2]} {step[3]}")
    r = subprocess.run(
        [str(host)], input="\n".join(lines) + "\n", capture_output=True, text=True, check=True
    )
    out: list[Output] = []
    changes: list[tuple[int, int]] = []
    for line in r.stdout.splitlines():
        head, _, rest = line.partition(" ")
        if head == "v":
            ms, v = rest.split()
            changes.append((int(ms), int(v, 16)))
        elif head == "tx":
            out.append((tuple(changes), b"" if rest == "-" else bytes.fromhex(rest)))
            changes = []
    return out


def first_difference(a: list[Output], b: list[Output], steps: list[Step]) -> str | None:
    """Where the two runs part (step index, what each did), or None when identical."""
    if len(a) != len(b):
        return f"{len(a)} vs {len(b)} step outputs"
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        if x != y:
            return f"step {i} {steps[i][0]}: python {x!r} != firmware {y!r}"
    return None
