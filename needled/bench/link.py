"""``needled bench link``: the MCU link over a pty at 115200 baud, against a target.

Targets: ``sim`` (the simulated MCU in this process, its output paced to 115200 baud) or
``simavr`` (the AVR firmware in simavr, throttled to wall clock; built with make if
needed). Measured, in this order, with the daemon's own :class:`McuLink`:

- ``rtt_ms``: command → ACK round trip (SET_ZERO, stop-and-wait), p50/p99;
- ``stop_latency_ms``: STOP sent → first STATE report showing every channel stopped
  (after the STOP's seq), during a running move, p50/p99;
- ``watchdog_stop_ms``: last host frame → STATE report with the WATCHDOG fault and no
  channel moving (raw client: the link's heartbeat would keep the MCU alive), median;
- ``corruption``: N commands with ``--damage-fraction`` (default 1 %) of the bytes damaged
  (half flipped bits, half dropped) in both directions. ``wrong_commands`` counts every
  command executed other than exactly once as sent: ACKs whose CRC differs from the frame
  sent, the MCU's executed-command counter against the commands acknowledged, and the final
  position of every channel against the last value set (and, on ``sim``, the MCU's own
  execution log).

``baseline``: the wire time of the same frames at the same baud, computed (not measured)
from the frame sizes, so the overhead of the host, pty and MCU is visible beside it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
from typing import Any

import numpy as np

from needled.motion import protocol as proto
from needled.motion import protocol_table as T
from needled.motion.link import McuLink
from needled.motion.settings import MotionConfig
from needled.sim.conformance import RawClient
from needled.sim.faults import ByteFaults
from needled.sim.targets import SimTarget, Target, build_firmware, make_target


def _pct(xs: list[float]) -> dict[str, float]:
    s = sorted(xs)
    return {
        "p50": round(statistics.median(s), 3),
        "p99": round(s[min(len(s) - 1, int(0.99 * len(s)))], 3),
    }


async def _rtt(link: McuLink, n: int) -> list[float]:
    loop = asyncio.get_running_loop()
    out = []
    for i in range(n):
        t0 = loop.time()
        await link.command("SET_ZERO", channel=i % 4, position_steps=i % 100)
        out.append((loop.time() - t0) * 1000.0)
    return out


async def _stop_latency(link: McuLink, trials: int) -> list[float]:
    loop = asyncio.get_running_loop()
    out = []
    for i in range(trials):
        await link.command("SET_ZERO", channel=3, position_steps=0)
        ack = await link.command("MOVE", channel=3, target_steps=300, rate_chz=800)
        await link.wait_state(lambda s: bool(s.moving_mask & 8), 1.0, after_seq=ack.seq)
        await asyncio.sleep(0.01 * (i % 7))  # spread STOPs over the report phase
        t0 = loop.time()
        stop = await link.stop_motion()
        await link.wait_state(lambda s: not s.moving, 1.0, after_seq=stop.seq)
        out.append((loop.time() - t0) * 1000.0)
    return out


async def _watchdog(target: Target, trials: int) -> list[float]:
    loop = asyncio.get_running_loop()
    out = []
    for _ in range(trials):
        c = RawClient(target.port_path)
        await c.open()
        try:
            await c.identify()
            await c.command("CLEAR_FAULTS")
            await c.command("SET_ZERO", channel=0, position_steps=0)
            await c.command("MOVE", channel=0, target_steps=300, rate_chz=800)
            await c.state_where(lambda m: bool(m["moving_mask"] & 1))
            # The last frame we send: the MCU's 500 ms start here.
            seq = c.next_seq()
            c.send("STOP", seq, channel_mask=0x0E)
            t0 = loop.time()
            await c.state_where(
                lambda m: bool(m["faults"] & T.FAULTS["WATCHDOG"]) and not m["moving_mask"], 3.0
            )
            out.append((loop.time() - t0) * 1000.0)
        finally:
            await c.close()
    return out


async def _corruption(
    link: McuLink,
    faults: list[ByteFaults],
    n: int,
    rng: np.random.Generator,
    target: Target,
    damage_fraction: float,
) -> dict[str, Any]:
    clear = await link.command("CLEAR_FAULTS")
    st0 = await link.wait_state(lambda s: True, 1.0, after_seq=clear.seq)
    executed0 = len(target.mcu.logic.executed) if isinstance(target, SimTarget) else 0
    for f in faults:
        f.corrupt_probability = f.drop_probability = damage_fraction / 2
    retrans0, wrong0 = link.stats.retransmits, link.stats.wrong_acks
    parse0 = link.stats.parse_errors
    sent: list[dict[str, int]] = []
    last = dict(enumerate(st0.position_steps))
    acked = 0
    for _ in range(n):
        fields = {
            "channel": int(rng.integers(0, 4)),
            "position_steps": int(rng.integers(-400, 401)),
        }
        await link.command("SET_ZERO", **fields)  # raises on anything but a clean ACK
        acked += 1
        sent.append(fields)
        last[fields["channel"]] = fields["position_steps"]
    for f in faults:
        f.corrupt_probability = f.drop_probability = 0.0
    ack = await link.command("STOP", channel_mask=0)
    st = await link.wait_state(lambda s: True, 2.0, after_seq=ack.seq)
    executed = (st.cmd_count - st0.cmd_count) & 0xFFFF  # includes the final STOP
    wrong = link.stats.wrong_acks - wrong0 + abs(executed - (acked + 1))
    wrong += sum(st.position_steps[c] != v for c, v in last.items())
    if isinstance(target, SimTarget):
        log = [
            f for _, name, f in list(target.mcu.logic.executed)[executed0:] if name == "SET_ZERO"
        ]
        wrong += sum(a != b for a, b in zip(log, sent, strict=False)) + abs(len(log) - len(sent))
    return {
        "commands": n,
        "wrong_commands": wrong,
        "retransmits": link.stats.retransmits - retrans0,
        "parse_errors": link.stats.parse_errors - parse0,
        "bytes_damaged": sum(f.corrupted + f.dropped for f in faults),
        "damage_fraction": damage_fraction,
    }


async def run(
    target_name: str, commands: int, seed: int, damage_fraction: float = 0.01
) -> dict[str, Any]:
    if target_name != "sim":
        why = build_firmware(target_name)
        if why is not None:
            raise SystemExit(f"target {target_name} unavailable: {why}")
    target = make_target(target_name, seed)
    await target.start()
    rng = np.random.default_rng(seed)
    tx, rx = ByteFaults(rng), ByteFaults(rng)
    cfg = MotionConfig(ack_timeout_ms=25.0, max_retransmits=30, state_timeout_ms=500.0)
    link = McuLink(cfg, url=target.port_path, tx_filter=tx, rx_filter=rx)
    try:
        await link.start()
        await link.wait_connected(5.0)
        await link.command("SET_LIMITS", channel=3, min_steps=-400, max_steps=400, max_rate_chz=800)
        rtt = await _rtt(link, 300)
        stop = await _stop_latency(link, 40)
        corruption = await _corruption(link, [tx, rx], commands, rng, target, damage_fraction)
    finally:
        await link.stop()
    try:
        wd = await _watchdog(target, 3)
    finally:
        await target.stop()
    cmd_bytes = len(proto.encode("SET_ZERO", 1, channel=0, position_steps=0)[0])
    ack_bytes = len(proto.encode("ACK", 1, cmd=0, cmd_crc=0)[0])
    state_bytes = len(proto.encode("STATE", 1, **_zero_state())[0])
    return {
        "target": target_name,
        "rtt_ms": _pct(rtt),
        "stop_latency_ms": _pct(stop),
        "watchdog_stop_ms": round(statistics.median(wd), 1),
        "watchdog_stop_ms_all": [round(x, 1) for x in wd],
        "corruption": corruption,
        "baseline": {
            "baud": 115200,
            "wire_rtt_ms": round((cmd_bytes + ack_bytes) * 10 / 115200 * 1000, 3),
            "state_frame_ms": round(state_bytes * 10 / 115200 * 1000, 3),
            "report_period_ms": T.REPORT_PERIOD_MS,
            "host_watchdog_ms": T.HOST_WATCHDOG_MS,
        },
    }


def _zero_state() -> dict[str, Any]:
    spec = proto.SPECS["STATE"]
    return {n: (0,) * c if c > 1 else 0 for n, c in zip(spec.fields, spec.counts, strict=True)}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="needled bench link", description=__doc__.split("\n")[0])
    ap.add_argument("--target", choices=["sim", "simavr", "host"], default="sim")
    ap.add_argument("--commands", type=int, default=10_000)
    ap.add_argument("--damage-fraction", type=float, default=0.01, help="fraction of bytes damaged")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    result = asyncio.run(run(args.target, args.commands, args.seed, args.damage_fraction))
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k}: {v}")
    return 0 if result["corruption"]["wrong_commands"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
