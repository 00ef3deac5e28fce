"""Configuration sections ``[vision]`` and ``[sim.camera]``.

Marker geometry (centres, normals, radii, colours) lives in the URDF only; this file holds
how the camera is read, how markers are found and tracked, and the simulated camera's error
model. Image coordinates are pixels (u right, v down); depth is millimetres along the optical
axis.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from needled.settings_base import Section


class ColourConfig(Section):
    """An HSV band for one marker colour. Hue in degrees (0-360); wraps when min > max."""

    hue_min_deg: float = Field(ge=0.0, le=360.0)
    hue_max_deg: float = Field(ge=0.0, le=360.0)
    saturation_min_8bit: int = Field(default=110, ge=0, le=255)
    value_min_8bit: int = Field(default=50, ge=0, le=255)


def _default_colours() -> dict[str, ColourConfig]:
    # Bands wide enough for a +-20 % lighting change on matte markers, narrow enough that
    # the neighbouring marker colours never overlap.
    return {
        "red": ColourConfig(hue_min_deg=340.0, hue_max_deg=16.0),
        "yellow": ColourConfig(hue_min_deg=40.0, hue_max_deg=70.0),
        "green": ColourConfig(hue_min_deg=95.0, hue_max_deg=165.0),
        "blue": ColourConfig(hue_min_deg=200.0, hue_max_deg=255.0),
        "magenta": ColourConfig(hue_min_deg=285.0, hue_max_deg=325.0),
    }


def _default_pairs() -> dict[str, str]:
    # Joint name -> reference marker name (markers are the URDF frames "marker_<name>").
    return {
        "Joint_0": "Ref_0",
        "Joint_1_1": "Ref_1",
        "Joint_1_2": "Ref_1",
        "Joint_3_1": "Ref_2",
        "Joint_4_1": "Joint_3_1",  # the needle-hub marker: the hand's push, live
    }


class CameraConfig(Section):
    """Which frame source to open and how to keep it open."""

    # The camera on the cart. With [sim] enabled the simulator's camera is used instead
    # (as type "shm"), whatever this says.
    type: Literal["realsense", "uvc", "replay", "shm"] = "realsense"
    width_px: int = Field(default=1280, ge=64, le=4096)
    height_px: int = Field(default=720, ge=48, le=4096)
    fps_hz: float = Field(default=30.0, gt=0.0, le=120.0)
    # A source that gives no frame for this long is reported "stalled"; after
    # reconnect_after_ms it is closed and reopened.
    stall_after_ms: float = Field(default=500.0, gt=0.0, le=60_000.0)
    reconnect_after_ms: float = Field(default=2000.0, gt=0.0, le=600_000.0)
    reconnect_interval_ms: float = Field(default=1000.0, gt=0.0, le=60_000.0)
    realsense_serial: str = ""
    uvc_device_index: int = Field(default=0, ge=0, le=64)
    # A UVC camera reports no intrinsics: give them (calibrate with cv2.calibrateCamera).
    uvc_fx_px: float = Field(default=920.0, gt=0.0, le=20_000.0)
    uvc_fy_px: float = Field(default=920.0, gt=0.0, le=20_000.0)
    uvc_cx_px: float = Field(default=640.0, ge=0.0, le=4096.0)
    uvc_cy_px: float = Field(default=360.0, ge=0.0, le=4096.0)
    # Folder written by `needled record`; relative to the working directory.
    replay_path: str = ""
    replay_loop: bool = True
    # type "shm": the frame-ring file a camera process writes (needled/vision/shm.py).
    shm_path: str = ""
    # This camera's calibration (`needled calibrate-camera`): its intrinsics, distortion and
    # depth scale replace what the device reports. Relative to the config file's folder;
    # "" = use the device's own (a RealSense's factory values).
    calibration_path: str = ""


class ArucoConfig(Section):
    """ArUco markers instead of coloured circles (marker_type = "aruco")."""

    dictionary: str = "DICT_4X4_50"
    # Marker name -> ArUco id. The marker's centre and size still come from the URDF.
    ids: dict[str, int] = Field(
        default_factory=lambda: {
            "Joint_0": 0,
            "Joint_1_1": 1,
            "Joint_1_2": 2,
            "Joint_3_1": 3,
            "Ref_0": 4,
            "Ref_1": 5,
            "Ref_2": 6,
            "Joint_4_1": 7,  # the needle hub
        }
    )


class DetectConfig(Section):
    """The thesis's detector: HSV threshold, open/close, contour filters."""

    open_kernel_px: int = Field(default=3, ge=1, le=31)
    close_kernel_px: int = Field(default=3, ge=1, le=31)
    min_area_px: float = Field(default=40.0, ge=1.0, le=1e6)
    max_area_px: float = Field(default=20_000.0, ge=1.0, le=1e7)
    # 4*pi*area/perimeter^2: 1 for a circle, ~0.785 for a square.
    min_circularity: float = Field(default=0.8, ge=0.0, le=1.0)
    # approxPolyDP vertex count (the thesis kept contours with more than 8).
    min_vertices: int = Field(default=8, ge=3, le=100)
    # Camera-distance band of accepted markers.
    depth_min_mm: float = Field(default=150.0, ge=0.0, le=10_000.0)
    depth_max_mm: float = Field(default=650.0, ge=1.0, le=10_000.0)
    # Accepted relative mismatch between the measured and the URDF marker radius.
    radius_tolerance_frac: float = Field(default=0.12, gt=0.0, le=1.0)

    @model_validator(mode="after")
    def _bands(self) -> DetectConfig:
        if self.min_area_px >= self.max_area_px:
            raise ValueError("min_area_px must be < max_area_px")
        if self.depth_min_mm >= self.depth_max_mm:
            raise ValueError("depth_min_mm must be < depth_max_mm")
        return self


