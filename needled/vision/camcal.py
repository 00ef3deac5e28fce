"""Camera calibration from views of a ChArUco board: intrinsics and lens distortion by
OpenCV's calibrateCamera over the board's detected corners, then the depth unit's scale
and spatial bias map (:mod:`needled.vision.depthbias`) from where those views put the
board against where the depth image puts it.

The board's printed square size is the length reference: the intrinsics and the depth
scale are only as right as its print (a laser printer scales a sheet by ~0.1 %).
"""

from __future__ import annotations

import asyncio
import math
import sys
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from needled.vision.calibration import CameraCalibration
from needled.vision.camera import Camera
from needled.vision.charuco import BoardPose, BoardSpec, guided_poses
from needled.vision.depthbias import DepthBias, fit_depth_model
from needled.vision.frame import Frame, Intrinsics

# Pixels of a view's board that sample the depth model (a view has ~100 000).
DEPTH_SAMPLES_PER_VIEW = 4000

MIN_CORNERS = 8
# A fit whose corners miss their model by more than this (RMS) is refused: a board moved
# during a view, a bent board, a wrong board spec.
MAX_RMS_PX = 1.0
MIN_VIEWS = 6


class CalibrationRefused(ValueError):
    """The views do not make a calibration (too few, or they do not fit), with why."""


@dataclass
class View:
    """One held pose: corners averaged over its frames, and the depth frames."""

    ids: NDArray[np.int32]
    corners_px: NDArray[np.float64]  # N x 2
    depth_frames: list[Frame] = field(default_factory=list)


