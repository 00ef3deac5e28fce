"""Configuration section ``[procedure]``: calibration, positioning and safety limits."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, field_validator

from needled.settings_base import Section


def _thesis_order() -> list[list[str]]:
    # Rotation; top side with middle; bottom side, in turn (the thesis's order). All at once
    # takes ~0.7x the time but moves every joint together through poses where the robot
    # hides its own markers (see config.toml).
    return [["Joint_0"], ["Joint_1_1", "Joint_3_1"], ["Joint_1_2"]]


class IdentifyConfig(Section):
    """``[procedure.identify]``: the identification sweep (service role)."""

    # Each channel is swept to six stops across this fraction of its travel (the rotation
    # over a smaller one: its markers leave the view), then four mixed stops.
    travel_frac: float = Field(default=0.85, gt=0.1, le=0.98)
    rotation_travel_frac: float = Field(default=0.6, gt=0.1, le=0.98)
    mixed_stops: int = Field(default=4, ge=0, le=50)
    # Frames per stop (the median of each marker over them is used).
    frames: int = Field(default=15, ge=3, le=300)
    # A fit that misses the camera by more than this (RMS, mm) is refused.
    max_residual_mm: float = Field(default=0.5, gt=0.0, le=10.0)
    # The needle line (kinematics/needle_line_fit.py): after the sweep's first stop, a needle
    # is held in the guides at this many poses (0: none), every other one the other way
    # round, pushed to each of needle_pushes_mm past the top guide, where the URDF has a
    # needle-hub marker and a hand holds the needle (the simulator's; on hardware the
    # engineer's prompts are not built yet, so it is skipped).
    needle_poses: int = Field(default=16, ge=0, le=50)
    needle_pushes_mm: list[Annotated[float, Field(gt=0.0, lt=1000.0)]] = Field(
        default_factory=lambda: [70.0, 120.0], min_length=2, max_length=10
    )
    # How far a guide hole may sit from its design place on its carriage, as the camera
    # sees it (mm, 1 sigma; an estimate: a few joints' origins of 0.2 mm and the zeros'
    # errors). It splits what the hub shows with the hub's own offset on the test needle.
    guide_sigma_mm: float = Field(default=0.5, gt=0.0, le=10.0)
    # A needle line that misses the hub by more than this (RMS, mm) is refused (the sweep's
    # result stands); the holes' clearance alone swings the hub a few tenths of a mm.
    needle_max_residual_mm: float = Field(default=1.0, gt=0.0, le=10.0)
    # The base's tilt (vision/baseplane.py): the depth images of this many frames at the
    # sweep's first stop (0: not read), the plate's pixels this far inside its faces' edges
    # and this near the plane a first guess of the camera's pose predicts (mm), and the
    # 1-sigma floors of its tilt (mrad) and height (mm) (estimates: the depth bias left
    # after the camera's calibration, ~0.1 mm, over the plate's 0.2 m, counted twice).
    plate_frames: int = Field(default=3, ge=0, le=30)
    plate_margin_mm: float = Field(default=5.0, ge=0.0, le=50.0)
    plate_gate_mm: float = Field(default=6.0, gt=0.0, le=50.0)
    plate_sigma_mrad: float = Field(default=1.0, gt=0.0, le=100.0)
    plate_height_sigma_mm: float = Field(default=0.2, gt=0.0, le=10.0)
    # The base's place across the plate and its turn (vision/plateedges.py): the plate's
    # outline in the colour images of those frames, its edges first searched for this far
    # (px) from where the plane and the first guess put them; 1-sigma floors of its place
    # (mm) and turn (mrad) (estimates: the edges read 0.03-0.08 mm, 0.05-0.2 mrad off on
    # rendered plates; a machined plate's edges are true to ~0.05 mm).
    plate_edge_search_px: float = Field(default=16.0, ge=3.0, le=100.0)
    plate_edge_sigma_mm: float = Field(default=0.1, gt=0.0, le=10.0)
    plate_turn_sigma_mrad: float = Field(default=0.3, gt=0.0, le=100.0)
    # Where a new identification is written; relative to the config's folder; "" = the
    # [kinematics] identification_path (so the next start loads it), else beside the journal.
    output_path: str = ""


class ProcedureConfig(Section):
    calibration_order: list[list[str]] = Field(default_factory=_thesis_order, min_length=1)
    # What the camera cannot see of the tip (needled/procedure/tip_bound.py): the needle's
    # radial play in each guide hole, the hand's depth error and the model's error at the
    # tip per axis (mm), for the 95 % bound shown with the guidance.
    guide_clearance_mm: float = Field(default=0.25, ge=0.0, le=5.0)
    # A needle-hub reading is refuted where more of the other markers seen put the hub
    # farther than this from where its disc is than put it within (mm; hubcheck.py).
    hub_witness_tolerance_mm: float = Field(default=10.0, gt=0.0, le=1000.0)
    hand_depth_sigma_mm: float = Field(default=0.2, ge=0.0, le=10.0)
    model_tip_sigma_mm: float = Field(default=0.8, ge=0.0, le=10.0)
    # The same while the robot is not identified (the URDF as given), per axis (mm).
    unidentified_model_tip_sigma_mm: float = Field(default=1.6, ge=0.0, le=20.0)
    # No part of the robot may come closer than this to an electrode in the patient (mm).
    electrode_clearance_mm: float = Field(default=3.0, ge=0.5, le=50.0)
    # Step rate of calibration and positioning moves (steps/s); at most motion.max_step_rate_hz.
    move_rate_hz: float = Field(default=8.0, gt=0.0, le=30.0)
    # Frames averaged for a coarse reading, and for a fine one (zero estimate, final check).
    coarse_frames: int = Field(default=6, ge=1, le=300)
    fine_frames: int = Field(default=15, ge=1, le=300)
    # A fine reading whose answer is clear ends after this many frames (at least; see
    # clear_margin_sigmas): the positioning check, calibration's zero estimates.
    fine_min_frames: int = Field(default=5, ge=3, le=300)
    # Clear: a lost-step verdict this many standard errors of its reading from the
    # tolerance; a zero estimate whose standard error is below zero_precision_steps.
    clear_margin_sigmas: float = Field(default=4.0, ge=1.0, le=20.0)
    zero_precision_steps: float = Field(default=0.05, gt=0.0, le=1.0)
    # Calibration reads a joint only from frames whose model sigma (the reading's
    # check_sigma) is at most this many steps. A joint left one oblique pair while a marker
    # hides reads millimetres off its usual pairs: seen, Joint_1_2 from its pair to the
    # Joint_0 marker alone (Ref_1 hidden), 3.2 steps sigma and 4.7 mm off, which failed the
    # camera's step check (bench calibration, seed 1000, nominal row, 1 run in 3-5) and
    # would have set a zero that far off. At calibration's poses its usual readings carry
    # 0.3-1.6 steps on this robot (diag traces, nominal and identified).
    zero_reading_max_sigma_steps: float = Field(default=2.0, gt=0.0, le=50.0)
    max_coarse_iterations: int = Field(default=4, ge=1, le=20)
    # Verification: move this many steps away and back; the camera must see the same zero
    # within this many steps each time, or calibration fails.
    verify_offset_steps: int = Field(default=4, ge=1, le=50)
    verify_tolerance_steps: float = Field(default=0.5, gt=0.0, le=5.0)
    # A group whose verification fails (a lost step) is zeroed again, up to this many times.
    verify_attempts: int = Field(default=3, ge=1, le=10)
    # Before zeroing, each coupled pair (two motors on one valve pair) is driven this many
    # steps past the end of its travel, into its mechanical end stop, and back: each motor
    # stops there on its own, so the pair starts square (motors that powered up apart skew
    # their carriage, which the camera reads as up to ~1 mm on the joint). 0 = never.
    square_overdrive_steps: int = Field(default=6, ge=0, le=30)
    # Calibration begins where the camera reads every joint: a joint it cannot read there
    # (something over its marker, say after a STOP) is stepped this many steps towards
    # count 0 (where it powered up, or its zero) and then the other way, one more such step out
    # each try, up to find_marker_tries tries, each read for at most find_marker_timeout_s.
    # 0 tries = calibration fails there, as before.
    find_marker_step_steps: int = Field(default=16, ge=1, le=100)
    find_marker_tries: int = Field(default=4, ge=0, le=20)
    find_marker_timeout_s: float = Field(default=1.5, gt=0.0, le=30.0)
    # Positioning: a channel this far (steps) from where the camera says it is has lost
    # steps; it is corrected up to max_corrections times, then the move FAULTs.
    lost_step_tolerance_steps: float = Field(default=0.5, gt=0.0, le=5.0)
    # The same for a coupled pair (two motors on one valve pair, the camera sees their
    # mean): when one of them loses a step the pair sits half a step off any count, which
    # no move of both can correct; a whole step lost still shows as 1.
    coupled_tolerance_steps: float = Field(default=0.75, gt=0.0, le=5.0)
    max_corrections: int = Field(default=3, ge=0, le=10)
    # Camera silent this long during motion -> safety shutdown (ms).
    camera_max_age_ms: float = Field(default=500.0, ge=50.0, le=10_000.0)
    # No state report from the MCU (sent every 20 ms) this long during motion -> safety
    # shutdown (ms). A backstop behind the link's own watchdog (motion.state_timeout_ms,
    # 250 ms, which also marks the position lost): longer, so that one acts first.
    mcu_report_max_age_ms: float = Field(default=400.0, ge=50.0, le=10_000.0)
    # Following error while positioning: camera vs the MCU's count at the frame's exposure,
    # in steps beyond 2.5 sigma of the camera's reading; None = off (see config.toml).
    following_error_max_steps: float | None = Field(default=4.0, gt=0.0, le=50.0)
    # Event-loop lag during motion beyond this -> safety shutdown (ms).
    loop_lag_limit_ms: float = Field(default=150.0, ge=5.0, le=5000.0)
    # Longest a camera measurement may take before it is a failure (s).
    measurement_timeout_s: float = Field(default=3.0, gt=0.0, le=60.0)
    # A shutdown cancels the running calibration or positioning task and waits this long
    # for it to end (s); motion is latched meanwhile, so a task that hangs cannot move.
    task_end_timeout_s: float = Field(default=2.0, gt=0.0, le=30.0)
    identify: IdentifyConfig = IdentifyConfig()

    @field_validator("calibration_order")
    @classmethod
    def _no_repeats(cls, order: list[list[str]]) -> list[list[str]]:
        flat = [j for group in order for j in group]
        if len(flat) != len(set(flat)) or any(not g for g in order):
            raise ValueError("each joint at most once, no empty group")
        return order
