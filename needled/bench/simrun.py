"""A whole simulated daemon for benchmarks: fresh power-up per seed, calibrate, truth."""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import os
import sqlite3
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from needled import config, realtime
from needled.daemon import Daemon
from needled.motion.moves import MotionError
from needled.procedure.errors import RequestError
from needled.procedure.machine import LATCHED, State, WrongState
from needled.vision.pipeline import VisionPipeline

REPO = Path(__file__).resolve().parents[2]


@functools.cache
def _shipped_config() -> config.Config:
    # Read once: every run of a benchmark uses the same settings, even if the file changes.
    return config.load(REPO / "config.toml")[0]


def bench_config(seed: int, journal_dir: Path) -> config.Config:
    """The shipped default config (all simulator errors on), one seed, no ports to share."""
    cfg = _shipped_config()
    return cfg.model_copy(
        update={
            "journal": config.JournalConfig(path=journal_dir / f"journal-{seed}.sqlite3"),
            "api": cfg.api.model_copy(update={"port": 0}),
            "view": config.ViewConfig(enabled=False),
            "igtl": config.IgtlConfig(enabled=False),
            "sim": cfg.sim.model_copy(
                update={"seed": seed, "state_dir": journal_dir / f"sim-{seed}"}
            ),
        }
    )


async def wait_state(d: Daemon, leave: State, timeout_s: float) -> State:
    async with asyncio.timeout(timeout_s):
        while d.state == leave:  # noqa: ASYNC110 - polls another component's state
            await asyncio.sleep(0.05)
    return d.state


async def calibrate(d: Daemon, timeout_s: float = 120.0) -> None:
    """Calibrate as a clinician would: a refused start (the camera's first frames not yet
    rendered, a STOP still in flight pre-empting the fault reset) is pressed again for up to
    30 s. RuntimeError, with the cause, if it never starts or does not end READY."""
    refused: Exception | None = None
    try:
        async with asyncio.timeout(30.0):
            while True:
                try:
                    await d.service.start_calibration("bench")
                    break
                except (RequestError, MotionError) as exc:
                    refused = exc
                    await asyncio.sleep(0.2)
    except TimeoutError:
        raise RuntimeError(f"calibration refused for 30 s: {refused}") from refused
    except WrongState as exc:
        raise RuntimeError(f"calibration refused: {exc}") from exc
    state = await wait_state(d, State.CALIBRATING, timeout_s)
    if state != State.READY:
        why = d.service.calibration_error or d.service.machine.latched_reason or "no cause recorded"
        raise RuntimeError(f"calibration ended in {state.value}: {why} ({await lateness(d)})")


async def why(d: Daemon) -> str:
    """The daemon's state, a latch's cause and which of the simulator and the daemon ran
    late: what a failed wait says (and what the tests' rerun policy reads)."""
    cause = d.service.machine.latched_reason if d.state in LATCHED else None
    return f"{d.state.value}: {cause or 'not latched'} ({await lateness(d)})"


async def lateness(d: Daemon) -> str:
    """How late the simulator's MCU clock and camera and the daemon's loop and vision thread
    ever ran: which of them stalled, when a freshness check tripped."""
    lag_ms = d.lag_probe.snapshot()["max_ms"]
    vision = d.vision.pipeline if d.vision is not None else None
    if d.sim is None or d.sim.client is None:
        return describe_lateness(lag_ms, vision=vision)
    try:
        truth = await d.sim.client.truth()
    except Exception as exc:  # a diagnostic: never hide the failure it explains
        return f"{describe_lateness(lag_ms, vision=vision)}; simulator truth unavailable: {exc}"
    return describe_lateness(lag_ms, truth, vision)


def describe_lateness(
    loop_lag_max_ms: float,
    sim: Mapping[str, Any] | None = None,
    vision: VisionPipeline | None = None,
) -> str:
    """The lateness figures in words. ``sim``: the simulator's (its truth, or the REST
    truth's ``lateness`` block: a daemon in another process); ``vision``: the daemon's
    vision pipeline, where it is at hand."""
    out = f"daemon loop lag max {loop_lag_max_ms:.0f} ms"
    if vision is not None:
        out += (
            f"; daemon vision: measurements up to {vision.delivery_gap_max_ms:.0f} ms apart, "
            f"a frame processed in up to {vision.processing_max_ms:.0f} ms, "
            f"handed over up to {vision.latency_max_ms:.0f} ms after exposure"
        )
    if sim is not None:
        out += (
            f"; simulated MCU clock gap max {sim['mcu_clock_gap_max_ms']:.0f} ms, "
            f"{sim['mcu_clock_stalls']} stalls"
        )
        worst = sim.get("mcu_clock_worst_stall")
        if worst:
            out += (
                " (the worst "
                + realtime.Stall(worst["wall_ms"], worst["ran_ms"], worst["runnable_ms"]).describe()
                + ")"
            )
        out += f"; simulated camera frame gap max {sim['camera_frame_gap_max_ms']:.0f} ms"
    return out


async def clear_procedure(d: Daemon, actor: str = "bench") -> None:
    """After a failure, as a clinician would: reset a latch, take the needle out, drop the
    plan. Raises what the daemon refuses."""
    svc = d.service
    if d.state in LATCHED:
        await svc.reset(actor)
    if d.state in (State.INSERTING, State.INSERTED):
        await svc.insertion("retract", actor)
    if d.state == State.RETRACTED:
        await svc.insertion("retracted", actor)
    if d.state == State.PLANNED and svc.plan is not None:
        await svc.cancel_plan(svc.plan.plan_id, actor)


async def true_joints(d: Daemon) -> dict[str, float]:
    """The simulator's true joint values (m, rad), through its control channel."""
    assert d.sim is not None and d.sim.client is not None
    return await d.sim.client.joints()