class BoardViews:
    """Collects views of one board from one camera."""

    def __init__(self, spec: BoardSpec) -> None:
        self.spec = spec
        self._board = spec.board()
        self._detector = cv2.aruco.CharucoDetector(self._board)
        self.views: list[View] = []
        self.size: tuple[int, int] | None = None
        self.reported: Intrinsics | None = None

    def detect(self, frame: Frame) -> tuple[NDArray[np.int32], NDArray[np.float64]] | None:
        grey = cv2.cvtColor(frame.colour_bgr, cv2.COLOR_BGR2GRAY)
        corners, ids, _m, _mi = self._detector.detectBoard(grey)
        if ids is None or len(ids) < MIN_CORNERS:
            return None
        return ids.ravel().astype(np.int32), corners.reshape(-1, 2).astype(np.float64)

    def add_view(self, frames: list[Frame]) -> int:
        """Average the corners seen in every one of ``frames`` (the board held still);
        returns how many corners the view kept (0: not used)."""
        seen = [d for d in (self.detect(f) for f in frames) if d is not None]
        if not seen:
            return 0
        common = set(seen[0][0].tolist())
        for ids, _ in seen[1:]:
            common &= set(ids.tolist())
        if len(common) < MIN_CORNERS:
            return 0
        keep = np.array(sorted(common), dtype=np.int32)
        stacks = []
        for ids, pts in seen:
            index = {int(i): k for k, i in enumerate(ids)}
            stacks.append(pts[[index[int(i)] for i in keep]])
        i0 = frames[0].intrinsics
        self.size = (i0.width_px, i0.height_px)
        self.reported = i0
        self.views.append(
            View(keep, np.mean(stacks, axis=0), [f for f in frames if f.depth is not None])
        )
        return len(keep)

    def solve(self) -> CameraCalibration:
        if len(self.views) < MIN_VIEWS or self.size is None or self.reported is None:
            raise CalibrationRefused(f"{len(self.views)} usable views; at least {MIN_VIEWS} needed")
        obj, img = [], []
        for v in self.views:
            o, i = self._board.matchImagePoints(
                v.corners_px.reshape(-1, 1, 2).astype(np.float32), v.ids
            )
            obj.append(o.astype(np.float32))
            img.append(i.astype(np.float32))
        rep = self.reported
        k0 = rep.matrix()
        # The fit is OpenCV's Brown-Conrady: a camera's coefficients in another model seed
        # it only where they mean nearly the same (inverse Brown: the tangential terms).
        seed = rep.distortion if rep.distortion_model != "kannala_brandt4" else (0.0,) * 5
        d0 = np.array(seed, dtype=np.float64)
        rms, k, dist, rvecs, tvecs, std_in, _std_ex, _per_view = cv2.calibrateCameraExtended(
            obj,
            img,
            self.size,
            k0.copy(),
            d0.copy(),
            # k3 stays what the camera reports: over a board's views it trades off against
            # k1, k2 and the focal length rather than being measured.
            flags=cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3,
        )
        if not math.isfinite(rms) or rms > MAX_RMS_PX:
            raise CalibrationRefused(
                f"corners miss the fitted camera by {rms:.2f} px RMS (limit {MAX_RMS_PX}):"
                " a board that moved, bent, or is not the one specified"
            )
        d = [float(x) for x in np.asarray(dist).ravel()[:5]]
        intr = Intrinsics(
            self.size[0],
            self.size[1],
            float(k[0, 0]),
            float(k[1, 1]),
            float(k[0, 2]),
            float(k[1, 2]),
            (d[0], d[1], d[2], d[3], d[4]),
        )
        scale, scale_std, used, bias = self._depth_model(intr, rvecs, tvecs)
        std = [float(x) for x in np.asarray(std_in).ravel()[:4]]
        return CameraCalibration(
            intrinsics=intr,
            depth_scale=scale,
            reprojection_rms_px=float(rms),
            views=len(self.views),
            board={**self.spec.to_dict(), "depth_views": used},
            intrinsics_std_px=(std[0], std[1], std[2], std[3]),
            depth_scale_std=scale_std,
            created=datetime.now(UTC).isoformat(timespec="seconds"),
            depth_bias=bias,
        )

    def _depth_model(
        self, intr: Intrinsics, rvecs: Any, tvecs: Any
    ) -> tuple[float, float, int, DepthBias | None]:
        """The depth unit's scale and bias map against the board: per view, the true depth
        at each pixel inside the board's corners is where its ray meets the board's plane
        (from the fitted pose), the reported one the frames' average there. Returns
        (scale, its standard error from the views' spread, views used, map or None)."""
        samples, ratios = [], []
        rng = np.random.default_rng(0)  # which pixels sample a view: any, reproducibly
        for v, rv, tv in zip(self.views, rvecs, tvecs, strict=True):
            if not v.depth_frames:
                continue
            r, _ = cv2.Rodrigues(rv)
            normal = r[:, 2]
            origin_mm = np.asarray(tv, dtype=np.float64).reshape(3) * 1000.0
            hull = cv2.convexHull(v.corners_px.astype(np.float32)).astype(np.int32)
            h, w = v.depth_frames[0].depth.shape  # type: ignore[union-attr]
            mask = np.zeros((h, w), np.uint8)
            cv2.fillConvexPoly(mask, hull, 255)
            vv, uu = np.nonzero(cv2.erode(mask, np.ones((9, 9), np.uint8)))
            if uu.size < 200:
                continue
            pick = rng.choice(uu.size, size=min(uu.size, DEPTH_SAMPLES_PER_VIEW), replace=False)
            uu, vv = uu[pick], vv[pick]
            stack = np.array([f.depth[vv, uu] for f in v.depth_frames], dtype=np.float64)  # type: ignore[index]
            # Average each pixel over the frames that have depth there (0 = no depth).
            counts = (stack > 0).sum(axis=0)
            ok = counts > 0
            reported_mm = stack.sum(axis=0)[ok] / counts[ok] * v.depth_frames[0].depth_unit_mm
            u_ok, v_ok = uu[ok].astype(np.float64), vv[ok].astype(np.float64)
            xs, ys = intr.rays(u_ok, v_ok)
            # The ray (xs, ys, 1) meets the plane n . p = n . origin at depth z.
            true_mm = float(normal @ origin_mm) / (normal[0] * xs + normal[1] * ys + normal[2])
            samples.append((u_ok, v_ok, reported_mm, true_mm))
            ratios.append(float(np.median(true_mm / reported_mm)))
        if not samples:
            return 1.0, 0.0, 0, None
        arr = np.array(ratios)
        std = float(arr.std(ddof=1) / math.sqrt(arr.size)) if arr.size > 1 else 0.0
        scale, bias, _rms_mm = fit_depth_model(samples, intr.width_px, intr.height_px)
        return scale, std, len(samples), bias


