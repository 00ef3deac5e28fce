"""What the procedure follows on the bus, and the safety monitors built on it.

Data comes one way: the camera's measurements (``vision.joints``), the MCU's reports
(``motion.state``) and motion faults (``motion.fault``) are published; the watch keeps what
the monitors need (the latest frame, two seconds of reported counts) and turns a fault the
MCU latched on its own into the one shutdown path.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from typing import Any, Protocol

from needled.events import EventBus
from needled.journal import Journal
from needled.lagprobe import LoopLagProbe
from needled.motion import events as motion_events
from needled.motion.controller import MotionController, MotionError
from needled.procedure.machine import MOVING, ProcedureMachine, State
from needled.procedure.position import MODEL_SIGMAS, camera_counts
from needled.procedure.safety import FreshnessMonitor, LoopLagMonitor, ThresholdMonitor
from needled.procedure.settings import ProcedureConfig
from needled.procedure.shutdown import ShutdownPath
from needled.vision.pipeline import VISION_JOINTS

log = logging.getLogger(__name__)

#: Faults the MCU latches when its host goes away: at this run's first report, history.
HOST_LOSS_FAULTS = frozenset({"WATCHDOG"})


class Motion(Protocol):
    """What the procedure needs of motion: the controller (None until started) and whether
    the MCU is connected now."""

    @property
    def controller(self) -> MotionController | None: ...

    @property
    def connected(self) -> bool: ...


class Watch:
    def __init__(
        self,
        cfg: ProcedureConfig,
        machine: ProcedureMachine,
        motion: Motion,
        bus: EventBus,
        journal: Journal,
        shutdown: ShutdownPath,
        camera: bool,
    ) -> None:
        self.cfg = cfg
        self._machine = machine
        self._motion = motion
        self._bus = bus
        self._journal = journal
        self._shutdown = shutdown
        self._camera = camera
        # (loop time received, counts) of the MCU's STATE reports: 50 Hz for 2 s.
        self.mcu_history: deque[tuple[float, dict[int, int]]] = deque(maxlen=100)
        # The latest frame's capture time (loop clock) and the joints it measured (m, rad):
        # valid and seen, not predicted by a coasting tracker.
        self.latest_seen: tuple[float, dict[str, float]] | None = None
        # ... and each of those joints' sigma from the camera's model (m, rad).
        self.latest_sigma: dict[str, float] = {}

    def monitors(self, lag_probe: LoopLagProbe) -> list[Any]:
        cfg = self.cfg
        out: list[Any] = [
            LoopLagMonitor(lag_probe, cfg.loop_lag_limit_ms),
            FreshnessMonitor(
                "serial_link",
                self.last_mcu_report_s,
                cfg.mcu_report_max_age_ms,
                "MCU state report",
            ),
        ]
        if self._camera:
            out.append(
                FreshnessMonitor(
                    "camera", self.frame_capture_s, cfg.camera_max_age_ms, "camera frame"
                )
            )
        if self._camera and cfg.following_error_max_steps is not None:
            out.append(
                ThresholdMonitor(
                    "following_error",
                    self.following_error_steps,
                    cfg.following_error_max_steps,
                    "camera vs MCU following error beyond the camera's allowance",
                    "steps",
                    # Only once calibrated: before that the camera's zero is unknown.
                    # Not while identifying: the robot is not yet known to its model there,
                    # which reads a joint up to a few steps off at the sweep's ends (seen:
                    # 4.15 steps); a stalled motor shows in the sweep's lost-step check.
                    active_in=frozenset({State.POSITIONING}),
                    # The motors are not where the MCU counted them: the zero is gone.
                    position_lost=True,
                    detail=self.following_error_detail,
                )
            )
        return out

    # ----------------------------------------------------------------- readings
    def frame_capture_s(self) -> float | None:
        return self.latest_seen[0] if self.latest_seen is not None else None

    def last_mcu_report_s(self) -> float | None:
        return self.mcu_history[-1][0] if self.mcu_history else None

    def mcu_counts_at(self, t_s: float) -> dict[int, int] | None:
        """The MCU's reported counts nearest to loop time ``t_s`` (from the last 2 s)."""
        if not self.mcu_history:
            return None
        received_s, counts = min(self.mcu_history, key=lambda h: abs(h[0] - t_s))
        return counts if abs(received_s - t_s) < 0.1 else None

    def following_error_steps(self) -> float | None:
        """Largest gap (steps) between where the camera saw a joint and where the MCU said
        its motor was when that frame was captured, beyond what the camera's own model error
        explains (MODEL_SIGMAS of that joint's reading, as positioning allows): comparing
        with the MCU's latest count instead would count the camera's latency as error.
        Without it, an unidentified robot (Joint_0 read to 0.87 steps, 1 sigma) tripped the
        4-step limit at 4.1-4.4 steps, which made the robot lose its zero with electrodes in
        (bench ire, seed 5101: 1 of 10 sets; traced against the simulator's truth, moves
        that ended well had the camera up to 2.5 steps and the MCU up to 2.7 from it)."""
        worst = self._worst_following_gap()
        return worst[3] if worst is not None else None

    def following_error_detail(self) -> str:
        """The worst gap's channel, joint, both counts and the camera's allowance, and the
        frame's age at the check: what a following-error trip is read by."""
        worst, controller = self._worst_following_gap(), self._motion.controller
        if worst is None or controller is None or self.latest_seen is None:
            return "no comparison"
        channel, mcu, cam, _excess, allowance = worst
        joint = controller.steps.channels[channel].joint
        age_ms = (time.monotonic() - self.latest_seen[0]) * 1000.0
        return (
            f"channel {channel} ({joint}): camera {cam:.1f}, MCU {mcu} steps, camera's "
            f"allowance {allowance:.1f} steps, frame exposed {age_ms:.0f} ms ago"
        )

    def _worst_following_gap(self) -> tuple[int, int, float, float, float] | None:
        """(channel, MCU count, camera count, gap beyond the allowance, allowance) of the
        largest such gap, or None where there is nothing to compare."""
        latest, controller = self.latest_seen, self._motion.controller
        if controller is None or latest is None or not controller.calibrated:
            return None
        capture_s, seen = latest
        if capture_s <= controller.declared_at_s:
            # Exposed before the counts were last declared (calibration's end, a lost-step
            # correction): its nearest report counts in the old frame.
            return None
        counts = self.mcu_counts_at(capture_s)
        if counts is None:
            return None
        channels = controller.steps.channels
        cam = camera_counts(controller.steps, seen)
        gaps = []
        for c, v in cam.items():
            if c not in counts:
                continue
            sigma = self.latest_sigma.get(channels[c].joint, 0.0)
            allowance = MODEL_SIGMAS * sigma / channels[c].step
            gaps.append((c, counts[c], v, max(0.0, abs(v - counts[c]) - allowance), allowance))
        return max(gaps, key=lambda g: g[3]) if gaps else None

    # ----------------------------------------------------------------- followers
    async def follow_camera(self) -> None:
        sub = self._bus.subscribe(VISION_JOINTS.name, maxsize=8)
        async for event in sub:
            m = event.payload
            seen = [r for r in m.joints if r.measured]
            self.latest_seen = (m.capture_s, {r.joint: r.q for r in seen})
            self.latest_sigma = {r.joint: r.q_sigma for r in seen}

    async def follow_motion_faults(self) -> None:
        sub = self._bus.subscribe(motion_events.FAULT.name)
        async for event in sub:
            fault: motion_events.MotionFault = event.payload
            if self._machine.state in MOVING:
                await self._shutdown(
                    "fault", fault.reason, "motion", position_lost=fault.position_lost
                )
            elif fault.position_lost:
                await self._machine.lose_position(f"motion: {fault.reason}")

    async def follow_mcu_faults(self) -> None:
        """Faults the MCU latches on its own (e-stop button, watchdog), moving or not; and
        the history of reported counts the following-error monitor compares against."""
        sub = self._bus.subscribe(motion_events.STATE.name, maxsize=64)
        previous: frozenset[str] = frozenset()
        first = True
        async for event in sub:
            state: motion_events.McuState = event.payload
            self.mcu_history.append((state.received_s, dict(enumerate(state.position_steps))))
            faults = frozenset(state.faults)
            new = faults - previous
            previous = faults
            if first:
                first = False
                if faults and faults <= HOST_LOSS_FAULTS:
                    await self._clear_host_loss(faults)
                    continue
            if not new or self._machine.state in (State.FAULT, State.ESTOP):
                continue
            if "ESTOP" in new:
                await self._shutdown(
                    "estop",
                    "e-stop button pressed (MCU input)",
                    "estop_input",
                    details={"interface": "estop_input"},
                )
            else:
                await self._shutdown("fault", f"MCU fault: {', '.join(sorted(new))}", "mcu")

    async def _clear_host_loss(self, faults: frozenset[str]) -> None:
        """The MCU's first report to this run says its watchdog stopped every channel when
        the last host went away (a kill -9, a crash): the robot is holding, which is what
        that fault is for. It is history, not a hazard of this run: journaled, then cleared
        on the MCU. The procedure's own recovery already knows the run ended uncleanly."""
        await self._journal.append("mcu.fault_at_connect", {"faults": sorted(faults)})
        log.warning(
            "MCU held a host-loss fault from before this run", extra={"faults": sorted(faults)}
        )
        controller = self._motion.controller
        try:
            if controller is None:
                raise MotionError("motion is not running")
            await controller.reset_fault()
        except MotionError as exc:
            await self._shutdown("fault", f"MCU fault at connect not cleared: {exc}", "mcu")
