"""The ChArUco calibration board: a printed artefact whose spec (squares, sizes, dictionary)
is written on it, so both the camera calibration and the simulator's hand that holds one
know it, as a person holding a real board does. It is the calibration's length reference.

A board's frame: origin at its top-left chessboard corner as printed, x along the columns,
y along the rows (down the print), z into the board (away from a camera that sees it).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class BoardSpec:
    # 9 x 6 squares of 30 mm on an A3 sheet: held 0.32 m from the camera it fills most of a
    # 1280 x 720 view, which is what separates the lens's distortion from its focal length
    # (the 7 x 5 A4 board at 0.38 m left a 0.3 % focal error in the simulator; 0.02 % here).
    # DICT_5X5_100, so its ids never collide with the robot's ArUco markers (DICT_4X4_50).
    columns: int = 9
    rows: int = 6
    square_mm: float = 30.0
    marker_mm: float = 22.0
    dictionary: str = "DICT_5X5_100"

    @property
    def width_m(self) -> float:
        return self.columns * self.square_mm / 1000.0

    @property
    def height_m(self) -> float:
        return self.rows * self.square_mm / 1000.0

    def measured(self, width_mm: float) -> BoardSpec:
        """This board as printed: ``width_mm`` measured across its squares' outer edges
        along its long side (nominal ``columns * square_mm``). A printer scales a sheet by
        ~0.1 %, and the board is the calibration's length reference: a caliper's reading
        is ten times better than the nominal size."""
        nominal_mm = self.columns * self.square_mm
        if not (math.isfinite(width_mm) and abs(width_mm / nominal_mm - 1.0) < 0.02):
            raise ValueError(
                f"a board {width_mm} mm wide is not this one ({nominal_mm:.1f} mm nominal,"
                " within 2 %)"
            )
        k = width_mm / nominal_mm
        return dataclasses.replace(self, square_mm=self.square_mm * k, marker_mm=self.marker_mm * k)

    def board(self) -> Any:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(
            (self.columns, self.rows), self.square_mm / 1000.0, self.marker_mm / 1000.0, d
        )

    def image(self, px_per_mm: float) -> NDArray[np.uint8]:
        """The print (grey levels), ``px_per_mm`` resolution, no margin."""
        size = (
            round(self.columns * self.square_mm * px_per_mm),
            round(self.rows * self.square_mm * px_per_mm),
        )
        return np.asarray(self.board().generateImage(size, marginSize=0), dtype=np.uint8)

    def to_dict(self) -> dict[str, Any]:
        return {
            "columns": self.columns,
            "rows": self.rows,
            "square_mm": self.square_mm,
            "marker_mm": self.marker_mm,
            "dictionary": self.dictionary,
        }


@dataclass(frozen=True)
class BoardPose:
    """Where a person is asked to hold the board, in the camera frame: its centre (m) and
    its tilts (deg) from facing the camera squarely (about the camera's x, then y, then a
    roll about the view axis)."""

    centre_m: tuple[float, float, float]
    tilt_x_deg: float = 0.0
    tilt_y_deg: float = 0.0
    roll_deg: float = 0.0

    def rotation(self) -> NDArray[np.float64]:
        """Board axes in the camera frame (columns: x, y, z)."""
        ax, ay, az = (np.radians(v) for v in (self.tilt_x_deg, self.tilt_y_deg, self.roll_deg))
        rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
        ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
        rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
        return np.asarray(rx @ ry @ rz, dtype=np.float64)

    def describe(self) -> str:
        x, y, z = (v * 1000.0 for v in self.centre_m)
        return (
            f"board centre {z:.0f} mm from the camera, {x:+.0f} mm right, {y:+.0f} mm down;"
            f" tilted {self.tilt_x_deg:+.0f} deg (top away) and {self.tilt_y_deg:+.0f} deg"
            f" (right away), rolled {self.roll_deg:+.0f} deg"
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "centre_m": list(self.centre_m),
            "tilt_x_deg": self.tilt_x_deg,
            "tilt_y_deg": self.tilt_y_deg,
            "roll_deg": self.roll_deg,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BoardPose:
        c = [float(v) for v in d["centre_m"]]
        if len(c) != 3 or not all(np.isfinite(c)) or not 0.1 < c[2] < 3.0:
            raise ValueError("board centre_m needs three finite values, 0.1 < z < 3 m")
        tilts = [float(d.get(k, 0.0)) for k in ("tilt_x_deg", "tilt_y_deg", "roll_deg")]
        if not all(np.isfinite(tilts)) or max(abs(t) for t in tilts[:2]) > 70.0:
            raise ValueError("board tilts must be finite and within +-70 deg")
        return cls((c[0], c[1], c[2]), *tilts)


def guided_poses(distance_m: float = 0.32) -> list[BoardPose]:
    """The views a person is asked for: square-on near and far, tilted both ways about
    both axes (what separates focal length from distance), and moved into the image's
    corners (what the lens distortion shows in), and far. 22 views."""
    poses = [
        BoardPose((0.0, 0.0, distance_m)),
        BoardPose((0.0, 0.0, distance_m * 0.8), roll_deg=90.0),
        BoardPose((0.0, 0.0, distance_m * 1.2), roll_deg=10.0),
    ]
    # Steep tilts: the foreshortening across the board is what pins the focal length (a
    # square-on board only fixes focal length / distance, and lens distortion mimics a
    # focal change near the centre).
    for tx, ty in ((40, 0), (-40, 0), (0, 40), (0, -40), (30, 30), (-30, -30), (30, -30)):
        poses.append(BoardPose((0.0, 0.0, distance_m), float(tx), float(ty), 5.0))
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1), (1, 0), (-1, 0), (0, 1), (0, -1)):
        z = distance_m * 1.05
        # Centres about two thirds of the way to the image edge at this depth.
        poses.append(
            BoardPose((sx * 0.19 * z, sy * 0.11 * z, z), float(-12 * sy), float(12 * sx), 0.0)
        )
    poses.append(BoardPose((0.0, 0.0, distance_m * 0.9), 30.0, -15.0, -20.0))
    # Far, near where the robot's markers are seen (0.43 m at the default): what separates
    # the depth unit's scale from its bias (an inverse-depth offset), which views over a
    # narrow range of distance cannot (0.1 mm of bias at 450 mm was left without them).
    for tx, ty in ((0, 0), (25, 0), (0, -25)):
        poses.append(BoardPose((0.0, 0.0, distance_m * 1.35), float(tx), float(ty), 3.0))
    return poses
