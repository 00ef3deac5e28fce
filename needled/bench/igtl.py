"""``needled bench igtl --json``: OpenIGTLink's CRC-64 (ECMA-182), which the server computes
over every body it receives and sends, ours (compiled, fastcrc) beside the baseline (the
byte-at-a-time table loop in Python that the server used before, kept as the definition),
in the same process, on the same random bodies: 1 MiB (OpenIGTLink's own largest body) and
the ``[igtl] max_body_bytes`` the server accepts. Each result is checked against the
baseline's. ``--busy N`` runs N busy-loop processes meanwhile."""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

from needled.bench import simrun
from needled.igtl import codec
from needled.igtl.settings import IgtlConfig

MIB = 1 << 20


def _median_ms(fn: Callable[[bytes], int], data: bytes, repetitions: int) -> float:
    times = []
    for _ in range(repetitions):
        t0 = time.perf_counter()
        fn(data)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def measure(sizes: dict[str, int], repetitions: int, baseline_repetitions: int) -> dict[str, Any]:
    rows: dict[str, Any] = {}
    for name, size in sizes.items():
        data = os.urandom(size)
        same = codec.crc64(data) == codec.crc64_python(data)
        rows[name] = {
            "bytes": size,
            "ours_ms": round(_median_ms(codec.crc64, data, repetitions), 4),
            "baseline_python_table_ms": round(
                _median_ms(codec.crc64_python, data, baseline_repetitions), 2
            ),
            "same_crc": same,
        }
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="needled bench igtl", description=__doc__)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--repetitions", type=int, default=50)
    ap.add_argument("--baseline-repetitions", type=int, default=3)
    ap.add_argument("--busy", type=int, default=0, help="busy-loop processes meanwhile")
    args = ap.parse_args(argv)
    max_body = IgtlConfig().max_body_bytes
    with simrun.BusyLoad(args.busy):
        rows = measure(
            {"1_mib": MIB, "max_body": max_body}, args.repetitions, args.baseline_repetitions
        )
    out = {
        "crc64": rows,
        "crc64_1mib_ms": rows["1_mib"]["ours_ms"],
        "speedup_1mib": round(
            rows["1_mib"]["baseline_python_table_ms"] / rows["1_mib"]["ours_ms"], 1
        ),
        "target_1mib_ms": 5.0,
        "busy_loops": args.busy,
        "cpus": os.cpu_count(),
    }
    print(json.dumps(out, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
