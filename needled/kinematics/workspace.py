"""Reachable needle-tip workspace at given insertion depths (thesis §7.1, done properly).

Seeded samples of the actuated joints (uniform, a quarter of them at a joint limit); for
each, the needle line the robot holds (passive joints from the closed form), the tip at each
insertion depth (mm along the needle below the skin), then every limit, Pinocchio FK of both
chains (the tips must agree) and the needle-vs-frame collision check. Reported per depth:
reachable count, x/y extents and the convex-hull area of the tip positions, optionally a PNG.

CLI: ``needled workspace --depths-mm 0,40 [--samples N] [--png FILE] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
from scipy.spatial import ConvexHull

from needled.kinematics.ik import ORDER, ClosedFormIK
from needled.kinematics.model import RobotModel
from needled.kinematics.settings import KinematicsConfig

#: The thesis's reachable extents (cm), first depth and 4 cm deeper (its own geometry).
THESIS_CM = {"first_depth": (13.7, 13.6), "first_plus_4cm": (14.2, 15.0)}


def sample_tips(ik: ClosedFormIK, depth_mm: float, n: int, seed: int = 0) -> np.ndarray:
    """Reachable tip positions (mm, robot frame), shape (k, 3), for ``n`` joint samples."""
    g, lo, hi = ik.geo, ik.geo.lower, ik.geo.upper
    rng = np.random.default_rng(seed)

    def draw(name: str) -> np.ndarray:
        # Uniform inside the limits, plus a quarter of the samples exactly at a limit: the
        # hull's boundary comes from joint extremes, which uniform sampling rarely hits.
        v = rng.uniform(lo[name], hi[name], n)
        at = rng.random(n) < 0.25
        v[at] = np.where(rng.random(int(at.sum())) < 0.5, lo[name], hi[name])
        return v

    phi, x1, x2, y3 = (draw(j) for j in ("Joint_0", "Joint_1_1", "Joint_1_2", "Joint_3_1"))
    hgt = g.top_height_m - g.bot_height_m
    ut, ub = g.top_u0_m + x1, g.bot_u0_m + g.s_x_bot * x2
    v = g.top_v0_m + g.s_y_top * y3
    ln = np.hypot(ub - ut, hgt)
    alpha = np.arctan2(-(ub - ut), hgt)
    # Distance along the needle from the top guide to the tip at this depth.
    along = g.top_height_m * ln / hgt + depth_mm * 1e-3
    q = np.stack(
        [
            phi,
            x1,
            g.s_tilt_top * alpha,
            y3,
            g.s_ins_top * (along - g.tip_dist_top_m),
            x2,
            g.s_tilt_bot * alpha,
            g.s_y_bot * (v - g.bot_v0_m),
            g.s_ins_bot * (along - ln - g.tip_dist_bot_m),
        ],
        axis=1,
    )
    ok = np.ones(n, dtype=bool)
    for i, name in enumerate(ORDER):
        ok &= (q[:, i] >= lo[name] - 1e-12) & (q[:, i] <= hi[name] + 1e-12)
    ok &= along <= g.needle_length_m
    ok &= depth_mm <= ik.cfg.max_insertion_mm + 1e-9
    pm, data = ik.model.model, ik.model.new_data()
    gdata = ik.collision.new_data()
    f1, f2 = ik.frame_ids[2], ik.frame_ids[3]
    idx = [ik.model.joints[name].index_q for name in ORDER]
    tips = []
    qv = np.zeros(pm.nq)
    for k in np.flatnonzero(ok):
        qv[idx] = q[k]
        pin.forwardKinematics(pm, data, qv)
        t1 = pin.updateFramePlacement(pm, data, f1).translation
        t2 = pin.updateFramePlacement(pm, data, f2).translation
        if np.linalg.norm(t1 - t2) > ik.tol_m:
            continue
        if ik.cfg.collision_check and ik.collision.check(data, gdata) is not None:
            continue
        tips.append(t1 * 1e3)
    return np.array(tips).reshape(-1, 3)


def summarize(tips: np.ndarray) -> dict[str, float]:
    """Extents (mm) and convex-hull area (cm²) of the tips' x/y positions."""
    if len(tips) < 3:
        return {
            "reachable": len(tips),
            "x_extent_mm": 0.0,
            "y_extent_mm": 0.0,
            "hull_area_cm2": 0.0,
        }
    xy = tips[:, :2]
    hull = ConvexHull(xy)
    return {
        "reachable": len(tips),
        "x_min_mm": float(xy[:, 0].min()),
        "x_max_mm": float(xy[:, 0].max()),
        "y_min_mm": float(xy[:, 1].min()),
        "y_max_mm": float(xy[:, 1].max()),
        "x_extent_mm": float(np.ptp(xy[:, 0])),
        "y_extent_mm": float(np.ptp(xy[:, 1])),
        "hull_area_cm2": float(hull.volume) / 100.0,  # 2-D hull "volume" is its area
    }


