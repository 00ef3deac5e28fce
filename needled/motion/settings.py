"""Configuration sections ``[motion]`` (the MCU link and controller) and ``[sim.motors]``."""

from __future__ import annotations

from pydantic import Field, model_validator

from needled.settings_base import Section


class MotionConfig(Section):
    """The serial link to the valve MCU and the motion controller.

    ``port = "sim"`` runs the simulated MCU on a pseudo-terminal; anything else is a device
    path (``/dev/ttyACM0``) or a pyserial URL (``socket://host:port``).
    """

    port: str = Field(default="sim", min_length=1)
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


class SimMotorsConfig(Section):
    """The simulated motors' and MCU's error model (``[sim.motors]``)."""

    # Each motor powers up somewhere in +-N steps of its joint zero, unknown to the host.
    power_up_offset_max_steps: int = Field(default=20, ge=0, le=200)
    # The second motor of a coupled pair starts up to this far from the first (1-1.85 mm
    # measured = up to 3 steps of 0.625 mm).
    coupled_mismatch_max_steps: int = Field(default=3, ge=0, le=20)
    # Steps commanded faster than this may be lost (Stormram 4: 8 Hz at full force).
    lost_step_rate_threshold_hz: float = Field(default=8.0, gt=0.0, le=1000.0)
    # Probability that one step above the threshold is lost.
    lost_step_probability: float = Field(default=0.05, ge=0.0, le=1.0)
    # Probability that a step is lost at any rate (load, friction, pressure dips).
    lost_step_probability_any_rate: float = Field(default=0.002, ge=0.0, le=1.0)
    # The rack's teeth sit up to this fraction of a step off the joint's zero (drawn once
    # per simulated robot): the true zero lies between steps.
    grid_offset_max_steps: float = Field(default=0.5, ge=0.0, le=0.5)
    # The second motor of a coupled pair starts at least this many steps from the first.
    coupled_mismatch_min_steps: int = Field(default=2, ge=0, le=20)
    # Mechanical end stops this many steps beyond each joint's travel: steps into them are lost.
    end_stop_margin_steps: int = Field(default=2, ge=0, le=100)
    # Byte faults on the simulated serial line, each direction (probability per byte).
    link_drop_byte_probability: float = Field(default=0.0, ge=0.0, le=0.5)
    link_corrupt_byte_probability: float = Field(default=0.0, ge=0.0, le=0.5)
    # Wire speed of the simulated line; the sim MCU paces its output to it.
    link_baud: int = Field(default=115200, ge=1200, le=2_000_000)
