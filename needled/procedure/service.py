"""The procedure: calibrate → plan → approve → position → insert, with every guard.

Requests come from the API (and the 3D view, OpenIGTLink); each is checked against the
transition table before anything happens, journaled, and answered. Long operations
(calibration, positioning) run as supervised tasks; their outcome fires the next transition,
and only if the task still belongs to the current plan and the state it was started in.
Every way to a safe state, STOP and FAULT alike, goes through :attr:`ProcedureService.shutdown`
(:mod:`needled.procedure.shutdown`), which ends the running task before it journals.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from needled.events import EventBus
from needled.journal import Journal
from needled.kinematics.geometry import ROLES
from needled.kinematics.obstacles import Clash, Electrode
from needled.kinematics.service import Kinematics
from needled.kinematics.stepplan import StepPlan
from needled.kinematics.steps import StepModel
from needled.lagprobe import LoopLagProbe
from needled.motion.controller import MotionController, MotionError, MoveStopped
from needled.procedure.calibrate import CalibrationError, CalibrationResult, Calibrator
from needled.procedure.clearance import Clearance, Route
from needled.procedure.depth import LiveDepth
from needled.procedure.electrode_sets import ElectrodeSets
from needled.procedure.electrodes import InPatient
from needled.procedure.errors import RequestError
from needled.procedure.frames import ScannerRegistration, as_point, tilt_from_vertical_deg
from needled.procedure.hubcheck import HubWitness
from needled.procedure.identify import IdentificationRunner
from needled.procedure.insert import Insertion, NeedleGeometry, SimulatedHand
from needled.procedure.machine import NEEDLE_FREED, NEEDLE_IN, ProcedureMachine, State
from needled.procedure.observe import JointObserver, MeasurementError
from needled.procedure.plan import PLAN_TOPIC, Plan, PlanChange
from needled.procedure.position import Positioner, PositioningError, PositionResult
from needled.procedure.progress import ProgressReporter
from needled.procedure.safety import SafetyMonitors
from needled.procedure.settings import ProcedureConfig
from needled.procedure.shutdown import Kind, ShutdownPath
from needled.procedure.tasks import TaskSlot, Ticket
from needled.procedure.tip_bound import TipErrorSources
from needled.procedure.watch import Motion, Watch
from needled.supervisor import Supervisor

log = logging.getLogger(__name__)

MOVE_OVER_TRAVEL = 1.4  # a move's time over its least travel time, with the camera's checks


class _MotionLatch:
    """The shutdown path's view of motion: latch the controller, send STOP."""

    def __init__(self, service: ProcedureService) -> None:
        self._svc = service

    def latch(self, cause: str) -> None:
        self._svc._on_trip(cause)

    async def halt(self, cause: str) -> None:
        await self._svc._halt(cause)


