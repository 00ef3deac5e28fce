"""``needled bench journal --json``: durable journal appends, group commit beside one commit
per record (how the journal wrote before), in one process, on one disk.

Two workloads, each run by both writers in alternating rounds (the disk's speed on a VM
drifts from minute to minute; alternating shares it out):

- ``stop``: the three durable records a REST STOP is answered after, in the daemon's order.
  The latched transition is submitted at the latch and the halt takes ``--halt-ms``. One
  commit each (before): transition, then the shutdown record, then the request record, each
  awaited before the next is sent. Group commit (now): the request is sent as soon as it is
  read, the shutdown record after the halt; the STOP is answered once all three are
  committed. Figure: latch to answer (ms).
- ``crowd``: ``--writers`` tasks each appending durable records back to back (commands,
  approvals from many clients at once) for ``--duration-s``. Figures: each append's latency
  (submit to committed, ms), records committed per second, fsyncs (commits) per record.

Both writers use the same SQLite settings (WAL, synchronous=FULL) on one writer thread.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Protocol

from needled.bench.simrun import BusyLoad, percentiles
from needled.journal import Journal, JournalStore

TRANSITION = {"from": "POSITIONING", "to": "ESTOP", "trigger": "estop", "cause": "bench"}
REQUEST = {"interface": "rest", "address": "127.0.0.1:1", "role": None, "reason": "bench"}
SHUTDOWN = {"kind": "estop", "cause": "rest: bench", "source": "rest", "position_lost": False}


class Writer(Protocol):
    @property
    def commits(self) -> int: ...

    async def append(self, kind: str, payload: dict[str, Any]) -> int: ...


class OneCommitEach:
    """The journal as it was: every append its own transaction on one writer thread."""

    def __init__(self, path: Path) -> None:
        self._store = JournalStore(path)
        self._ex = ThreadPoolExecutor(max_workers=1, thread_name_prefix="journal-baseline")

    async def start(self) -> None:
        await asyncio.get_running_loop().run_in_executor(self._ex, self._store.open)

    async def stop(self) -> None:
        await asyncio.get_running_loop().run_in_executor(self._ex, self._store.close)
        self._ex.shutdown(wait=True)

    @property
    def commits(self) -> int:
        return self._store.commits

    async def append(self, kind: str, payload: dict[str, Any]) -> int:
        loop = asyncio.get_running_loop()
        return int(await loop.run_in_executor(self._ex, self._store.append, kind, payload))


async def _stop_before(w: Writer, halt_s: float) -> float:
    t0 = time.perf_counter()
    transition = asyncio.ensure_future(w.append("procedure.transition", TRANSITION))
    await asyncio.sleep(halt_s)  # the halt: STOP to every channel
    await transition  # the machine's flush
    await w.append("shutdown", SHUTDOWN)
    await w.append("stop.request", REQUEST)
    return (time.perf_counter() - t0) * 1000.0


async def _stop_now(w: Writer, halt_s: float) -> float:
    t0 = time.perf_counter()
    transition = asyncio.ensure_future(w.append("procedure.transition", TRANSITION))
    request = asyncio.ensure_future(w.append("stop.request", REQUEST))
    await asyncio.sleep(halt_s)
    await transition
    await w.append("shutdown", SHUTDOWN)
    await request
    return (time.perf_counter() - t0) * 1000.0


async def _crowd(w: Writer, writers: int, duration_s: float) -> dict[str, Any]:
    latencies: list[float] = []
    commits0 = w.commits
    stop_at = time.monotonic() + duration_s

    async def one(k: int) -> None:
        i = 0
        while time.monotonic() < stop_at:
            t0 = time.perf_counter()
            await w.append("command.bench", {"writer": k, "i": i})
            latencies.append((time.perf_counter() - t0) * 1000.0)
            i += 1

    t0 = time.monotonic()
    await asyncio.gather(*(one(k) for k in range(writers)))
    wall_s = time.monotonic() - t0
    return {
        "append_ms": percentiles(latencies),
        "records_per_s": round(len(latencies) / wall_s, 1),
        "commits_per_record": round((w.commits - commits0) / max(len(latencies), 1), 3),
    }


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    with (
        tempfile.TemporaryDirectory(prefix="needled-bench-journal-", dir=args.dir) as tmp,
        BusyLoad(args.busy),
    ):
        before = OneCommitEach(Path(tmp) / "before.sqlite3")
        now = Journal(Path(tmp) / "now.sqlite3")
        await before.start()
        await now.start()
        try:
            halt_s = args.halt_ms / 1000.0
            stops: dict[str, list[float]] = {"one_commit_each": [], "group_commit": []}
            for _ in range(args.stops):  # alternating: one of each per round
                stops["one_commit_each"].append(await _stop_before(before, halt_s))
                stops["group_commit"].append(await _stop_now(now, halt_s))
            crowd: dict[str, Any] = {"one_commit_each": [], "group_commit": []}
            for _ in range(args.rounds):
                crowd["one_commit_each"].append(
                    await _crowd(before, args.writers, args.duration_s / args.rounds)
                )
                crowd["group_commit"].append(
                    await _crowd(now, args.writers, args.duration_s / args.rounds)
                )
        finally:
            await before.stop()
            await now.stop()
    return {
        "stop_latch_to_answer_ms": {k: percentiles(v) for k, v in stops.items()},
        "crowd": crowd,
        "setup": {
            "stops": args.stops,
            "halt_ms": args.halt_ms,
            "writers": args.writers,
            "duration_s": args.duration_s,
            "rounds": args.rounds,
            "busy_loops": args.busy,
            "folder": args.dir or tempfile.gettempdir(),
            "sqlite": "WAL, synchronous=FULL, one writer thread",
        },
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="needled bench journal", description=__doc__)
    ap.add_argument("--stops", type=int, default=200)
    ap.add_argument("--halt-ms", type=float, default=5.0, help="the halt's time (measured p50)")
    ap.add_argument("--writers", type=int, default=20)
    ap.add_argument("--duration-s", type=float, default=10.0, help="per writer, all rounds")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--busy", type=int, default=0, help="competing CPU-bound processes")
    ap.add_argument("--dir", default=None, help="where the journals go (the journal's disk)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out = asyncio.run(_main(args))
    print(json.dumps(out, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
