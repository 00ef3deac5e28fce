"""The needle-hub marker: drawn only with a needle in the guides, found when one is loaded,
and read as the top chain's insertion joint while the hand pushes."""

from __future__ import annotations

import math

import numpy as np

from needled.sim.needle import NEEDLE_IN_GUIDES
from needled.vision.measure import JointSolver, points_from_observations
from needled.vision.track import RoiKalmanTracker

HUB = "Joint_4_1"
POSE = {"Joint_0": 0.3, "Joint_1_1": 0.012, "Joint_3_1": -0.01, "Joint_1_2": -0.004}
LOAD_S = 0.5  # the needle goes in at this time, the hand then pushes
SPEED_M_S = 0.02


def _push(t_s: float) -> dict[str, float]:
    """The robot held still; from LOAD_S a needle tilted 0.2 rad, pushed from -10 mm."""
    loaded = t_s >= LOAD_S
    q = -0.010 + SPEED_M_S * max(0.0, t_s - LOAD_S)
    return {**POSE, "Joint_2_1": 0.2, HUB: q, NEEDLE_IN_GUIDES: 1.0 if loaded else 0.0}


def test_the_hub_is_drawn_only_with_a_needle_in_the_guides(renderer_factory) -> None:
    r = renderer_factory(seed=5)
    assert HUB not in r.true_pixel_centres(_push(0.0))
    assert HUB in r.true_pixel_centres(_push(1.0))
    empty = r.render(0.0, lambda t: {**_push(0.0), NEEDLE_IN_GUIDES: 0.0}, 0).colour_bgr
    loaded = r.render(0.0, lambda t: {**_push(1.0), NEEDLE_IN_GUIDES: 1.0}, 1).colour_bgr
    u, v = (round(c) for c in r.true_pixel_centres(_push(1.0))[HUB])
    # Magenta where the hub is (red and blue high, green low), the drape where none is.
    b, g, red = (int(c) for c in loaded[v, u])
    assert red > g + 60 and b > g + 60, (b, g, red)
    assert abs(int(empty[v, u, 1]) - g) > 60


def test_the_camera_reads_the_push_from_the_hub(renderer_factory, markers, classes, bands, vcfg):
    r = renderer_factory(seed=21, occlusion_probability=0.0)
    tracker = RoiKalmanTracker(classes, bands, vcfg.detect, vcfg.measure, vcfg.track)
    solver = JointSolver(markers, vcfg.pairs, vcfg.measure)
    radius = {s.name: s.radius_m for s in markers.specs}
    errors_mm, found_at = [], None
    for k in range(75):  # 2.5 s at 30 fps: 2 s of pushing, 40 mm
        f = r.render(k / 30.0, _push, k)
        obs = tracker.update(f)
        got = solver.solve(points_from_observations(obs, f.intrinsics, radius))
        if f.capture_s < LOAD_S:
            assert HUB not in obs or obs[HUB].status != "ok"
            assert not got[HUB].measured
            continue
        if got[HUB].measured:
            found_at = found_at if found_at is not None else f.capture_s
            errors_mm.append((got[HUB].q - _push(f.capture_s)[HUB]) * 1000.0)
    assert found_at is not None
    # Out of view, a marker is searched for every search_every_frames frames.
    assert found_at - LOAD_S <= (vcfg.track.search_every_frames + 2) / 30.0
    assert len(errors_mm) >= 50
    rms = math.sqrt(float(np.mean(np.square(errors_mm[3:]))))
    assert rms < 0.5, errors_mm  # mm, a hand moving 0.67 mm a frame under 8 ms of blur
