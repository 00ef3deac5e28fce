"""Detection: colour blobs filtered like the thesis, sub-pixel centres, naming, ArUco."""

from __future__ import annotations

import cv2
import numpy as np

from needled.vision.detect import ArucoDetector, assign, detect_all, detect_colour
from needled.vision.frame import Frame, Intrinsics
from needled.vision.settings import ArucoConfig, DetectConfig, MeasureConfig, VisionConfig

INTR = Intrinsics(320, 240, 920.0, 920.0, 160.0, 120.0)


def _frame(img: np.ndarray, depth_mm: float | None = 400.0) -> Frame:
    depth = None if depth_mm is None else np.full(img.shape[:2], depth_mm, np.uint16)
    return Frame(0, 0.0, img, depth, INTR)


def _scene() -> np.ndarray:
    img = np.full((240, 320, 3), 120, np.uint8)
    cv2.circle(img, (80, 120), 15, (20, 20, 220), -1, cv2.LINE_AA)  # red disc
    cv2.rectangle(img, (180, 100), (210, 130), (20, 20, 220), -1)  # red square: rejected
    cv2.circle(img, (260, 60), 3, (20, 20, 220), -1)  # too small
    return img


def test_only_round_blobs_of_the_right_colour_pass(bands) -> None:
    dets = detect_colour(_frame(_scene()), "red", bands, DetectConfig(), MeasureConfig())
    assert len(dets) == 1
    assert abs(dets[0].u_px - 80) < 0.1 and abs(dets[0].v_px - 120) < 0.1
    assert abs(dets[0].major_px - 15.5) < 0.3  # cv2.circle fills centres within r + 0.5
    assert detect_colour(_frame(_scene()), "blue", bands, DetectConfig(), MeasureConfig()) == []


def test_depth_band_rejects_far_blobs(bands) -> None:
    far = _frame(_scene(), depth_mm=900.0)
    assert detect_colour(far, "red", bands, DetectConfig(), MeasureConfig()) == []


def test_roi_search_returns_full_image_coordinates(bands) -> None:
    dets = detect_colour(
        _frame(_scene()), "red", bands, DetectConfig(), MeasureConfig(), roi=(50, 90, 110, 150)
    )
    assert len(dets) == 1 and abs(dets[0].u_px - 80) < 0.1


def test_same_colour_markers_are_named_by_metric_size(classes, bands) -> None:
    img = np.full((240, 320, 3), 120, np.uint8)
    # At 400 mm and f = 920 px: Ref_1 (6.0 mm) -> 13.8 px, Ref_2 (5.5 mm) -> 12.65 px.
    cv2.circle(img, (220 * 16, 120 * 16), int(13.3 * 16), (230, 80, 20), -1, cv2.LINE_AA, 4)
    cv2.circle(img, (100 * 16, 120 * 16), int(12.15 * 16), (230, 80, 20), -1, cv2.LINE_AA, 4)
    blues = [c for c in classes if c.colour == "blue"]
    dets = detect_colour(_frame(img), "blue", bands, DetectConfig(), MeasureConfig())
    named = assign(dets, blues, 920.0, 920.0, 0.12)
    assert named["Ref_1"].u_px > 200 and named["Ref_2"].u_px < 120


def test_rendered_scene_with_clutter_finds_every_marker_once(
    renderer_factory, classes, bands
) -> None:
    cfg = VisionConfig()
    r = renderer_factory(seed=11, clutter_count=60, clutter_marker_colour_frac=0.8)
    q = {"Joint_0": 0.4, "Joint_1_2": -0.02}
    found = detect_all(r.render(0.0, lambda t: q), classes, bands, cfg.detect, cfg.measure)
    truth = r.true_pixel_centres(q)
    assert set(found) == set(truth)
    for n, d in found.items():
        assert np.hypot(d.u_px - truth[n][0], d.v_px - truth[n][1]) < 0.3, n


def test_aruco_centre_is_the_diagonal_intersection() -> None:
    marker = cv2.aruco.generateImageMarker(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), 3, 60
    )
    img = np.full((240, 320), 255, np.uint8)
    quad = np.float32([[100, 70], [175, 80], [170, 160], [95, 150]])
    src = np.float32([[0, 0], [59, 0], [59, 59], [0, 59]])
    h = cv2.getPerspectiveTransform(src, quad)
    warped = cv2.warpPerspective(marker, h, (320, 240), borderValue=255, flags=cv2.INTER_LINEAR)
    mask = cv2.warpPerspective(np.full_like(marker, 255), h, (320, 240))
    img[mask > 0] = warped[mask > 0]
    # Pad with a white quiet zone already there; ids map to names from config.
    det = ArucoDetector(ArucoConfig(ids={"Joint_3_1": 3}))
    found = det.detect(_frame(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)), MeasureConfig())
    assert set(found) == {"Joint_3_1"}
    centre = cv2.perspectiveTransform(np.float32([[[29.5, 29.5]]]), h)[0, 0]
    assert np.hypot(found["Joint_3_1"].u_px - centre[0], found["Joint_3_1"].v_px - centre[1]) < 0.5


def test_simulated_aruco_markers_are_found_at_their_centres(markers) -> None:
    from needled.sim.render import SimRenderer
    from needled.sim.settings import SimCameraConfig

    cfg = VisionConfig(marker_type="aruco")
    r = SimRenderer(
        SimCameraConfig(occlusion_probability=0.0), markers.copy(), seed=5, aruco_ids=cfg.aruco.ids
    )
    q = {"Joint_0": -0.3, "Joint_3_1": 0.01}
    found = ArucoDetector(cfg.aruco).detect(r.render(0.0, lambda t: q), cfg.measure)
    truth = r.true_pixel_centres(q)
    assert set(found) == set(truth)
    for n, d in found.items():
        # 10-16 mm squares give 4-6 px cells at 0.45 m: corners refine to a few tenths.
        assert np.hypot(d.u_px - truth[n][0], d.v_px - truth[n][1]) < 1.0, n
        assert d.depth_mm is not None