class TrackConfig(Section):
    """Tracker choice. "roi_kalman" = detection in a predicted ROI + constant-velocity Kalman."""

    tracker: Literal["roi_kalman", "kcf", "csrt", "mosse", "medianflow"] = "roi_kalman"
    # Thesis policy for the OpenCV trackers: re-detect every N frames and on failure.
    redetect_every_frames: int = Field(default=200, ge=1, le=100_000)
    # ROI half-size = marker radius + margin + gain * predicted position sigma.
    roi_margin_px: float = Field(default=10.0, ge=0.0, le=500.0)
    roi_sigma_gain: float = Field(default=4.0, ge=0.0, le=50.0)
    # Constant-velocity model: white acceleration noise (px/s^2) and centre noise (px).
    kalman_accel_px_s2: float = Field(default=3000.0, gt=0.0, le=1e7)
    kalman_measurement_px: float = Field(default=0.08, gt=0.0, le=50.0)
    # How fast a marker's depth may drift apart from its in-plane motion (mm/s): the whole
    # robot rising on the patient, say. Lower = more averaging of the depth noise.
    depth_drift_mm_s: float = Field(default=0.3, gt=0.0, le=1000.0)
    # Misses in a row before a marker is searched for in the whole frame again.
    lost_after_frames: int = Field(default=4, ge=1, le=1000)
    # A marker not in view (hidden by the robot itself, say) is searched for in the whole
    # frame only every N frames: each search costs a full-frame HSV pass.
    search_every_frames: int = Field(default=10, ge=1, le=100_000)
    # A detection whose area is below this fraction of the expected is treated as
    # occluded: the filter coasts instead of being pulled off centre.
    occlusion_area_frac: float = Field(default=0.85, gt=0.0, le=1.0)
    # ... or whose axis ratio (minor / major) at rest falls this far below the marker's own
    # (learned while unhidden): a disc cut by a cable edge loses width across the cut about
    # twice as fast as area, and a cut of 5 % of the diameter already moves the centroid
    # by 2 % of the radius, which the area test alone lets through.
    occlusion_shape_drop: float = Field(default=0.01, gt=0.0, le=1.0)
    # A blob judged cut this many frames in a row is taken as it is and its shape learned
    # again: a disc seen at a new angle must not coast for ever.
    occlusion_max_frames: int = Field(default=20, ge=1, le=10_000)
    # A marker whose joint reading the geometry refuses this many frames in a row, a pair
    # off by wrong_blob_residual_mm or more, the others seen and agreeing, is held on the
    # wrong disc: its track is dropped, and the blob it held is not taken again for
    # false_blob_hold_s (vision/wrongblob.py).
    wrong_blob_frames: int = Field(default=15, ge=1, le=10_000)
    wrong_blob_residual_mm: float = Field(default=10.0, gt=0.0, le=1000.0)
    false_blob_hold_s: float = Field(default=5.0, ge=0.0, le=3600.0)


