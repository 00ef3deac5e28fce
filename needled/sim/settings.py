"""Configuration section ``[sim]``: the simulated robot world, a device of its own.

``[sim] enabled`` is the one switch: with it on, the daemon starts (or finds running) the
simulator process and reaches it as it reaches hardware: the MCU on the simulator's
pseudo-terminal, the camera through its shared-memory frames, whatever ``[motion] port`` and
``[vision.camera] type`` say (those name the real devices).
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from needled.settings_base import Section
from needled.sim.needle import SimNeedleConfig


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


class SimCameraConfig(Section):
    """The simulated D435i (``[sim.camera]``): pose (truth), optics and error model.

    The pose is the camera in the robot frame: it starts looking straight down (camera z =
    robot -z, camera x = robot x) from ``position_mm``, then is tilted by the three angles
    (applied about the camera's own x, y, z axes in that order).
    """

    width_px: int = Field(default=1280, ge=64, le=4096)
    height_px: int = Field(default=720, ge=48, le=4096)
    fx_px: float = Field(default=920.0, gt=0.0, le=20_000.0)
    fy_px: float = Field(default=920.0, gt=0.0, le=20_000.0)
    cx_px: float = Field(default=640.0, ge=0.0, le=4096.0)
    cy_px: float = Field(default=360.0, ge=0.0, le=4096.0)
    fps_hz: float = Field(default=30.0, gt=0.0, le=120.0)
    position_mm: tuple[float, float, float] = (40.0, -50.0, 450.0)
    tilt_x_deg: float = Field(default=5.0, ge=-45.0, le=45.0)
    tilt_y_deg: float = Field(default=-3.0, ge=-45.0, le=45.0)
    yaw_deg: float = Field(default=2.0, ge=-180.0, le=180.0)
    # Colour sensor noise (8-bit levels, 1 sigma) and the matte markers' reflectance.
    pixel_noise_8bit: float = Field(default=2.5, ge=0.0, le=50.0)
    marker_albedo: float = Field(default=0.8, gt=0.0, le=1.0)
    holder_radius_frac: float = Field(default=1.15, ge=1.0, le=5.0)
    holder_8bit: int = Field(default=205, ge=0, le=255)
    drape_8bit: int = Field(default=95, ge=0, le=255)
    # Depth: Intel's RMS = z^2 * subpixel / (f_depth * baseline); spatial correlation
    # (Gaussian sigma, px) from the stereo window; invalid (zero) pixel fraction; unit.
    depth_fx_px: float = Field(default=674.0, gt=0.0, le=20_000.0)
    depth_baseline_mm: float = Field(default=50.0, gt=0.0, le=1000.0)
    depth_subpixel: float = Field(default=0.08, ge=0.0, le=1.0)
    depth_correlation_px: float = Field(default=2.5, ge=0.0, le=50.0)
    depth_invalid_frac: float = Field(default=0.01, ge=0.0, le=0.5)
    depth_unit_mm: float = Field(default=1.0, gt=0.0, le=10.0)
    # Systematic depth scale error of this unit (fraction; D435 spec: <= 2 % at 2 m).
    depth_scale_error_frac: float = Field(default=0.004, ge=-0.05, le=0.05)
    # Motion blur: exposure time and the sub-frames averaged across it.
    exposure_ms: float = Field(default=8.0, ge=0.0, le=100.0)
    blur_samples: int = Field(default=5, ge=1, le=32)
    # Lighting: slow global gain swing (fraction, period) and a static gradient.
    light_swing_frac: float = Field(default=0.15, ge=0.0, le=0.9)
    light_period_s: float = Field(default=12.0, gt=0.0, le=3600.0)
    light_gradient_frac: float = Field(default=0.15, ge=0.0, le=0.9)
    # Background clutter on the drape; a share of it in marker colours.
    clutter_count: int = Field(default=24, ge=0, le=500)
    clutter_marker_colour_frac: float = Field(default=0.5, ge=0.0, le=1.0)
    # Partial occlusion (a cable or glove edge over one marker): start chance per frame,
    # how long it stays, and the largest covered fraction of the marker's diameter.
    occlusion_probability: float = Field(default=0.01, ge=0.0, le=1.0)
    occlusion_duration_ms: float = Field(default=400.0, ge=0.0, le=60_000.0)
    occlusion_max_frac: float = Field(default=0.3, ge=0.0, le=1.0)
    # Transport: frames lost and the delay from exposure to delivery.
    drop_probability: float = Field(default=0.01, ge=0.0, le=0.9)
    latency_ms: float = Field(default=45.0, ge=0.0, le=2000.0)
    # The lens distortion the camera REPORTS (OpenCV k1, k2, p1, p2, k3), as a RealSense
    # reports its factory calibration; the true lens differs ([sim.build]). Estimate: a
    # D435-class 1.9 mm colour lens at 1280 x 720.
    distortion: tuple[float, float, float, float, float] = (0.10, -0.22, 0.0, 0.0, 0.05)
    # Specular highlights: a lamp above the table is mirrored by a glossy disc at the point
    # where lamp, disc plane and camera meet the law of reflection; a marker whose disc holds
    # (or comes near) that point shows a spot of spot_frac of its radius, blended toward
    # white by gain (0 = off): a hole for a colour threshold. The lamp sits so that the
    # mirror point lies mid-workspace at carriage height: some poses shine. Estimate.
    light_position_mm: tuple[float, float, float] = (-115.0, 28.0, 1100.0)
    specular_gain: float = Field(default=0.8, ge=0.0, le=2.0)
    specular_spot_frac: float = Field(default=0.25, gt=0.0, le=2.0)
    # Clutter ON the robot, not only around it: cables and tubes lying across the frame
    # (drawn over the frame's low parts, under the raised carriages) and gloves beside it.
    cables_across: int = Field(default=2, ge=0, le=20)
    gloves_beside: int = Field(default=1, ge=0, le=10)


class SimBuildConfig(Section):
    """``[sim.build]``: the robot and camera AS BUILT, drawn once per simulated robot from
    ``[sim] seed``. The simulator renders, steps and scores this robot; needled sees only
    its pixels and serial bytes and knows only the nominal URDF, config and what the camera
    reports. Magnitudes are 1-sigma; each names its source or says it is an estimate."""

    enabled: bool = True
    # Marker discs glued by hand onto printed holders: centre off per axis in its body (mm).
    # Source: issue 11's bound (>= 0.3 mm); a hand-placed 10-16 mm disc.
    marker_offset_mm: float = Field(default=0.3, ge=0.0, le=10.0)
    # ... and its disc tilted on the holder (deg). Estimate.
    marker_tilt_deg: float = Field(default=0.5, ge=0.0, le=20.0)
    # Every URDF joint origin (printed links, FDM ~0.2 mm) off per axis (mm, deg), and each
    # moving joint's axis tilted (deg). Source: issue 11 (>= 0.2 mm, >= 0.2 deg).
    joint_origin_mm: float = Field(default=0.2, ge=0.0, le=10.0)
    joint_origin_deg: float = Field(default=0.2, ge=0.0, le=10.0)
    joint_axis_tilt_deg: float = Field(default=0.2, ge=0.0, le=10.0)
    # Each motor's rack pitch error (fraction). Source: the thesis's side travels measured
    # 68.7-70.6 mm for a nominal 70 (-1.9 % to +0.9 %); issue 11: >= 0.7 %.
    step_pitch_frac: float = Field(default=0.007, ge=0.0, le=0.1)
    # A coupled pair's two racks this far apart (mm): when their motors disagree by d, the
    # carriage yaws by d / separation (it is not their mean). Estimate: the platform's
    # rails sit at y = +-75 mm in the URDF.
    coupled_rack_separation_mm: float = Field(default=150.0, gt=10.0, le=1000.0)
    # Optional: one joint whose travel ends early at its upper end (the thesis's middle
    # joint reached 47-49 of its 62.5 mm: fraction 0.77); "" = none.
    short_travel_joint: str = ""
    short_travel_frac: float = Field(default=0.77, gt=0.2, le=1.0)
    # The camera's true optics vs what it reports: focal length (fraction), principal
    # point (px), and each distortion coefficient (absolute). Source: issue 11 (>= 0.5 %,
    # >= 2 px); the distortion spread is an estimate.
    focal_frac: float = Field(default=0.005, ge=0.0, le=0.2)
    principal_point_px: float = Field(default=2.0, ge=0.0, le=100.0)
    distortion_k1: float = Field(default=0.01, ge=0.0, le=1.0)
    distortion_k2: float = Field(default=0.02, ge=0.0, le=1.0)
    distortion_p: float = Field(default=0.0005, ge=0.0, le=0.1)
    # The depth unit's fixed spatial bias (mm at 450 mm, growing with z^2; correlation px):
    # a stereo unit's fixed pattern, besides its zero-mean noise. Estimate.
    depth_bias_mm: float = Field(default=0.4, ge=0.0, le=20.0)
    depth_bias_correlation_px: float = Field(default=120.0, ge=1.0, le=2000.0)
    # The ChArUco board someone prints for camera calibration: its print's scale error
    # (fraction; a laser printer, ~0.1 %). The calibration's length reference. Estimate.
    board_print_scale_frac: float = Field(default=0.001, ge=0.0, le=0.05)
    # How still a hand holds that board where asked (mm per axis, deg per angle). Estimate.
    hand_position_mm: float = Field(default=5.0, ge=0.0, le=100.0)
    hand_angle_deg: float = Field(default=2.0, ge=0.0, le=30.0)


class SimConfig(Section):
    """Simulation is the default runtime; ``enabled = false`` needs real hardware configured."""

    enabled: bool = True
    seed: int = Field(default=1, ge=0, le=2**32 - 1)
    # Where the simulator keeps its world between runs (true motor positions, the needle)
    # and says how to reach it (sim.json); relative to the config file's folder. Empty:
    # next to the journal, in a folder "sim".
    state_dir: Path | None = None
    # A simulator the daemon started exits (saving its world) once no daemon has held its
    # control channel for this long: it outlives a kill -9 of the daemon, as hardware
    # would, without lingering for ever.
    orphan_timeout_s: float = Field(default=30.0, gt=0.0, le=86_400.0)
    # SCHED_RR priority of the simulated MCU's clock (its event loop), 0 = normal. The real
    # MCU is a chip of its own that no PC load can delay; at normal priority, beside its own
    # camera renderer (a core) and two busy processes, this clock stalled 178 ms and the
    # daemon faulted on STATE reports a loaded machine, not the robot, had held back. Above
    # the daemon's own [daemon] realtime_priority: the MCU is never the one to wait. The
    # renderer stays at normal priority (a late frame is a dropped frame, as on USB).
    mcu_realtime_priority: int = Field(default=20, ge=0, le=99)
    motors: SimMotorsConfig = SimMotorsConfig()
    camera: SimCameraConfig = SimCameraConfig()
    needle: SimNeedleConfig = SimNeedleConfig()
    build: SimBuildConfig = SimBuildConfig()
