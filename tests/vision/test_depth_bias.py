"""The depth unit's bias map: fitted from board-like samples at the calibration's distances,
it corrects depth at the robot's distance (the stereo model: an inverse-depth offset)."""

from __future__ import annotations

import numpy as np
import pytest

from needled.vision.depthbias import DepthBias, DepthBiasError, fit_depth_model

W, H = 1280, 720


def _true_bias_per_mm2(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A smooth field (~150 px features), 0.4 mm at 450 mm: bias_mm = beta * z^2."""
    f = np.sin(u / 140.0 + 0.3) * np.cos(v / 160.0 - 0.5) + 0.5 * np.sin((u + v) / 230.0)
    return f * 0.4 / 450.0**2


def _views(rng: np.random.Generator, scale_error: float) -> list[tuple[np.ndarray, ...]]:
    """Board patches over the image at 260-390 mm, each a tilted plane."""
    out = []
    for cu, cv in [
        (640, 360),
        (300, 200),
        (980, 200),
        (300, 520),
        (980, 520),
        (640, 150),
        (640, 570),
        (200, 360),
        (1080, 360),
        (450, 360),
        (830, 360),
    ]:
        for z0 in (260.0, 330.0, 390.0):
            u = rng.uniform(cu - 260, cu + 260, 3000).clip(0, W - 1)
            v = rng.uniform(cv - 170, cv + 170, 3000).clip(0, H - 1)
            z = z0 + 0.05 * (u - cu) - 0.03 * (v - cv)
            d = (z + z * z * _true_bias_per_mm2(u, v)) * (1 + scale_error)
            d = d + rng.normal(0, 0.3, u.size)  # per-pixel noise after averaging frames
            out.append((u, v, d, z))
    return out


def test_the_map_fitted_near_corrects_depth_far() -> None:
    rng = np.random.default_rng(4)
    scale, bias, rms = fit_depth_model(_views(rng, 0.004), W, H)
    assert scale == pytest.approx(1 / 1.004, abs=3e-4)
    assert rms < 0.4  # the samples' noise, 0.3 mm
    # At the robot's distance, over the image's middle: reported (scaled) against true.
    u, v = np.meshgrid(np.arange(250, 1030, 20.0), np.arange(150, 570, 20.0))
    z = 450.0
    reported = (z + z * z * _true_bias_per_mm2(u, v)) * 1.004 * scale
    before = reported - z
    points = zip(reported.ravel(), u.ravel(), v.ravel(), strict=True)
    after = np.array([bias.correct_mm(r, a, b) - z for r, a, b in points])
    assert np.sqrt(np.mean(before**2)) > 0.15  # there was a bias to correct (0.2 mm RMS)
    assert np.sqrt(np.mean(after**2)) < 0.1, np.sqrt(np.mean(after**2))


def test_a_map_round_trips_and_nonsense_is_refused() -> None:
    grid = np.zeros((19, 33))
    grid[3, 4] = 2e-6
    bias = DepthBias(40, W, H, grid)
    again = DepthBias.from_dict(bias.to_dict())
    assert again.at(160.0, 120.0) == pytest.approx(2e-6)
    assert bias.correct_mm(450.0, 160.0, 120.0) == pytest.approx(450.0 / (1 - 2e-6 * 450.0))
    with pytest.raises(DepthBiasError, match="does not fit"):
        DepthBias.from_dict({**bias.to_dict(), "width_px": 640})
    with pytest.raises(DepthBiasError, match="finite"):
        DepthBias.from_dict({**bias.to_dict(), "offset_per_mm": (grid + np.nan).tolist()})