# ---------------------------------------------------------------- a calibration session
FRAMES_PER_VIEW = 4
STILL_PX = 0.5  # the board counts as still when its corners move less than this


class Holder(Protocol):
    async def hold(self, pose: BoardPose, spec: BoardSpec) -> None: ...
    async def release(self) -> None: ...


class SimHand:
    """The simulator's hand: holds its board where asked. The board it holds is ``design``
    (the file the simulator's print was made from; the simulator applies its printer's
    scale), whatever size the calibration was told it measures: the hand holds the board
    it has, and a measured spec handed on would apply the print's scale twice."""

    def __init__(self, client: Any, design: BoardSpec) -> None:
        self._client = client
        self._design = design

    async def hold(self, pose: BoardPose, spec: BoardSpec) -> None:
        d = self._design
        if (spec.columns, spec.rows, spec.dictionary) != (d.columns, d.rows, d.dictionary):
            raise ValueError(f"the simulator holds a {d.columns} x {d.rows} {d.dictionary} board")
        await self._client.request("board", pose=pose.to_dict(), spec=d.to_dict())

    async def release(self) -> None:
        await self._client.request("board", pose=None)


class Person:
    """A person at the cart, told where to hold the board on the terminal."""

    async def hold(self, pose: BoardPose, spec: BoardSpec) -> None:
        print(f"hold the {spec.columns} x {spec.rows} board: {pose.describe()}", file=sys.stderr)

    async def release(self) -> None:
        print("done: put the board away", file=sys.stderr)


async def _still_view(cam: Camera, views: BoardViews, timeout_s: float) -> list[Frame]:
    """FRAMES_PER_VIEW frames in a row in which the board's corners stay within STILL_PX of
    where they were: the board held still where asked (frames of it moving, or of where it
    was, never mix into a view)."""
    window: list[tuple[Frame, dict[int, np.ndarray]]] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        f = await asyncio.to_thread(cam.read_fresh, 0.5)
        if f is None:
            continue
        found = views.detect(f)
        if found is None:
            window.clear()
            continue
        corners = {int(i): p for i, p in zip(*found, strict=True)}
        window = [(g, c) for g, c in window if _close(c, corners)] + [(f, corners)]
        if len(window) >= FRAMES_PER_VIEW:
            return [g for g, _ in window[-FRAMES_PER_VIEW:]]
    return []


def _close(a: dict[int, np.ndarray], b: dict[int, np.ndarray]) -> bool:
    common = a.keys() & b.keys()
    return bool(common) and max(float(np.linalg.norm(a[i] - b[i])) for i in common) < STILL_PX


async def calibrate(cam: Camera, holder: Holder, spec: BoardSpec, person: bool) -> dict[str, Any]:
    views = BoardViews(spec)
    log: list[dict[str, Any]] = []
    try:
        for pose in guided_poses():
            await holder.hold(pose, spec)
            frames = await _still_view(cam, views, 120.0 if person else 20.0)
            kept = views.add_view(frames) if frames else 0
            log.append({"pose": pose.to_dict(), "frames": len(frames), "corners": kept})
    finally:
        await holder.release()
    result = views.solve()
    return {"calibration": result, "views": log}