class ProcedureService:
    name = "procedure"

    def __init__(
        self,
        cfg: ProcedureConfig,
        machine: ProcedureMachine,
        kinematics: Kinematics,
        motion: Motion,
        journal: Journal,
        bus: EventBus,
        supervisor: Supervisor,
        lag_probe: LoopLagProbe,
        camera: bool = False,
        hand: SimulatedHand | None = None,
        hub_partner: str | None = None,
    ) -> None:
        """``camera``: a camera is configured; its measurements arrive on the bus
        (``vision.joints``), as everything else the procedure follows does. ``hub_partner``:
        the marker the camera reads the needle-hub's push against (``[vision.pairs]``)."""
        self.cfg = cfg
        self.machine = machine
        self._kin = kinematics
        self._motion = motion
        self._journal = journal
        self._bus = bus
        self._supervisor = supervisor
        self._observer = JointObserver(bus)
        self._plan: Plan | None = None
        self.calibration: CalibrationResult | None = None
        self.calibration_error: str | None = None
        self.last_position: PositionResult | None = None
        # The identification sweep (the daemon sets it up where a camera is configured).
        self.identification: IdentificationRunner | None = None
        # Set by a fiducial registration or by OpenIGTLink CLB.
        self.frames = ScannerRegistration()
        self.needle = NeedleGeometry(kinematics)
        # The simulator's hand (None on hardware): the clinician's pushes, and the needle
        # identification holds in the guides.
        self.hand = hand
        sources = TipErrorSources(
            cfg.guide_clearance_mm, cfg.hand_depth_sigma_mm, cfg.model_tip_sigma_mm
        )
        # The hand's push, measured live where a needle-hub marker is (the top chain's
        # insertion joint, read by the camera like any other).
        hub = ROLES["ins_top"]
        witness = HubWitness(
            lambda: kinematics.model, hub, hub_partner, cfg.hub_witness_tolerance_mm
        )
        self.depth = LiveDepth(bus, hub, witness) if camera else None
        self.insert = Insertion(
            machine,
            journal,
            self.needle,
            sources,
            hand,
            self.depth,
            cfg.unidentified_model_tip_sigma_mm,
            lambda: kinematics.identification is not None,
        )
        # Multi-electrode sets, and the electrodes left in the patient (obstacles).
        self.in_patient = InPatient(journal)
        self.clearance = Clearance(kinematics, self.needle, cfg.electrode_clearance_mm)
        self.electrode_sets = ElectrodeSets(self)
        self._base: StepModel | None = None
        self._camera = camera
        self.tasks = TaskSlot(machine, self._plan_id, supervisor, cfg.task_end_timeout_s)
        self.shutdown = ShutdownPath(machine, journal, _MotionLatch(self), self.tasks.end)
        self.watch = Watch(cfg, machine, motion, bus, journal, self.shutdown, camera)
        self.safety = SafetyMonitors(machine, self._safety_trip, self.watch.monitors(lag_probe))
        self.progress = ProgressReporter(bus, machine)

    # ----------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        self._base = self._kin.steps
        if self._motion.controller is not None:
            self._motion.controller.move_listeners.append(self.progress.on_move)
        await self.in_patient.restore()
        if self.in_patient.electrodes:
            log.warning(
                "electrodes in the patient from before this start",
                extra={"names": [e.name for e in self.in_patient.electrodes]},
            )
        self._supervisor.spawn("procedure.safety", self.safety.run())
        if self._camera:
            self._supervisor.spawn("procedure.camera", self.watch.follow_camera())
        if self.depth is not None:
            self._supervisor.spawn("procedure.needle_depth", self.depth.follow())
        self._supervisor.spawn("procedure.motion_faults", self.watch.follow_motion_faults())
        self._supervisor.spawn("procedure.mcu_faults", self.watch.follow_mcu_faults())

    async def stop(self) -> None:
        await self.tasks.end()

    async def halt_for_exit(self, reason: str, still_timeout_s: float = 1.0) -> bool:
        """The daemon is going away (SIGTERM, SIGINT, a failed start): latch motion, STOP
        every channel, end the running task and wait for the MCU to report every channel
        still before the port is let go. Returns whether that report came."""
        # The shutdown path's latch, without its state change: the journal's last transition
        # must still say where the procedure was (a needle in stays in on restart).
        self._on_trip(reason)
        controller = self._motion.controller
        if controller is not None and controller.link.session == 0:
            # Stopped before the MCU first answered (a stop right after the start): this
            # run sent it no motion, so there is no STOP to deliver and no move of ours to
            # wait out; its own watchdog keeps it still while no host feeds it. Whether it
            # is still is not known: say so, not that a STOP failed.
            await self.tasks.end()
            log.warning("MCU never connected in this run: no STOP sent", extra={"reason": reason})
            return False
        await self._halt(reason)
        await self.tasks.end()
        still = controller is None or await controller.wait_still(still_timeout_s)
        if not still:
            log.error("MCU did not report still before exit", extra={"reason": reason})
        return still

    def health(self) -> dict[str, Any]:
        return {"ok": self.machine.state != State.FAULT, "detail": self.machine.state.value}

    def model_in_use(self) -> dict[str, Any]:
        ident = self._kin.identification
        runner = self.identification
        return {
            "identification": ident.summary() if ident is not None else None,
            # Its file name (a path would show a public caller the cart's layout).
            "camera_calibration": Path(runner.setup.camera_calibration).name
            if runner and runner.setup.camera_calibration
            else "",
        }

    @property
    def journal(self) -> Journal:
        return self._journal

    @property
    def plan(self) -> Plan | None:
        return self._plan

    @plan.setter
    def plan(self, plan: Plan | None) -> None:
        """Every change of the current plan is published: the view and clients follow it."""
        if plan is not self._plan:
            self._plan = plan
            self._bus.publish(PLAN_TOPIC, PlanChange(plan))

    def _plan_id(self) -> str | None:
        return self.plan.plan_id if self.plan is not None else None

    def _revolute(self) -> frozenset[str]:
        model = self._kin.model
        if model is None:
            return frozenset()
        return frozenset(j.name for j in model.joints.values() if j.kind == "revolute")

    @property
    def controller(self) -> MotionController:
        controller = self._motion.controller
        if controller is None:
            raise RequestError("motion is not running")
        return controller

    async def _halt(self, reason: str) -> None:
        if self._motion.controller is None:
            return
        try:
            await self.controller.halt()
        except MotionError as exc:
            # Undeliverable (link down): the MCU's own watchdog stops every channel within
            # 500 ms of the host's last frame. Never let this end the caller's task.
            log.error("halt not delivered", extra={"reason": str(exc)})

    # ----------------------------------------------------------------- STOP / reset
    def _on_trip(self, cause: str) -> None:
        """The shutdown path's step 2, synchronous: latch the controller; every running
        task's result is stale from here, even one that outlives its cancellation."""
        self.tasks.invalidate()
        self.stands_at(None)  # a STOP or fault may have come mid-move
        controller = self._motion.controller
        if controller is not None:
            controller.latch_halt(cause)
        if self.tasks.running == "procedure.calibration":
            self.calibration_error = f"calibration ended by {cause}"

    async def _safety_trip(self, reason: str, source: str, position_lost: bool) -> None:
        await self.shutdown("fault", reason, source, position_lost=position_lost)

    async def emergency_stop(
        self, reason: str, actor: str, details: dict[str, Any] | None = None
    ) -> None:
        """STOP through the one shutdown path: ESTOP at once, motion latched, STOP sent, the
        running task ended, journaled."""
        await self.shutdown("estop", reason, actor, details=details)

    def trip(self, kind: Kind, reason: str, source: str, **kw: Any) -> asyncio.Task[None]:
        """The shutdown path from a synchronous callback (a crashed task, a thread)."""
        return self.shutdown.trip(kind, reason, source, **kw)

    async def reset(self, actor: str) -> None:
        if self.machine.state not in (State.FAULT, State.ESTOP):
            raise self.machine.refuse("reset")
        # The shutdown that latched must have ended its task before motion is unlatched.
        await self.shutdown.settled()
        await self.tasks.end()
        if self._motion.connected:
            # Clears the host's latch and the MCU's (refused while the e-stop is pressed).
            await self.controller.reset_fault()
        if self._motion.controller is not None and not self.controller.calibrated:
            self.machine.position_known = False
        self.plan = None
        await self.machine.reset(actor)

    # ----------------------------------------------------------------- calibration
    def _require_motion_ready(self) -> None:
        """Refuse to start a move that the safety monitors would stop at once."""
        if not self._motion.connected:
            raise RequestError("the MCU is not connected")
        if self.controller.fault is not None:
            raise RequestError(f"motion fault latched: {self.controller.fault}; reset first")
        if self.controller.halted is not None:
            raise RequestError(f"motion latched by {self.controller.halted}; reset first")
        if not self._camera:
            raise RequestError("no camera configured: calibration and positioning need it")
        seen = self.watch.frame_capture_s()
        age_ms = None if seen is None else (asyncio.get_running_loop().time() - seen) * 1e3
        if age_ms is None or age_ms > self.cfg.camera_max_age_ms:
            raise RequestError(
                "the camera is not streaming yet"
                if age_ms is None
                else f"the camera's last frame is {age_ms:.0f} ms old"
            )

    def require_no_electrodes(self, what: str) -> None:
        """``what`` sweeps the frame through its travel: never with an electrode in."""
        names = [e.name for e in self.in_patient.electrodes]
        if names:
            raise RequestError(
                f"{what} sweeps the frame through its travel, and {len(names)} electrode(s) "
                f"are in the patient ({', '.join(names)}): remove them and confirm it first"
            )

    async def start_calibration(self, actor: str) -> None:
        if not self.machine.can("calibrate"):
            raise self.machine.refuse("calibrate")
        self.require_no_electrodes("calibration")
        if self._motion.connected and (self.controller.fault or self.controller.halted):
            # The procedure was reset by a clinician while the MCU was unreachable; this
            # clinician request clears the motion latch that reset could not (refused by the
            # MCU while its e-stop is pressed).
            await self.controller.reset_fault()
        self._require_motion_ready()
        await self.machine.fire("calibrate", f"requested by {actor}", actor)
        self.plan = None
        self.stands_at(None)
        self.calibration_error = None
        await self.tasks.spawn("procedure.calibration", self._calibrate(self.tasks.ticket()))

    async def _calibrate(self, ticket: Ticket) -> None:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        model = self._kin.model
        assert model is not None and self._kin.steps is not None
        revolute = frozenset(n for n, j in model.joints.items() if j.kind == "revolute")
        try:
            calibrator = Calibrator(
                self.controller,
                self._observer,
                self._base_steps(),
                self.cfg,
                revolute,
                self.progress.stage,
            )
            result = await calibrator.run(t0)
        except MoveStopped:
            return  # STOP or a fault ended it; that path has set the state
        except (CalibrationError, MeasurementError, MotionError) as exc:
            if not self.tasks.still_current(ticket):
                return  # a shutdown ended it; the shutdown's record says why
            self.calibration_error = str(exc)
            await self._journal.append("calibration.failed", {"reason": str(exc)})
            if self.tasks.still_current(ticket):
                try:
                    await self._halt(str(exc))
                finally:
                    await self.tasks.fire_if_current(ticket, "calibration_failed", str(exc))
            return
        if not self.tasks.still_current(ticket):
            # The zeros reached the MCU but a shutdown ended the calibration before its
            # result was taken: the planner and the controller would disagree on them.
            self.controller.forget_position()
            self.machine.position_known = False
            return
        self.calibration = result
        self._kin.use_step_model(self.controller.steps)
        await self._journal.append("calibration.result", result.as_dict())
        await self.tasks.fire_if_current(ticket, "calibration_done", "zeros verified and set")

    def _base_steps(self) -> StepModel:
        # Always calibrate from the configured model, never from an earlier calibration.
        if self._base is None:
            raise RequestError("kinematics not started")
        return self._base

    # ----------------------------------------------------------------- planning
    async def submit_target(
        self,
        frame: str,
        target_mm: tuple[float, float, float],
        entry_mm: tuple[float, float, float] | None,
        rule: str | None,
        actor: str,
        electrode: str | None = None,
    ) -> Plan:
        requested_target_mm, requested_entry_mm = target_mm, entry_mm
        registration = None
        if frame != "robot":
            target_mm = self.frames.to_robot_point(target_mm, frame)
            if entry_mm is not None:
                entry_mm = self.frames.to_robot_point(entry_mm, frame)
            assert self.frames.T_robot_ras is not None  # to_robot_point refused without
            registration = {
                **(self.frames.info or {}),
                "T_robot_scanner_ras": self.frames.T_robot_ras.tolist(),
            }
        if not self.machine.can("plan"):
            raise self.machine.refuse("plan")
        current = None
        if self._motion.controller is not None:
            current = self.controller.reported_joints()
        steps = self._kin.steps  # the zeros the planner counts from (read before it runs)
        if entry_mm is None:
            step_plan = await self._kin.plan_target(target_mm, current, rule)
        else:
            step_plan = await self._kin.plan_line(target_mm, entry_mm, current)
        if step_plan.reachable:
            clash = await self._clash(step_plan)
            if clash is not None:
                step_plan = dataclasses.replace(step_plan, reachable=False, reason=clash.describe())
        plan = Plan(
            uuid.uuid4().hex[:12],
            time.time(),
            frame,
            target_mm,
            entry_mm,
            step_plan,
            self._revolute(),
            requested_target_mm=requested_target_mm,
            requested_entry_mm=requested_entry_mm,
            registration=registration,
            zero_offsets_steps={}
            if steps is None
            else {c: float(spec.zero_offset_steps) for c, spec in steps.channels.items()},
            electrode=electrode,
        )
        await self._journal.append(
            "plan.created" if plan.reachable else "plan.unreachable",
            {**plan.as_dict(), "actor": actor},
        )
        if plan.reachable:
            await self.machine.fire("plan", f"plan {plan.plan_id} by {actor}", actor)
            self.plan = plan
        return plan

    async def cancel_plan(self, plan_id: str, actor: str) -> None:
        self._current(plan_id)
        await self.machine.fire("cancel_plan", f"plan {plan_id} cancelled by {actor}", actor)
        self.plan = None

    def _current(self, plan_id: str) -> Plan:
        if self.plan is None or self.plan.plan_id != plan_id:
            current = self.plan.plan_id if self.plan else "none"
            raise RequestError(f"plan {plan_id!r} is not the current plan (current: {current})")
        return self.plan

    # ----------------------------------------------------------------- registration
    async def set_registration(self, T_robot_frame_mm: np.ndarray, source: str, frame: str) -> None:
        """Journal ``T_robot_<frame>`` (4 x 4, mm), then load it: the caller answers after
        the record is durable. ValueError (or a failed write) changes nothing."""
        record = self.frames.check(T_robot_frame_mm, source, frame)
        await self._journal.append("registration.loaded", record)
        self.frames.apply(record)

    def current_needle_pose_robot(self) -> np.ndarray | None:
        """The needle line where it crosses the skin (z = 0), z axis into the patient."""
        if self._motion.controller is None or not self.controller.calibrated:
            return None
        joints = self.controller.reported_joints()
        return None if joints is None else self.needle.pose_at_skin(joints)

    # ----------------------------------------------------------------- positioning
    async def approve(self, plan_id: str, actor: str) -> None:
        plan = self._current(plan_id)
        if not self.machine.can("approve"):
            raise self.machine.refuse("approve")
        self._require_motion_ready()
        if not self.controller.calibrated:
            raise RequestError("the robot is not calibrated")
        # Checked again from where the robot is now, whatever happened since the plan.
        route = await self._route(plan.step_plan)
        if route.clash is not None:
            raise RequestError(f"plan {plan_id} refused: {route.clash.describe()}")
        await self.machine.fire("approve", f"plan {plan_id} approved by {actor}", actor)
        self.last_position = None
        self.stands_at(None)
        await self.tasks.spawn(
            "procedure.positioning", self._position(plan, route.legs, self.tasks.ticket())
        )

    async def _position(self, plan: Plan, legs: tuple[dict[int, int], ...], ticket: Ticket) -> None:
        try:
            positioner = Positioner(self.controller, self._observer, self.cfg, self.progress.stage)
            result = await positioner.run(plan.step_plan, legs)
        except MoveStopped:
            await self.tasks.fire_if_current(ticket, "positioning_stopped", "move ended early")
            return
        except (PositioningError, MeasurementError, MotionError) as exc:
            if not self.tasks.still_current(ticket):
                return  # a shutdown ended it; the shutdown's record says why
            await self._journal.append("positioning.failed", {"reason": str(exc)})
            if self.tasks.still_current(ticket):
                await self.shutdown("fault", str(exc), "positioning")
            return
        if not self.tasks.still_current(ticket):
            return
        tip = self.needle.tip_mm(result.measured_joints, plan.step_plan)
        error_mm = float(np.linalg.norm(tip - np.asarray(plan.target_robot_mm)))
        result = dataclasses.replace(result, predicted_tip_error_mm=error_mm)
        self.last_position = result
        await self._journal.append(
            "positioning.result", {"plan_id": plan.plan_id, **result.as_dict()}
        )
        self.in_patient.departing = None  # the guides have drawn away from it
        # Only while current: a STOP landing during the journal write above has cleared the
        # pose (_on_trip), and the robot may have stopped short of the plan.
        if self.tasks.still_current(ticket):
            self.stands_at(plan.step_plan.joints)
        await self.tasks.fire_if_current(ticket, "positioning_done", f"plan {plan.plan_id} reached")

    def stands_at(self, joints: dict[str, float] | None) -> None:
        """Where the robot stands still for the hand's push (the plan just reached), for
        the needle-hub's witnesses; None from any move or trip on."""
        if self.depth is not None:
            self.depth.pose = dict(joints) if joints is not None else None

    async def plan_picture(self, plan_id: str) -> dict[str, Any]:
        """What the clinician checks before approving, drawn: the needle line (top guide to
        tip), where it crosses the skin, the target, the reachable tips at the plan's depth;
        the needle's tilt, the depth and how long the move will take."""
        plan = self._current(plan_id)
        sp = plan.step_plan
        line = self.needle.line_mm(sp.joints)
        skin = self.needle.pose_at_skin(sp.joints)
        if line is None or skin is None:
            raise RequestError(f"plan {plan_id} has no needle line")
        top, bottom = line
        tip = self.needle.tip_mm(sp.joints, sp)
        travel_s = None
        if self._motion.controller is not None and self.controller.reported_steps:
            now = dict(self.controller.reported_steps)
            travel = 0
            # Leaving an electrode, a channel may go first alone (clearance.route_move).
            for targets in [*(await self._route(sp)).legs, sp.steps]:
                travel += max(abs(n - now.get(ch, n)) for ch, n in targets.items())
                now.update(targets)
            travel_s = travel / self.cfg.move_rate_hz
        return {
            "plan_id": plan.plan_id,
            "top_guide_mm": top.tolist(),
            "bottom_guide_mm": bottom.tolist(),
            "skin_mm": skin[:3, 3].tolist(),
            "tip_mm": tip.tolist(),
            "target_mm": list(plan.target_robot_mm),
            "tilt_from_vertical_deg": tilt_from_vertical_deg(bottom - top),
            "depth_mm": sp.insertion_depth_mm,
            # The motors' least time for the travel, and what a move takes with the camera's
            # checks between steps (positioning took 1.37x its travel at p95: bench targets).
            "move_travel_s": travel_s,
            "move_time_estimate_s": None if travel_s is None else MOVE_OVER_TRAVEL * travel_s,
            "workspace_at_depth_mm": await self._kin.workspace_outline_mm(sp.insertion_depth_mm),
            "electrodes_in_patient": self.in_patient.as_list(),
        }

    # ----------------------------------------------------------------- insertion
    def _positioned_tip_error_mm(self) -> float | None:
        """The tip error the camera predicted after the last move (None before one)."""
        pos = self.last_position
        return pos.predicted_tip_error_mm if pos else None

    def guidance(self) -> dict[str, Any]:
        return self.insert.guidance(self.plan, self._positioned_tip_error_mm())

    async def insertion(self, action: str, actor: str) -> None:
        if action == "release":
            await self._leave_in(actor)
        trigger = await self.insert.act(action, actor, self.plan, self._positioned_tip_error_mm())
        if trigger in NEEDLE_FREED:
            self.plan = None

    async def _leave_in(self, actor: str) -> None:
        """Record the inserted needle as left in the patient, before the guides let go of it
        (from then on a plan must keep clear of it)."""
        plan = self.plan
        if plan is None or self.machine.state != State.INSERTED:
            raise self.machine.refuse("release_needle")
        pos = self.last_position
        seen = pos.measured_joints if pos is not None else None
        # The obstacle goes where every clearance check puts the robot: on the MCU's counts,
        # so the guides letting go of it start exactly around it. Placed where the camera
        # saw the needle, it sat up to the positioning tolerance (a step or two) off those
        # counts, and the next move's first steps ran the needle through it (bench ire,
        # seed 5100: 6 of 10 sets refused so once a correction had left such an offset).
        counted = None
        if self._motion.controller is not None and self.controller.calibrated:
            counted = self.controller.reported_joints()
        joints = counted or seen or plan.step_plan.joints
        line = self.needle.held_line_mm(joints, plan.step_plan.joints)
        tip = self.needle.tip_mm(joints, plan.step_plan)
        name = plan.electrode or f"plan-{plan.plan_id}"
        electrode = Electrode(name, as_point(tip), as_point(line[0]))
        truth = self.insert.true_tip_mm
        await self.in_patient.left_in(
            electrode,
            {
                "plan_id": plan.plan_id,
                "target_robot_mm": list(plan.target_robot_mm),
                "actor": actor,
                **(
                    {"camera_tip_mm": self.needle.tip_mm(seen, plan.step_plan).tolist()}
                    if seen is not None
                    else {}
                ),
                **({"sim_true_tip_mm": list(truth)} if truth is not None else {}),
            },
        )
        if plan.electrode is not None:
            self.electrode_sets.mark_inserted(plan.electrode)

    async def electrodes_removed(self, actor: str) -> int:
        """The clinician confirms every electrode is out of the patient."""
        if self.machine.state in NEEDLE_IN:
            raise self.machine.refuse("electrodes_removed")
        return await self.in_patient.removed_all(actor)

    async def _clash(self, step_plan: StepPlan) -> Clash | None:
        """The move from where the robot is to ``step_plan`` against the electrodes in the
        patient (None: clear, or none in)."""
        return (await self._route(step_plan)).clash

    async def _route(self, step_plan: StepPlan) -> Route:
        """How the robot reaches ``step_plan`` from where it is, clear of the electrodes in
        the patient, or the first clash."""
        start = None
        if self._motion.controller is not None and self.controller.calibrated:
            start = self.controller.reported_steps
        return await self.clearance.route_move(
            self.in_patient.electrodes, start, step_plan, self.in_patient.departing
        )
