"""Errors and counters of the MCU link (re-exported by :mod:`needled.motion.link`)."""

from __future__ import annotations

from dataclasses import dataclass


class LinkDown(Exception):
    """The link was lost (or never up) while the command was pending."""


class CommandAborted(Exception):
    """Pre-empted by STOP before an answer arrived: it may or may not have executed."""


class CommandRefused(Exception):
    """The MCU answered NAK; ``error`` is the table's error name. Not executed."""

    def __init__(self, command: str, error: str) -> None:
        super().__init__(f"{command} refused by MCU: {error}")
        self.command = command
        self.error = error


class WrongExecution(Exception):
    """The MCU acknowledged a frame whose CRC differs from the one sent."""


@dataclass
class LinkStats:
    commands: int = 0
    retransmits: int = 0
    acks: int = 0
    naks: int = 0
    parse_errors: int = 0
    wrong_acks: int = 0
    aborted: int = 0
    reconnects: int = 0
    mcu_resets: int = 0
    states: int = 0
    # The MCU's own count of frames its full transmit ring dropped (its latest report).
    mcu_tx_dropped: int = 0
