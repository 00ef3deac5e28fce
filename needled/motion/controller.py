"""Motion controller: joint targets → channel step setpoints → MCU, with completion.

Frames and units: joint values in URDF units (m, rad) keyed by joint name; step counts
per channel (0 rotation, 1 top side pair, 2 bottom side pair, 3 middle) in the firmware's
coordinate, mapped by the kinematics step model (:mod:`needled.kinematics.steps`). A
coupled pair is one channel (one valve pair moves both motors); a decoupled pair is two
channels given the same count by the step model.

Safety rules kept here:
- a move is refused unless connected, fault-free and (for joint moves) calibrated;
- channels are rate-limited to ``max_step_rate_hz`` and scaled so all arrive together;
- :meth:`halt` (STOP) always goes out first, pre-empting anything queued;
- :meth:`latch_halt` (the shutdown path's latch) refuses every MOVE and SET_ZERO until an
  explicit :meth:`reset_fault`: a task that has not yet seen the STOP cannot move the robot,
  whoever calls, so the rule does not depend on every caller checking the state;
- link loss or an MCU reset while moving → FAULT with ``position_lost`` (the MCU counted
  steps no one can now trust: recalibration required); an MCU reset at any time loses the
  position; faults stay latched until :meth:`reset_fault`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable
from typing import Any

from needled.events import EventBus
from needled.kinematics.steps import StepModel
from needled.motion import events as ev
from needled.motion import protocol_table as T
from needled.motion.link import (
    CommandAborted,
    CommandRefused,
    LinkDown,
    McuLink,
    WrongExecution,
)
from needled.motion.moves import (
    MotionError,
    MotionLatched,
    MotionStatus,
    MoveResult,
    MoveStopped,
)
from needled.motion.protocol import Message
from needled.motion.session import SessionSetup, limit_fields
from needled.motion.settings import MotionConfig

log = logging.getLogger(__name__)

__all__ = [
    "MotionController",
    "MotionError",
    "MotionLatched",
    "MotionStatus",
    "MoveResult",
    "MoveStopped",
]


class MotionController:
    """Owns motion through one :class:`McuLink`. Only the event loop touches it."""

    def __init__(
        self,
        config: MotionConfig,
        link: McuLink,
        step_model: StepModel,
        bus: EventBus | None = None,
    ) -> None:
        self.cfg = config
        self.link = link
        self.steps = step_model
        self._bus = bus
        self.channels = tuple(sorted(step_model.channels))
        self.calibrated = False
        # Loop time by which the MCU's reports show the last declared counts: an earlier
        # report (or a camera frame exposed earlier) is in another count frame.
        self.declared_at_s = -math.inf
        self.position_lost = True  # no encoder: unknown until calibrated
        self.fault: str | None = None
        # The shutdown path's latch (STOP, any FAULT): set synchronously before the STOP is
        # sent, cleared only by reset_fault().
        self.halted: str | None = None
        self.commanded_steps: dict[int, int] = dict.fromkeys(self.channels, 0)
        self._moving = False
        # What the controller is doing: "idle", "commanding" (sending a move's MOVEs),
        # "moving" (waiting for the channels to stop) or "declaring" (SET_ZEROs). Listeners
        # are told synchronously (the stop benchmark and tests stop at a given moment).
        self.phase = "idle"
        self.phase_listeners: list[Callable[[str], None]] = []
        # Called with each move's duration (s) once all its channels are sent (progress).
        self.move_listeners: list[Callable[[float], None]] = []
        self._interrupt: asyncio.Future[str] | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._session = SessionSetup(
            link, self._send_limits, self._latch, lambda: self._moving, self._until_stopped
        )

    # --- lifecycle ------------------------------------------------------------------
    async def start(self) -> None:
        self.link.listeners.append(self._on_link)
        t = asyncio.create_task(self._session.on_connect(), name="motion.configure")
        self._tasks.add(t)

    async def stop(self) -> None:
        with contextlib.suppress(ValueError):
            self.link.listeners.remove(self._on_link)
        tasks = list(self._tasks)
        for t in tasks:
            t.cancel()
        for r in await asyncio.gather(*tasks, return_exceptions=True):
            if isinstance(r, Exception):
                raise r  # a crashed background task must not vanish
        self._tasks.clear()

    # --- status ---------------------------------------------------------------------
    @property
    def reported_steps(self) -> dict[int, int] | None:
        st = self.link.state
        if st is None:
            return None
        return {c: st.position_steps[c] for c in self.channels}

    def status(self) -> MotionStatus:
        st = self.link.state
        return MotionStatus(
            connected=self.link.connected.is_set(),
            moving=self._moving or bool(st and st.moving),
            calibrated=self.calibrated,
            position_lost=self.position_lost,
            fault=self.fault,
            halted=self.halted,
            commanded_steps=dict(self.commanded_steps),
            reported_steps=self.reported_steps,
            mcu_faults=st.faults if st else (),
        )

    def reported_joints(self) -> dict[str, float] | None:
        """Joint values of the reported steps (meaningful only when calibrated)."""
        rep = self.reported_steps
        return None if rep is None else self.steps.steps_to_joints(dict(rep))

    # --- commands -------------------------------------------------------------------
    async def move_to_joints(
        self, joints: dict[str, float], rate_hz: float | None = None
    ) -> MoveResult:
        """Move the actuated joints to ``joints`` (URDF units); returns when all stopped."""
        self._refuse_if_latched()
        if not self.calibrated or self.position_lost:
            raise MotionError("not calibrated: joint moves need a known position")
        exact = self.steps.joints_to_steps_float(joints)
        for c, s in exact.items():
            lo, hi = self.steps.channel_limits_steps[c]
            if not lo - 0.5 <= s <= hi + 0.5:
                raise MotionError(f"channel {c} target {s:.1f} steps outside [{lo}, {hi}]")
        return await self.move_steps(self.steps.joints_to_steps(joints), rate_hz)

    async def move_steps(self, targets: dict[int, int], rate_hz: float | None = None) -> MoveResult:
        """Move channels to step targets (also before calibration, e.g. while calibrating)."""
        self._refuse_if_latched()
        if self._moving:
            raise MotionError("a move is already running")
        if not self.link.connected.is_set() or self.link.state is None:
            raise MotionError("MCU not connected")
        rate = min(rate_hz or self.cfg.default_step_rate_hz, self.cfg.max_step_rate_hz)
        start = dict(self.reported_steps or {})
        deltas = {c: abs(t - start[c]) for c, t in targets.items()}
        longest = max(deltas.values(), default=0)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        self._moving = True
        self._interrupt = loop.create_future()
        self._set_phase("commanding")
        try:
            last_seq = None
            try:
                for c, target in targets.items():
                    if self.halted is not None or self._interrupt.done():
                        # STOP arrived between two channels: send no further MOVE.
                        why = self.halted or self._interrupt.result()
                        raise MoveStopped(f"move stopped before channel {c} ({why})")
                    # Scale each channel so all finish together (straight in step space).
                    r = rate * deltas[c] / longest if longest else rate
                    rate_chz = max(1, min(round(r * 100), T.MAX_RATE_CHZ))
                    try:
                        ack = await self._send(
                            "MOVE", channel=c, target_steps=target, rate_chz=rate_chz
                        )
                    except MoveStopped:
                        raise
                    except MotionError as exc:
                        raise MotionError(
                            f"channel {c} to {target} steps from {start[c]} at {rate_chz} "
                            f"centi-steps/s: {exc}"
                        ) from exc
                    self.commanded_steps[c] = target
                    last_seq = ack.seq
            except MotionError:
                # Some channels may already be moving: never leave half a move running.
                with contextlib.suppress(LinkDown, CommandRefused, CommandAborted):
                    await self.link.stop_motion(0xFF)
                raise
            timeout = longest / rate + self.cfg.move_timeout_margin_ms / 1000.0
            for listener in list(self.move_listeners):
                listener(longest / rate)
            self._set_phase("moving")
            await self._wait_stopped(last_seq, timeout)
        finally:
            self._moving = False
            self._interrupt = None
            self._set_phase("idle")
        reported = self.reported_steps or {}
        if any(reported.get(c) != t for c, t in targets.items()):
            st = self.link.state
            reason = st.stop_reason if st else "unknown"
            if st is not None and st.faults:
                self._latch(f"MCU fault during move: {', '.join(st.faults)}", position_lost=False)
                raise MotionError(self.fault or "")
            raise MoveStopped(f"move ended early ({reason}) at {reported}")
        return MoveResult(dict(targets), {c: reported[c] for c in targets}, loop.time() - t0)

    def latch_halt(self, cause: str) -> None:
        """The shutdown path's latch, synchronous: from this line every MOVE and SET_ZERO is
        refused (:class:`MotionLatched`) until :meth:`reset_fault`, and a move in progress
        sends no further channel. The STOP itself is :meth:`halt`."""
        if self.halted is None:
            self.halted = cause
        if self._interrupt is not None and not self._interrupt.done():
            self._interrupt.set_result("STOP")

    def _set_phase(self, phase: str) -> None:
        self.phase = phase
        for listener in list(self.phase_listeners):
            listener(phase)

    def _refuse_if_latched(self) -> None:
        if self.halted is not None:
            raise MotionLatched(f"motion latched by {self.halted}; reset first")
        if self.fault is not None:
            raise MotionError(f"motion fault latched: {self.fault}")

    async def halt(self) -> None:
        """STOP all channels now. Works in any state while the link is up."""
        if self._interrupt is not None and not self._interrupt.done():
            self._interrupt.set_result("STOP")
        try:
            await self.link.stop_motion(0xFF)
        except WrongExecution as exc:
            self._latch(f"STOP answered for another frame: {exc}", position_lost=True)
            raise MotionError(self.fault or str(exc)) from exc
        except LinkDown as exc:
            # Undeliverable; the MCU's own watchdog stops everything within 500 ms of
            # the host's last frame.
            raise MotionError(f"STOP not delivered ({exc}); MCU watchdog stops motion") from exc

    async def declare_position(
        self, steps: dict[int, int], step_model: StepModel | None = None
    ) -> None:
        """Calibration result: the current position of each channel is ``steps``; with
        ``step_model`` (the calibrated zeros) it replaces the controller's, under the same
        latch check, so a stopped calibration can change neither."""
        if self._moving:
            raise MotionError("SET_ZERO refused: a move is running")
        ack = None
        self._set_phase("declaring")
        try:
            for c, s in steps.items():
                # Checked before every SET_ZERO: a STOP between two channels ends it there.
                self._refuse_if_latched()
                if step_model is not None and ack is None:
                    self.steps = step_model
                ack = await self._send("SET_ZERO", channel=c, position_steps=s)
                self.commanded_steps[c] = s
        except MotionError:
            if ack is not None:
                # Some channels count from the new zero, some from the old: none can be
                # trusted until calibrated again.
                self._latch("zero set on only some channels", position_lost=True)
            raise
        finally:
            self._set_phase("idle")
        if ack is not None:
            # Until a report made after the last SET_ZERO arrives, reported_steps still
            # shows the old counts: a move planned from them would get the wrong duration
            # (and time out) after a large correction.
            try:
                await self.link.wait_state(lambda _: True, 1.0, after_seq=ack.seq)
            except TimeoutError:
                raise MotionError("no state report after SET_ZERO within 1 s") from None
            self.declared_at_s = asyncio.get_running_loop().time()
        if set(steps) == set(self.channels):
            self.calibrated = True
            self.position_lost = False
            await self._send_limits()

    def forget_position(self) -> None:
        """The counts may be right, but the calibration that set them was ended before its
        result was taken: nobody vouches for them, so joint moves wait for a new one."""
        self.calibrated = False
        self.position_lost = True

    async def release_limits(self) -> None:
        """Calibration is about to drive past the travel, into the end stops, where motors
        lose steps: the counts stop vouching for the position (as before any calibration),
        and the MCU gets the window it allows before one (one full travel either side)."""
        self._refuse_if_latched()
        self.forget_position()
        await self._send_limits()

    async def reset_fault(self) -> None:
        """Clinician reset: clear latched faults here and on the MCU (position stays lost)."""
        await self._send("CLEAR_FAULTS")
        # A halt finishes the current valve phase: the MCU refuses new limits (BUSY) until
        # every channel has stopped. If they have not stopped by then, SET_LIMITS below is
        # refused BUSY and the reset answers so; the clinician can retry.
        await self._until_stopped()
        self.fault = None
        self.halted = None
        await self._send_limits()  # the window depends on whether we are still calibrated

    # --- internals ------------------------------------------------------------------
    async def _send(self, name: str, **fields: int) -> Message:
        try:
            return await self.link.command(name, **fields)
        except CommandAborted as exc:
            raise MoveStopped(str(exc)) from exc
        except CommandRefused as exc:
            raise MotionError(str(exc)) from exc
        except LinkDown as exc:
            raise MotionError(f"link down: {exc}") from exc
        except WrongExecution as exc:
            # The MCU ran a frame other than ours: nothing it counts can be trusted now.
            self._latch(f"MCU executed the wrong command: {exc}", position_lost=True)
            raise MotionError(self.fault or str(exc)) from exc

    async def _wait_stopped(self, after_seq: int | None, timeout_s: float) -> None:
        assert self._interrupt is not None
        waiter = asyncio.ensure_future(
            self.link.wait_state(lambda s: not s.moving, timeout_s, after_seq=after_seq)
        )
        futs: set[asyncio.Future[Any]] = {waiter, self._interrupt}
        done, _ = await asyncio.wait(futs, return_when=asyncio.FIRST_COMPLETED)
        if self._interrupt in done and self._interrupt.result() != "STOP":
            waiter.cancel()
            raise MotionError(self.fault or self._interrupt.result())
        if self._interrupt in done:
            # STOP: wait for the report that shows the channels holding.
            with contextlib.suppress(asyncio.TimeoutError):
                await waiter
            return
        try:
            waiter.result()
        except TimeoutError:
            with contextlib.suppress(MotionError, LinkDown):
                await self.link.stop_motion(0xFF)
            self._latch(f"move did not complete within {timeout_s:.1f} s", position_lost=True)
            raise MotionError(self.fault or "") from None

    def _latch(self, reason: str, *, position_lost: bool) -> None:
        if self.fault is None:
            self.fault = reason
        if position_lost:
            self.position_lost = True
            self.calibrated = False
        if self._bus is not None:
            self._bus.publish(ev.FAULT, ev.MotionFault(reason, self.position_lost))
        if self._interrupt is not None and not self._interrupt.done():
            self._interrupt.set_result(reason)

    def _on_link(self, event: ev.LinkEvent) -> None:
        if event.kind == "mcu_reset":
            self._latch(f"MCU reset: {event.reason}", position_lost=True)
        elif event.kind == "lost" and self._moving:
            self._latch(f"link lost during motion: {event.reason}", position_lost=True)
        elif event.kind == "fault":
            self._latch(f"link fault: {event.reason}", position_lost=True)
        elif event.kind == "connected":
            t = asyncio.get_running_loop().create_task(
                self._session.configure(), name="motion.configure_session"
            )
            self._tasks.add(t)
            t.add_done_callback(self._tasks.discard)

    async def wait_still(self, timeout_s: float) -> bool:
        """Whether the MCU reports every channel still within ``timeout_s``."""
        if not self.link.connected.is_set():
            return False
        try:
            await self.link.wait_state(lambda s: not s.moving, timeout_s)
        except TimeoutError:
            return False
        return True

    async def _until_stopped(self, timeout_s: float = 2.0) -> None:
        """Wait (at most ``timeout_s``) for a report showing every channel stopped: the MCU
        refuses new limits while any still moves."""
        with contextlib.suppress(TimeoutError):
            await self.link.wait_state(lambda s: not s.moving, timeout_s)

    async def _send_limits(self) -> None:
        for fields in limit_fields(self.cfg, self.steps, self.channels, self.calibrated):
            await self._send("SET_LIMITS", **fields)