class MeasureConfig(Section):
    """From pixels to 3D and joint values."""

    # "plane": least-squares plane over the marker's depth pixels, evaluated at the
    # sub-pixel centre. "median": median depth over the marker (cheaper, biased on tilt).
    depth_mode: Literal["plane", "median"] = "plane"
    # Only pixels inside this fraction of the marker radius are used (edges mix depths).
    depth_inner_frac: float = Field(default=0.75, gt=0.05, le=1.0)
    depth_min_pixels: int = Field(default=12, ge=3, le=100_000)
    # Spatial correlation of the depth noise (Gaussian sigma, px): how many pixels make one
    # independent sample when the depth uncertainty is reported.
    depth_correlation_px: float = Field(default=2.5, ge=0.0, le=50.0)
    # Use every marker pair whose model distance depends on the joint alone, not just the
    # configured pair (more pairs: lower noise, and Joint_0 keeps its sensitivity).
    use_all_pairs: bool = True
    # Learn the camera's scale from marker pairs on one rigid body (URDF distance fixed):
    # corrects a depth scale error (D435: up to 2 %) or a focal-length error, which would
    # otherwise scale every measured distance. Averaged over scale_window_frames.
    scale_from_rigid_pairs: bool = True
    scale_window_frames: int = Field(default=300, ge=1, le=1_000_000)
    # Joint values farther outside the joint's URDF range than this are flagged invalid.
    range_margin_frac: float = Field(default=0.05, ge=0.0, le=1.0)
    # A joint fitted from several marker pairs is flagged invalid when one pair's measured
    # distance misses the model's at the fitted value by more than this (mm) and by more
    # than 5 sigma: one marker is then not where the model says it can be (taken for
    # another of its colour, or half hidden).
    # How well the model knows each marker's place on its body (mm, 1 sigma per axis) when
    # no identification says better: a disc glued by hand onto a printed holder. Measured
    # distances are weighed with it, so model error is not taken for a misread marker.
    marker_position_sigma_mm: float = Field(default=0.4, ge=0.0, le=10.0)
    max_pair_residual_mm: float = Field(default=1.0, gt=0.0, le=100.0)


class VisionConfig(Section):
    """Settings of the vision component (``[vision]``)."""

    enabled: bool = True
    marker_type: Literal["colour", "aruco"] = "colour"
    camera: CameraConfig = CameraConfig()
    colours: dict[str, ColourConfig] = Field(default_factory=_default_colours)
    aruco: ArucoConfig = ArucoConfig()
    detect: DetectConfig = DetectConfig()
    track: TrackConfig = TrackConfig()
    measure: MeasureConfig = MeasureConfig()
    pairs: dict[str, str] = Field(default_factory=_default_pairs)
    # Annotated JPEG for the UI: quality and the most frames per second encoded.
    jpeg_quality: int = Field(default=80, ge=10, le=100)
    jpeg_max_hz: float = Field(default=5.0, ge=0.0, le=120.0)
