"""Event-bus topics and payloads of the motion component."""

from __future__ import annotations

from dataclasses import dataclass

from needled.events import Topic


@dataclass(frozen=True)
class McuState:
    """One STATE report from the MCU. Steps are per channel (0 rotation, 1 top side pair,
    2 bottom side pair, 3 middle), relative to power-up or the last SET_ZERO."""

    uptime_ms: int
    last_seq: int
    cmd_count: int
    rx_errors: int
    faults: tuple[str, ...]
    moving_mask: int
    stop_reason: str
    valves: int
    position_steps: tuple[int, ...]
    target_steps: tuple[int, ...]
    received_s: float  # event-loop time the report arrived (s)
    boot_id: int = 0  # changes on every MCU boot
    tx_dropped: int = 0  # the MCU's frames lost to a full transmit ring (replies, reports)

    @property
    def moving(self) -> bool:
        return self.moving_mask != 0


@dataclass(frozen=True)
class LinkEvent:
    """A change of the link: ``kind`` is connected | lost | mcu_reset | fault."""

    kind: str
    reason: str
    session: int


@dataclass(frozen=True)
class MotionFault:
    """The controller latched FAULT; ``position_lost`` means recalibration is required."""

    reason: str
    position_lost: bool


LINK = Topic("motion.link", LinkEvent)
STATE = Topic("motion.state", McuState)
FAULT = Topic("motion.fault", MotionFault)
