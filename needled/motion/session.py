"""A new MCU session: before any move the MCU gets the host's limits (travel and rate per
channel), and a move still running from the last session, which nobody supervises any
more, is stopped first. Without its limits the MCU would accept moves far beyond the
joints' travel, so a session whose limits could not be set latches motion."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Awaitable, Callable, Sequence

from needled.kinematics.steps import StepModel
from needled.motion import protocol_table as T
from needled.motion.errors import CommandAborted, CommandRefused, LinkDown
from needled.motion.link import McuLink
from needled.motion.moves import MotionError
from needled.motion.settings import MotionConfig

log = logging.getLogger("needled.motion.controller")


def limit_fields(
    cfg: MotionConfig, steps: StepModel, channels: Sequence[int], calibrated: bool
) -> list[dict[str, int]]:
    """The SET_LIMITS of every channel: its travel in steps and the safe rate."""
    max_chz = min(math.floor(cfg.max_step_rate_hz * 100), T.MAX_RATE_CHZ)
    out = []
    for c in channels:
        lo, hi = steps.channel_limits_steps[c]
        if not calibrated:
            # Before calibration the position is relative to an unknown power-up point:
            # allow any move that stays within one full travel of it.
            lo, hi = lo - hi, hi - lo
        out.append({"channel": c, "min_steps": lo, "max_steps": hi, "max_rate_chz": max_chz})
    return out


class SessionSetup:
    def __init__(
        self,
        link: McuLink,
        send_limits: Callable[[], Awaitable[None]],
        latch: Callable[..., None],
        host_moving: Callable[[], bool],
        until_stopped: Callable[[], Awaitable[None]],
    ) -> None:
        self._link = link
        self._send_limits = send_limits
        self._latch = latch
        self._host_moving = host_moving
        self._until_stopped = until_stopped
        self._session_seen = 0

    async def on_connect(self) -> None:
        await self._link.connected.wait()
        if self._link.session != self._session_seen:
            await self.configure()

    async def configure(self) -> None:
        """A new session: push the limits; a session after a reset starts uncalibrated."""
        link = self._link
        if self._session_seen == link.session:
            return
        self._session_seen = link.session
        with contextlib.suppress(asyncio.TimeoutError):
            await link.wait_state(lambda s: True, 1.0)
        state = link.state
        if state is not None and state.moving and not self._host_moving():
            # Still moving from before this session: the link came back before the MCU's
            # watchdog fired, and the STOP sent meanwhile never arrived. Nobody supervises
            # that move any more: stop it before anything else.
            log.warning("stopping a move left over from the last session")
            with contextlib.suppress(LinkDown, CommandRefused, CommandAborted):
                await link.stop_motion(0xFF)
            await self._until_stopped()
        try:
            await self._send_limits()
        except MotionError as exc:
            # Refuse motion until a reset has pushed them.
            self._latch(f"limits not set on the MCU: {exc}", position_lost=False)
