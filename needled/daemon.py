"""The needled daemon: builds the components from config, starts them in a fixed order, stops
them in reverse, supervises every background task and latches into FAULT when one fails.

Start order: journal (and what it says the last run left: a needle possibly in the patient
means RETRACTED) → components (devices, then consumers) → loop-lag probe and systemd watchdog
→ API. The API comes last so nobody can send a request to a half-built daemon. Stop order:
STOP every channel and wait for the MCU to report still, then the API (no request arrives
while devices shut down), then the components in reverse.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

from needled import __version__, realtime
from needled.api.context import ApiContext
from needled.config import Config
from needled.events import EventBus, Topic
from needled.igtl.brp import Brp
from needled.igtl.procedure_robot import ProcedureRobot
from needled.igtl.server import IgtlServer
from needled.journal import Journal
from needled.kinematics.geometry import ROLES
from needled.kinematics.service import Kinematics
from needled.lagprobe import LoopLagProbe
from needled.metrics import MetricsRegistry, Sample
from needled.motion.component import MotionComponent
from needled.procedure.identify import IdentificationRunner, IdentifySetup
from needled.procedure.machine import ProcedureMachine, State
from needled.procedure.service import ProcedureService
from needled.sdnotify import SystemdNotifier
from needled.sim.control import SimClient
from needled.sim.device import SimDevice
from needled.sim.hand import SimHand
from needled.supervisor import Supervisor
from needled.vision.component import VisionComponent

log = logging.getLogger(__name__)

Lifecycle = Literal["STARTING", "RUNNING", "STOPPING", "STOPPED"]


class Component(Protocol):
    """What the daemon needs of a component: a name, an async start and stop."""

    name: str

    async def start(self) -> None: ...

    async def stop(self) -> None: ...


@dataclass(frozen=True)
class Fault:
    """A latched fault: which task or component, why, and when (Unix seconds)."""

    source: str
    reason: str
    time_unix_s: float


FAULT_TOPIC = Topic("daemon.fault", Fault)


class Daemon:
    def __init__(
        self,
        cfg: Config,
        config_path: Path | None = None,
        extra_components: Sequence[Component] = (),
    ) -> None:
        self.cfg = cfg
        self.config_path = config_path
        self.bus = EventBus()
        self.metrics = MetricsRegistry()
        self.supervisor = Supervisor(self._on_fault)
        self.journal = Journal(
            cfg.journal.path,
            on_failure=self._journal_failed,
            thread_init=realtime.control_thread,
        )
        self.lag_probe = LoopLagProbe(cfg.daemon.loop_lag_probe_interval_ms)
        self.notifier = SystemdNotifier()
        self.lifecycle: Lifecycle = "STOPPED"
        machine = ProcedureMachine(self.journal, self.bus)
        self.faults: list[Fault] = []
        base_dir = config_path.parent if config_path is not None else None
        # Simulation is a device: the simulator's process, reached through its MCU's
        # pseudo-terminal and its camera's frame ring, as the cart's devices are.
        self.sim: SimDevice | None = SimDevice(cfg, base_dir) if cfg.sim.enabled else None
        motion_cfg, camera_cfg = cfg.motion, cfg.vision.camera
        if self.sim is not None:
            motion_cfg = motion_cfg.model_copy(update={"port": self.sim.motion_port})
            camera_cfg = camera_cfg.model_copy(
                update={"type": "shm", "shm_path": self.sim.frames_path}
            )
        self.kinematics = Kinematics(cfg.kinematics, base_dir=base_dir)
        self.motion = MotionComponent(motion_cfg, self.kinematics, self.bus, self.supervisor)
        self.components: list[Component] = [self.kinematics, self.motion]
        self.vision: VisionComponent | None = None
        if cfg.vision.enabled:
            self.vision = VisionComponent(
                cfg.vision.model_copy(update={"camera": camera_cfg}),
                self.kinematics,
                self.bus,
                self.supervisor,
            )
            self.components.append(self.vision)
        self.service = ProcedureService(
            cfg.procedure,
            machine,
            self.kinematics,
            self.motion,
            self.journal,
            self.bus,
            self.supervisor,
            self.lag_probe,
            camera=self.vision is not None,
            hand=SimHand(self._sim_client) if self.sim is not None else None,
            hub_partner=cfg.vision.pairs.get(ROLES["ins_top"]) if cfg.vision.enabled else None,
        )
        if self.vision is not None:
            self.service.identification = IdentificationRunner(
                self.service, identify_setup(cfg, base_dir), self.vision.depth_views
            )
        self.components.append(self.service)
        self.igtl: IgtlServer | None = None
        if cfg.igtl.enabled:
            brp = Brp(ProcedureRobot(self.service, self.bus), cfg.igtl.position_push_hz)
            self.igtl = IgtlServer(brp, cfg.igtl.host, cfg.igtl.port, cfg.igtl)
            self.components.append(self.igtl)
        if cfg.view.enabled:
            from needled.view.component import ViewComponent

            self.components.append(
                ViewComponent(
                    self.kinematics, self.bus, cfg.view.host, cfg.view.port, self._view_request
                )
            )
        self.components.extend(extra_components)
        self.api: Any = None
        self._started: list[Component] = []
        self._start_monotonic_s = time.monotonic()
        self._stop_requested = asyncio.Event()
        self._previous_sched: realtime.Previous | None = None
        self._previous_switch_s: float | None = None
        self.metrics.register(self._collect)

    # ----------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        from needled.api.app import create_app
        from needled.api.server import ApiServer

        self.lifecycle = "STARTING"
        self._start_monotonic_s = time.monotonic()
        # Before any thread or child exists, so the loop's threads inherit it.
        self._previous_sched = realtime.enter(self.cfg.daemon.realtime_priority)
        # The loop's wake-ups wait at most this long behind the vision thread's Python work
        # (config.toml: [daemon] gil_switch_interval_ms). Process-wide: restored at stop.
        self._previous_switch_s = sys.getswitchinterval()
        if self.cfg.daemon.gil_switch_interval_ms > 0:
            sys.setswitchinterval(self.cfg.daemon.gil_switch_interval_ms / 1000.0)
        await self.journal.start()
        await self._recover()
        await self.journal.append(
            "daemon.start",
            {"version": __version__, "config": str(self.config_path), "sim": self.cfg.sim.enabled},
        )
        if self.sim is not None:
            await self.sim.start()
        # The API is built before the MCU is reached: FastAPI's app and uvicorn's loading
        # took ~0.5 s of the loop on this 2-core machine, and done after the motion link had
        # said IDENTIFY they kept its heartbeat from running past the MCU's 500 ms watchdog
        # (a FAULT at start, seen in a full suite's restart test).
        self.api = ApiServer(
            create_app(self.api_context()),
            self.cfg.api.host,
            self.cfg.api.port,
            self.supervisor,
            own_loop=self.cfg.api.own_loop,
        )
        self.api.prepare()
        # What is loaded by now lives as long as the process: collected once, before the
        # MCU link runs, then frozen out of the collector's sight, and again once every
        # component has started. A full collection then walks only what came later: in a
        # test process a full walk took ~100 ms, long enough for the loop-lag monitor to
        # fault a move (freeze: ~4 ms). Production starts with a smaller heap; same cure.
        gc.collect()
        gc.freeze()
        for component in self.components:
            log.info("starting component", extra={"component": component.name})
            await component.start()
            self._started.append(component)
        gc.freeze()  # no collection here: the link's heartbeat is running
        self.supervisor.spawn("loop_lag_probe", self.lag_probe.run())
        self.supervisor.spawn("systemd_watchdog", self.notifier.watchdog_loop())
        await self.api.start()
        self.lifecycle = "RUNNING"
        # Alive now (/health); ready, for systemd and /ready, once the devices are.
        self.supervisor.spawn("readiness", self._announce_ready(), forever=False)
        log.info(
            "needled serving",
            extra={"api": f"http://{self.cfg.api.host}:{self.api.port}", "state": self.state},
        )

    def readiness(self) -> dict[str, str]:
        """What the daemon still waits for before it can do what it is asked (empty: ready):
        the MCU identified on its link, the camera streaming. Liveness is /health's."""
        missing: dict[str, str] = {}
        if self.lifecycle != "RUNNING":
            missing["daemon"] = self.lifecycle.lower()
        stack = self.motion.stack
        if stack is None or not stack.controller.link.connected.is_set():
            missing["mcu"] = "not identified on its link yet"
        if self.vision is not None:
            s = self.vision.pipeline.status if self.vision.pipeline is not None else None
            if s is None or s.camera != "streaming":
                missing["camera"] = "not streaming yet" if s is None else f"{s.camera}: {s.detail}"
        return missing

    async def _announce_ready(self) -> None:
        """READY=1 to systemd when nothing is missing; after ready_timeout_s without that,
        READY=1 all the same (the API must stay up for STOP and diagnosis, not be killed by
        a start timeout) with a STATUS= saying what is missing, and an error logged."""
        deadline_s = time.monotonic() + self.cfg.daemon.ready_timeout_s
        while True:
            # Polled: readiness joins the link's and the camera's states, which signal
            # nothing in common; 50 ms is far below the seconds either takes.
            missing = self.readiness()
            if not missing or time.monotonic() >= deadline_s:
                break
            await asyncio.sleep(0.05)
        if missing:
            why = "; ".join(f"{k}: {v}" for k, v in missing.items())
            log.error("needled not ready", extra={"missing": why})
            self.notifier.notify(f"READY=1\nSTATUS=not ready: {why}")
            return
        after_s = round(time.monotonic() - self._start_monotonic_s, 3)
        self.notifier.notify("READY=1\nSTATUS=ready")
        log.info("needled ready", extra={"after_s": after_s, "state": self.state})

    async def _recover(self) -> None:
        """Read where the last run left off; record an unclean stop as such."""
        previous = await self.journal.last("daemon.start", "daemon.stop")
        clean = previous is None or previous.kind == "daemon.stop"
        last = await self.journal.last("procedure.transition")
        if not clean:
            assert previous is not None
            await self.journal.append(
                "daemon.unclean_stop",
                {
                    "previous_start_id": previous.id,
                    "last_state": last.payload.get("to") if last else None,
                },
            )
        await self.service.machine.recover(last.payload if last else None, clean)
        if self.service.machine.recovery is not None:
            log.warning("recovered", extra=self.service.machine.recovery)

    async def stop(self) -> None:
        if self.lifecycle in ("STOPPING", "STOPPED"):
            return
        self.lifecycle = "STOPPING"
        self.notifier.notify("STOPPING=1")
        timeout_s = self.cfg.daemon.shutdown_timeout_s
        if self.motion in self._started:
            # Before anything lets go (a failed start included: motion may be up while a
            # later component failed): STOP every channel, end the task that might move,
            # wait for the MCU to report every channel still.
            try:
                still = await asyncio.wait_for(
                    self.service.halt_for_exit("daemon stopping"), timeout=timeout_s / 2
                )
            except Exception as exc:  # keep stopping: the MCU's watchdog is the backstop
                still = False
                log.error("halt before exit failed", extra={"reason": repr(exc)})
            with contextlib.suppress(Exception):
                await self.journal.append("daemon.halted", {"mcu_still": still})
        if self.api is not None:
            await self.api.stop()
        for component in reversed(self._started):
            try:
                await asyncio.wait_for(component.stop(), timeout=timeout_s / 2)
            except Exception as exc:  # keep stopping the others: a stop must not stall
                log.error(
                    "component stop failed",
                    extra={"component": component.name, "reason": repr(exc)},
                )
        self._started.clear()
        if self.sim is not None:
            try:
                await self.sim.stop()
            except Exception as exc:  # its world is saved as it runs; keep stopping
                log.error("simulator stop failed", extra={"reason": repr(exc)})
        await self.supervisor.stop(timeout_s / 2)
        try:
            # A journal that never opened (the start failed on it) has nothing to close: an
            # append would only bury that start's error under "journal is not open".
            if self.journal.is_open:
                await self.service.machine.flush()
                await self.journal.append("daemon.stop", {"faults": len(self.faults)})
        finally:
            await self.journal.stop()
            realtime.leave(self._previous_sched)
            self._previous_sched = None
            if self._previous_switch_s is not None:
                sys.setswitchinterval(self._previous_switch_s)
                self._previous_switch_s = None
        self.lifecycle = "STOPPED"

    def request_stop(self) -> None:
        self._stop_requested.set()

    async def run_until_stopped(self) -> None:
        """Start, serve until SIGINT/SIGTERM (or ``request_stop``), then stop cleanly."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.request_stop)
        try:
            await self.start()
            await self._stop_requested.wait()
            log.info("stop requested")
        finally:
            await self.stop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)

    # ----------------------------------------------------------------- faults
    def _on_fault(self, source: str, reason: str) -> None:
        """A supervised task failed, a component raised a fault or the journal failed: the
        one shutdown path (FAULT, motion latched, STOP, task ended, journaled)."""
        fault = Fault(source=source, reason=reason, time_unix_s=time.time())
        self.faults.append(fault)
        log.error("FAULT latched", extra={"source": source, "reason": reason})
        self.bus.publish(FAULT_TOPIC, fault)
        if self.lifecycle in ("STARTING", "RUNNING"):
            self.service.trip("fault", reason, source, actor="daemon", details=asdict(fault))

    def _journal_failed(self, reason: str) -> None:
        self._on_fault("journal", reason)

    async def emergency_stop(
        self, reason: str, actor: str, details: dict[str, Any] | None = None
    ) -> None:
        """STOP: latch ESTOP at once, then halt motion. Never refused, never waits on a disk
        before the state has changed. (The shutdown path logs it.)"""
        await self.service.emergency_stop(reason, actor, details)

    def _sim_client(self) -> SimClient | None:
        """The simulator's control channel once connected (the simulated hand's)."""
        return self.sim.client if self.sim is not None else None

    def _view_request(self, name: str, args: dict[str, Any]) -> None:
        """A click in the 3D view (handed over from viser's thread by the view)."""
        if name == "stop":
            # On the loop already (handed over with call_soon_threadsafe): latch now.
            self.service.trip(
                "estop", "STOP pressed in the 3D view", "view", details={"interface": "view"}
            )
        else:
            log.warning("unknown 3D-view request", extra={"request": name})

    def raise_fault(self, source: str, reason: str) -> None:
        """Latch FAULT on behalf of a component (for faults that are not task crashes)."""
        self._on_fault(source, reason)

    # ----------------------------------------------------------------- read side
    def api_context(self) -> ApiContext:
        """What the API gets: the procedure, the bus, the journal, this process read-only."""
        return ApiContext(
            service=self.service,
            bus=self.bus,
            journal=self.journal,
            system=self,
            name=self.cfg.daemon.name,
            tokens=self.cfg.auth.tokens,
            # Made absolute from the config file's folder when it was read (config.parse).
            static_dir=self.cfg.api.static_dir,
            max_concurrent_requests=self.cfg.api.max_concurrent_requests,
            vision=self.vision,
            sim=self.sim.client if self.sim is not None else None,
        )

    def metrics_text(self) -> str:
        return self.metrics.render()

    def loop_lag(self) -> dict[str, float]:
        return self.lag_probe.snapshot()

    def config_view(self) -> dict[str, Any]:
        """The configuration in force, token hashes left out."""
        data = self.cfg.model_dump(mode="json")
        data["auth"] = {"tokens": [{"role": t["role"]} for t in data["auth"]["tokens"]]}
        return {"path": str(self.config_path) if self.config_path else None, "config": data}

    @property
    def state(self) -> State:
        """The one state clients see: the procedure's (FAULT included)."""
        return self.service.machine.state

    @property
    def uptime_s(self) -> float:
        return time.monotonic() - self._start_monotonic_s

    def component_health(self) -> dict[str, dict[str, Any]]:
        health: dict[str, dict[str, Any]] = {
            "journal": {"ok": True, "detail": f"{self.journal.appended} records appended"},
        }
        if self.sim is not None:
            health["sim"] = self.sim.health()
        for component in [*self.components, *([self.api] if self.api else [])]:
            probe = getattr(component, "health", None)
            entry = probe() if callable(probe) else {"ok": component in self._started}
            failed = [f for f in self.faults if f.source.split(".")[0] == component.name]
            if failed:
                entry = {**entry, "ok": False, "detail": failed[-1].reason}
            health[component.name] = entry
        return health

    def _collect(self) -> list[Sample]:
        lag = self.lag_probe.snapshot()
        return [
            Sample("needled_up", 1.0, "1 while the daemon serves"),
            Sample("needled_uptime_seconds", self.uptime_s, "seconds since start"),
            Sample(
                "needled_fault_latched", 1.0 if self.state == State.FAULT else 0.0, "1 in FAULT"
            ),
            Sample("needled_loop_lag_p99_ms", lag["p99_ms"], "event-loop lag p99 (recent)"),
            Sample("needled_loop_lag_max_ms", lag["max_ms"], "event-loop lag max since start"),
            Sample("needled_events_published_total", self.bus.published_total, "events", "counter"),
            Sample(
                "needled_events_dropped_total",
                self.bus.dropped_total,
                "events dropped by slow subscribers",
                "counter",
            ),
            Sample(
                "needled_journal_records_appended_total",
                self.journal.appended,
                "journal records appended since start",
                "counter",
            ),
        ]


def identify_setup(cfg: Config, base_dir: Path | None) -> IdentifySetup:
    """Where a new identification goes: ``[procedure.identify] output_path``, else the
    ``[kinematics] identification_path`` (the next start loads it), else beside the
    journal; relative paths from the config's folder."""
    base = base_dir or Path.cwd()
    name = cfg.procedure.identify.output_path or cfg.kinematics.identification_path
    path = Path(name) if name else cfg.journal.path.parent / "identification.json"
    if not path.is_absolute():
        path = base / path
    return IdentifySetup(
        path, cfg.vision.camera.calibration_path, cfg.vision.measure.marker_position_sigma_mm
    )
