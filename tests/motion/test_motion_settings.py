"""[motion] and [sim.motors]: config.toml's values are the models' defaults; bounds hold."""

from __future__ import annotations

import pathlib
import tomllib

import pytest
from pydantic import ValidationError

from needled.motion.settings import MotionConfig
from needled.sim.settings import SimMotorsConfig

CONFIG = pathlib.Path(__file__).resolve().parents[2] / "config.toml"


def test_config_toml_tables_are_the_defaults() -> None:
    data = tomllib.loads(CONFIG.read_text())
    assert MotionConfig(**data["motion"]) == MotionConfig()
    assert SimMotorsConfig(**data["sim"]["motors"]) == SimMotorsConfig()


@pytest.mark.parametrize(
    "bad",
    [
        {"heartbeat_interval_ms": 600.0},  # would starve the 500 ms firmware watchdog
        {"max_step_rate_hz": 31.0},
        {"default_step_rate_hz": 9.0},  # above max_step_rate_hz
        {"ack_timeout_ms": 0.0},
        {"unknown_key": 1},
    ],
)
def test_motion_config_fails_closed(bad: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        MotionConfig(**bad)  # type: ignore[arg-type]


def test_sim_motors_bounds() -> None:
    with pytest.raises(ValidationError):
        SimMotorsConfig(lost_step_probability=1.5)
    with pytest.raises(ValidationError):
        SimMotorsConfig(link_drop_byte_probability=0.9)
