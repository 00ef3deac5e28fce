"""The simulated motors: unknown power-up, coupled mismatch, lost steps, end stops."""

from __future__ import annotations

import numpy as np
import pytest

from needled.sim.mcu import SimMcu
from needled.sim.motors import SimMotors
from needled.sim.settings import SimMotorsConfig

from .helpers import step_model


def motors(seed: int = 0, **kw: object) -> SimMotors:
    # Ideal racks (teeth on the zero, no random loss) unless a test asks for the errors.
    ideal: dict[str, object] = {"grid_offset_max_steps": 0.0, "lost_step_probability_any_rate": 0.0}
    cfg = SimMotorsConfig(**{**ideal, **kw})  # type: ignore[arg-type]
    return SimMotors.from_step_model(cfg, np.random.default_rng(seed), step_model(), {"Joint_0"})


def drive(m: SimMotors, channel: int, steps: int, rate_hz: float, phase: int = 0) -> int:
    """Step the valves ``steps`` times from ``phase`` (power-up = 0); returns the phase."""
    for _ in range(abs(steps)):
        phase = (phase + (1 if steps > 0 else 3)) % 4
        m.apply_phase(channel, phase, rate_hz)
    return phase


def test_power_up_positions_are_unknown_and_bounded() -> None:
    a, b = motors(1), motors(2)
    sa = [t.steps for t in a.truth()]
    assert sa != [t.steps for t in b.truth()]
    assert all(abs(s) <= 20 + 3 for s in sa)
    pair = a.true_steps(1)
    assert len(pair) == 2 and abs(pair[0] - pair[1]) <= 3


def test_steps_follow_the_valves_below_threshold() -> None:
    m = motors(3, lost_step_probability=0.5)
    before = m.true_steps(1)
    phase = drive(m, 1, 10, rate_hz=8.0)
    assert [x - y for x, y in zip(m.true_steps(1), before, strict=True)] == [10, 10]
    drive(m, 1, -4, rate_hz=8.0, phase=phase)
    assert [x - y for x, y in zip(m.true_steps(1), before, strict=True)] == [6, 6]


def test_lost_steps_above_threshold_drift_a_coupled_pair_apart() -> None:
    m = motors(4, lost_step_probability=0.2, coupled_mismatch_max_steps=0)
    start = m.true_steps(2)
    drive(m, 2, 40, rate_hz=25.0)
    moved = [x - y for x, y in zip(m.true_steps(2), start, strict=True)]
    lost = [t.lost_steps for t in m.truth() if t.channel == 2]
    assert all(d < 40 for d in moved) and [40 - d for d in moved] == lost
    assert sum(lost) > 0


def test_end_stop_and_truth_units() -> None:
    m = motors(5, power_up_offset_max_steps=0, coupled_mismatch_max_steps=0)
    drive(m, 3, 80, rate_hz=5.0)  # middle travel is ±50 steps, end stop 2 beyond
    assert m.true_steps(3) == (52,)
    j = m.joint_positions()
    assert abs(j["Joint_3_1"] - 52 * 0.625e-3) < 1e-12
    rot = next(t for t in m.truth() if t.channel == 0)
    assert rot.unit == "rad" and rot.joint == "Joint_0"


def test_default_error_model_is_no_milder_than_the_issue_asks() -> None:
    """Teeth off the zero, coupled pairs apart by >= 1 step, >= 1 % loss above 8 Hz."""
    cfg = SimMotorsConfig()
    assert cfg.lost_step_rate_threshold_hz <= 8.0 and cfg.lost_step_probability >= 0.01
    assert cfg.coupled_mismatch_min_steps >= 1
    grids, gaps = [], []
    for seed in range(40):
        m = SimMotors.from_step_model(cfg, np.random.default_rng(seed), step_model(), {"Joint_0"})
        grids += list(m.grid_offset_steps)
        pair = m.true_steps(1)
        gaps.append(abs(pair[0] - pair[1]))
        # the joint value includes the fraction: it is not on the step grid
        t = m.truth()[0]
        assert t.position == pytest.approx((t.steps + m.grid_offset_steps[0]) * 2.68 / 340)
    assert max(abs(g) for g in grids) <= 0.5 and np.std(grids) > 0.2
    assert min(gaps) >= 2  # clipping at the travel end aside, never together


def test_rare_losses_happen_at_any_rate() -> None:
    m = motors(9, lost_step_probability_any_rate=0.01, power_up_offset_max_steps=0)
    drive(m, 3, 40, rate_hz=2.0)
    drive(m, 3, -40, rate_hz=2.0)
    lost = sum(t.lost_steps for t in m.truth())
    assert 0 < lost < 10


def test_a_motor_powered_up_again_follows_the_valves_phase_zero() -> None:
    """A restored world is a robot powered up again: its MCU's valves start in phase 0 and
    each motor follows at once (one phase off: a step to it; two off: it stays), so its
    first step goes the way the count does. Before, a motor kept its old phase under
    phase-0 valves and its first step went wrong (2 steps off a verification)."""
    cfg = SimMotorsConfig(grid_offset_max_steps=0.0, lost_step_probability_any_rate=0.0)
    rng = np.random.default_rng(7)
    left = SimMotors.from_step_model(cfg, rng, step_model(), {"Joint_0"})
    # Where the last session left each motor: channel c at mechanical phase c (0..3).
    saved = left.state()
    saved["mech_phase"] = [[c] * len(row) for c, row in enumerate(saved["mech_phase"])]
    before = [list(row) for row in saved["steps"]]
    again = SimMotors.from_step_model(cfg, np.random.default_rng(8), step_model(), {"Joint_0"})
    assert again.restore(saved)
    SimMcu(cfg, np.random.default_rng(9), again)  # power-up: the valves at phase 0
    moved = [
        [a - b for a, b in zip(now, was, strict=True)]
        for now, was in zip(again.state()["steps"], before, strict=True)
    ]
    # phase 0: in place; 1: back to 0; 2: undefined, stays; 3: on to 0.
    assert moved == [[0], [-1, -1], [0, 0], [1]]
    synced = [c for c in range(4) if c != 2]
    for c in synced:
        start = again.true_steps(c)
        again.apply_phase(c, 1, 4.0)  # the MCU's first step up from phase 0
        assert [x - y for x, y in zip(again.true_steps(c), start, strict=True)] == [1] * len(start)