def plot(results: list[tuple[float, np.ndarray]], path: Path) -> None:
    """Scatter of reachable tips per depth with convex hulls, equal axes, in mm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 6.0), dpi=150)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (depth, tips) in enumerate(results):
        c = colours[i % len(colours)]
        if len(tips) == 0:
            continue
        s = summarize(tips)
        ax.scatter(tips[:, 0], tips[:, 1], s=1.5, alpha=0.25, color=c, rasterized=True)
        if len(tips) >= 3:
            h = ConvexHull(tips[:, :2])
            loop = np.append(h.vertices, h.vertices[0])
            ax.plot(
                tips[loop, 0],
                tips[loop, 1],
                color=c,
                lw=1.5,
                label=(
                    f"depth {depth:g} mm: {s['x_extent_mm'] / 10:.1f} × "
                    f"{s['y_extent_mm'] / 10:.1f} cm, hull {s['hull_area_cm2']:.0f} cm²"
                ),
            )
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm, robot frame)")
    ax.set_ylabel("y (mm, robot frame)")
    ax.set_title(
        "Reachable needle-tip positions (limits, FK of both chains, collision)", fontsize=9
    )
    ax.grid(True, lw=0.3)
    ax.legend(loc="upper right", fontsize=7)
    fig.text(
        0.01,
        0.005,
        "Thesis (its unpublished geometry): 13.7 × 13.6 cm at the first depth, "
        "14.2 × 15 cm 4 cm deeper. Depth = along the needle below the skin.",
        fontsize=6,
        color="0.3",
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """``needled workspace``: print a summary (or one JSON object) and optionally a PNG."""
    ap = argparse.ArgumentParser(prog="needled workspace", description=__doc__.split("\n")[0])
    ap.add_argument("--depths-mm", default="0,40", help="comma-separated insertion depths (mm)")
    ap.add_argument("--samples", type=int, default=20000, help="joint samples per depth")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--urdf", default=None, help="URDF (default: the repository's)")
    ap.add_argument("--png", default=None, help="write the plot to this file")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    try:
        depths = [float(x) for x in a.depths_mm.split(",") if x.strip()]
    except ValueError:
        print(f"bad --depths-mm {a.depths_mm!r}", file=sys.stderr)
        return 2
    cfg = KinematicsConfig()
    model = RobotModel.load(a.urdf) if a.urdf else RobotModel.load()
    ik = ClosedFormIK(model, cfg)
    results = [(d, sample_tips(ik, d, a.samples, a.seed)) for d in depths]
    out = {
        "urdf": str(model.urdf_path),
        "samples_per_depth": a.samples,
        "depths": [{"depth_mm": d, **summarize(t)} for d, t in results],
        "thesis_cm": {
            "first_depth_x_y": THESIS_CM["first_depth"],
            "first_plus_4cm_x_y": THESIS_CM["first_plus_4cm"],
        },
    }
    if a.png:
        plot(results, Path(a.png))
        out["png"] = a.png
    if a.json:
        print(json.dumps(out))
    else:
        for r in out["depths"]:
            print(
                f"depth {r['depth_mm']:g} mm: {r['reachable']} reachable of {a.samples}, "
                f"x {r['x_extent_mm'] / 10:.1f} cm × y {r['y_extent_mm'] / 10:.1f} cm, "
                f"hull {r['hull_area_cm2']:.1f} cm²"
            )
        print("thesis: 13.7 × 13.6 cm (first depth), 14.2 × 15 cm (4 cm deeper)")
    return 0 if all(math.isfinite(r["x_extent_mm"]) for r in out["depths"]) else 1