async def calibration_errors(d: Daemon) -> dict[str, float]:
    """Host's joint value minus the true one, per joint (m or rad), at the current counts."""
    stack = d.motion.stack
    assert stack is not None
    host = stack.controller.reported_joints()
    assert host is not None
    true = await true_joints(d)
    return {j: host[j] - true[j] for j in true}


#: The development config's planner token, as the benches' HTTP clients send it.
PLANNER = {"Authorization": "Bearer planner-dev"}


async def wait_ready(d: Daemon, timeout_s: float = 60.0) -> None:
    """Until the daemon's devices are ready (MCU identified, camera streaming)."""
    async with asyncio.timeout(timeout_s):
        while d.readiness():  # noqa: ASYNC110 - the devices' states, polled
            await asyncio.sleep(0.1)


def quiet() -> None:
    logging.getLogger().setLevel(logging.ERROR)


def temp_dir() -> tempfile.TemporaryDirectory[str]:
    return tempfile.TemporaryDirectory(prefix="needled-bench-")


class LagRecorder:
    """Every event-loop lag sample of a run (the daemon's probe keeps only a window)."""

    def __init__(self, interval_s: float = 0.02) -> None:
        self.interval_s = interval_s
        self.samples_ms: list[float] = []

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            planned = loop.time() + self.interval_s
            await asyncio.sleep(self.interval_s)
            self.samples_ms.append(max(0.0, (loop.time() - planned) * 1000.0))


def pct(values: list[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def percentiles(values: list[float]) -> dict[str, Any]:
    """How many, the median, p99 and the largest (ms figures, to 0.01)."""
    return {
        "n": len(values),
        "p50": round(pct(values, 50), 2),
        "p99": round(pct(values, 99), 2),
        "max": round(max(values), 2) if values else None,
    }


def summary(values: list[float]) -> dict[str, Any]:
    import numpy as np

    a = np.abs(np.asarray(values))
    return {"mean": float(a.mean()), "max": float(a.max()), "std": float(a.std())}


class BusyLoad:
    """``n`` processes spinning on the CPU (``python3 -c 'while True: pass'``) for as long
    as the context lasts: the figures must hold on a loaded machine, not only a quiet one."""

    def __init__(self, n: int) -> None:
        self.n = n
        self._procs: list[Any] = []

    def __enter__(self) -> BusyLoad:

        self._procs = [
            subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(self.n)
        ]
        return self

    def __exit__(self, *exc: object) -> None:
        for p in self._procs:
            p.kill()
            p.wait()


def process_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` so far (None once it is gone)."""
    return stat_cpu_s(f"/proc/{pid}/stat")


def stat_cpu_s(path: str) -> float | None:
    """User + system CPU seconds from a /proc ``stat`` file, a process's or a thread's
    (``/proc/<pid>/task/<tid>/stat``); None once it is gone."""
    try:
        with open(path) as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tasks:
        try:
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                out += [int(c) for c in f.read().split()]
        except OSError:
            continue  # a thread that ended meanwhile
    return out


def process_tree_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of ``pid`` and every live process under it (the simulator
    renders its camera in a child process of its own). None once ``pid`` is gone; a child
    that ended meanwhile takes its share with it."""

    own = process_cpu_s(pid)
    if own is None:
        return None
    return own + sum(process_tree_cpu_s(c) or 0.0 for c in _children(pid))


class CpuMeter:
    """CPU used by the daemon (this process) and, apart, by its simulator (its camera's
    process included), over the runs measured; shares are % of one core over the wall time
    measured."""

    def __init__(self) -> None:
        self.wall_s = 0.0
        self.daemon_cpu_s = 0.0
        self.sim_cpu_s = 0.0
        self.stolen_s = 0.0
        self._t0 = self._daemon0 = self._sim0 = self._stolen0 = 0.0
        self._pid: int | None = None

    def begin(self, d: Daemon) -> None:

        self._pid = d.sim.pid if d.sim is not None else None
        self._t0, self._daemon0 = time.monotonic(), time.process_time()
        self._stolen0 = realtime.stolen_ms() / 1000.0
        self._sim0 = (process_tree_cpu_s(self._pid) or 0.0) if self._pid else 0.0

    def end(self) -> None:

        self.wall_s += time.monotonic() - self._t0
        self.daemon_cpu_s += time.process_time() - self._daemon0
        self.stolen_s += realtime.stolen_ms() / 1000.0 - self._stolen0
        if self._pid:
            self.sim_cpu_s += (process_tree_cpu_s(self._pid) or self._sim0) - self._sim0

    def figures(self) -> dict[str, float]:
        wall = max(self.wall_s, 1e-9)
        return {
            "daemon_cpu_percent_of_one_core": round(100.0 * self.daemon_cpu_s / wall, 1),
            "sim_cpu_percent_of_one_core": round(100.0 * self.sim_cpu_s / wall, 1),
            # What the hypervisor took from the machine's vCPUs meanwhile (all of them): a
            # figure from a minute with much steal was measured on less of a machine.
            "vcpu_stolen_percent_of_one_core": round(100.0 * self.stolen_s / wall, 1),
            "measured_wall_s": round(self.wall_s, 1),
        }


def fault_reasons(journal_path: Path) -> list[str]:
    """Every FAULT the shutdown path journaled in a run (source: cause), read back from the
    run's journal once the daemon has stopped."""

    db = sqlite3.connect(journal_path)
    try:
        rows = db.execute("SELECT payload FROM records WHERE kind = 'shutdown'").fetchall()
    finally:
        db.close()
    trips = [json.loads(p) for (p,) in rows]
    return [f"{t['source']}: {t['cause']}" for t in trips if t["kind"] == "fault"]
