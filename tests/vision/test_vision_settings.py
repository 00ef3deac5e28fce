from __future__ import annotations

import pytest
from pydantic import ValidationError

from needled.sim.settings import SimCameraConfig
from needled.vision.detect import ColourBands
from needled.vision.markers import MarkerModel
from needled.vision.settings import DetectConfig, TrackConfig, VisionConfig


def test_defaults_are_valid_and_frozen() -> None:
    cfg = VisionConfig()
    assert cfg.camera.type == "realsense" and cfg.track.tracker == "roi_kalman"
    assert (cfg.camera.width_px, cfg.camera.height_px) == (1280, 720)
    with pytest.raises(ValidationError):
        cfg.jpeg_quality = 10  # type: ignore[misc]


def test_unknown_keys_and_out_of_range_values_are_refused() -> None:
    with pytest.raises(ValidationError, match="extra"):
        VisionConfig.model_validate({"trackerz": "kcf"})
    with pytest.raises(ValidationError):
        TrackConfig(tracker="goturn")  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        SimCameraConfig(depth_subpixel=-0.1)
    with pytest.raises(ValidationError, match="depth_min_mm"):
        DetectConfig(depth_min_mm=500, depth_max_mm=400)


def test_every_urdf_marker_has_exactly_one_colour_band(markers: MarkerModel) -> None:
    bands = ColourBands(VisionConfig().colours)
    for spec in markers.specs:
        hits = [n for n in bands.bands if _in_band(bands, n, spec.rgba)]
        assert len(hits) == 1, (spec.name, hits)
    names = {s.name: bands.classify_rgba(s.rgba) for s in markers.specs}
    assert names["Ref_0"] == "green" and names["Joint_1_2"] == "yellow"
    assert names["Ref_1"] == names["Ref_2"] == "blue"


def _in_band(bands: ColourBands, name: str, rgba: tuple[float, ...]) -> bool:
    import cv2
    import numpy as np

    px = np.array([[[rgba[2] * 255, rgba[1] * 255, rgba[0] * 255]]], np.uint8)
    return bool(bands.mask(cv2.cvtColor(px, cv2.COLOR_BGR2HSV), name)[0, 0])
