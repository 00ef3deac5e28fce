"""Scanner frames: the registration that maps scanner coordinates to the robot's.

The planning system speaks scanner LPS (DICOM) or RAS (3D Slicer); the robot plans in its
own base frame. One rigid transform, from a fiducial registration or OpenIGTLink's CLB,
links them; it is stored as robot <- scanner RAS, and LPS is RAS with x and y negated.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from needled.procedure.errors import RequestError


def T_ras_from(frame: str) -> np.ndarray:
    """T_ras_<frame>: LPS and RAS differ by the sign of x and y."""
    if frame == "scanner_lps":
        return np.diag([-1.0, -1.0, 1.0, 1.0])
    if frame == "scanner_ras":
        return np.eye(4)
    raise RequestError(f"unknown frame {frame!r}")


Point = tuple[float, float, float]


def as_point(p: Any) -> Point:
    """Three floats of a point (an array, a list): what requests and records carry."""
    return (float(p[0]), float(p[1]), float(p[2]))


def tilt_from_vertical_deg(direction: np.ndarray) -> float:
    """How far a needle pointing along ``direction`` (into the patient) leans from -z."""
    down = direction / np.linalg.norm(direction)
    return float(np.degrees(np.arccos(min(1.0, -float(down[2])))))


def pose_from_line(point_mm: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """4 x 4 pose: origin at ``point_mm``, z along ``direction`` (normalised here)."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, np.cross(z, x), z, point_mm
    return m


class ScannerRegistration:
    """T_robot_scanner_ras (mm) once loaded; None before."""

    def __init__(self) -> None:
        self.T_robot_ras: np.ndarray | None = None
        self.info: dict[str, Any] | None = None

    def load(self, T_robot_frame_mm: np.ndarray, source: str, frame: str) -> dict[str, Any]:
        """Load ``T_robot_<frame>`` (4 x 4, mm); returns the record to journal. A matrix
        that is not a finite proper rigid transform raises ValueError and changes nothing."""
        record = self.check(T_robot_frame_mm, source, frame)
        self.apply(record)
        return record

    def check(self, T_robot_frame_mm: np.ndarray, source: str, frame: str) -> dict[str, Any]:
        """Validate ``T_robot_<frame>`` and return the record that :meth:`apply` loads (and
        the caller journals first); ValueError for anything but a finite proper rigid
        transform. Changes nothing."""
        m = np.asarray(T_robot_frame_mm, dtype=float)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise ValueError("a registration is a finite 4 x 4 matrix")
        r = m[:3, :3]
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
            raise ValueError("the registration's rotation is not a proper rotation")
        T = m @ T_ras_from(frame)
        return {
            "source": source,
            "frame": frame,
            "time_unix_s": time.time(),
            "T_robot_scanner_ras": T.tolist(),
        }

    def apply(self, record: dict[str, Any]) -> None:
        """Load a record made by :meth:`check`."""
        self.T_robot_ras = np.asarray(record["T_robot_scanner_ras"], dtype=float)
        self.info = {k: record[k] for k in ("source", "frame", "time_unix_s")}

    def to_robot_point(self, point: Point, frame: str) -> Point:
        if self.T_robot_ras is None:
            raise RequestError(
                f"frame {frame!r} needs a registration to the robot; none is loaded "
                "(register first, or send coordinates in the robot frame)"
            )
        return as_point(self.T_robot_ras @ T_ras_from(frame) @ np.array([*point, 1.0]))

    def to_scanner(self, pose_robot: np.ndarray, frame: str) -> np.ndarray:
        if self.T_robot_ras is None:
            raise RequestError("no registration loaded")
        return np.asarray(
            np.linalg.inv(T_ras_from(frame)) @ np.linalg.inv(self.T_robot_ras) @ pose_robot
        )
