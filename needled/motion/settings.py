"""Configuration section ``[motion]``: the MCU link and the motion controller."""

from __future__ import annotations

from pydantic import Field, model_validator

from needled.settings_base import Section


class MotionConfig(Section):
    """The serial link to the valve MCU and the motion controller.

    ``port`` is a device path (``/dev/ttyACM0``) or a pyserial URL (``socket://host:port``).
    With ``[sim] enabled`` the simulator's pseudo-terminal is used instead, whatever it says.
    """

    port: str = Field(default="/dev/ttyACM0", min_length=1)
    baud: int = Field(default=115200, ge=1200, le=2_000_000)
    # A command unanswered this long is sent again (same seq: the MCU never runs it twice).
    ack_timeout_ms: float = Field(default=40.0, ge=2.0, le=2000.0)
    max_retransmits: int = Field(default=8, ge=1, le=100)
    # Host heartbeat period: well inside the firmware's 500 ms watchdog even with one loss.
    heartbeat_interval_ms: float = Field(default=100.0, ge=10.0, le=240.0)
    # No STATE report for this long while connected = link lost.
    state_timeout_ms: float = Field(default=250.0, ge=50.0, le=5000.0)
    identify_timeout_ms: float = Field(default=300.0, ge=10.0, le=10000.0)
    reconnect_backoff_min_ms: float = Field(default=100.0, ge=1.0, le=60000.0)
    reconnect_backoff_max_ms: float = Field(default=2000.0, ge=1.0, le=60000.0)
    # Configured maximum step rate (steps/s): Stormram 4 ran 8 Hz at full force.
    max_step_rate_hz: float = Field(default=8.0, gt=0.0, le=30.0)
    # Rate used when a move does not name one (steps/s).
    default_step_rate_hz: float = Field(default=5.0, gt=0.0, le=30.0)
    # Extra time a move may take beyond steps / rate before it is a fault (ms).
    move_timeout_margin_ms: float = Field(default=1000.0, ge=0.0, le=60000.0)

    @model_validator(mode="after")
    def _check(self) -> MotionConfig:
        if self.default_step_rate_hz > self.max_step_rate_hz:
            raise ValueError("default_step_rate_hz exceeds max_step_rate_hz")
        if self.reconnect_backoff_min_ms > self.reconnect_backoff_max_ms:
            raise ValueError("reconnect_backoff_min_ms exceeds reconnect_backoff_max_ms")
        return self
