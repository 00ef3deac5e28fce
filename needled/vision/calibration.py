"""A camera's own calibration (``needled calibrate-camera``): intrinsics, lens distortion and
depth scale measured from views of a ChArUco board, saved as a file the config points to
(``[vision.camera] calibration_path``).

With a file, every frame the camera delivers carries the file's intrinsics and distortion
instead of the ones the device reports, its depth unit is scaled by the measured depth
scale (true distance / reported), and it carries the unit's measured bias map
(:mod:`needled.vision.depthbias`), which marker depths are corrected with. Without one,
the device's own values are used (a RealSense's factory calibration). A file made for
another image size is refused.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from needled.vision.depthbias import DepthBias, DepthBiasError
from needled.vision.frame import Frame, Intrinsics

FORMAT = "needled.camera-calibration"
VERSION = 1


class CalibrationFileError(ValueError):
    """A calibration file that cannot be used, with the reason."""


@dataclass(frozen=True)
class CameraCalibration:
    intrinsics: Intrinsics
    # True distance / distance the depth unit reports (1.004 = depth reads 0.4 % short).
    depth_scale: float
    reprojection_rms_px: float
    views: int
    board: dict[str, Any]
    # Standard errors (1 sigma) of fx, fy, cx, cy from the fit, px.
    intrinsics_std_px: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    depth_scale_std: float = 0.0
    created: str = ""
    # The depth unit's spatial bias (inverse-depth offsets), None in files made before it.
    depth_bias: DepthBias | None = None

    def apply(self, frame: Frame) -> Frame:
        """The frame as this calibration describes it (same pixels)."""
        i = frame.intrinsics
        if (i.width_px, i.height_px) != (self.intrinsics.width_px, self.intrinsics.height_px):
            raise CalibrationFileError(
                f"calibration is for {self.intrinsics.width_px} x {self.intrinsics.height_px}"
                f" px, the camera delivers {i.width_px} x {i.height_px}"
            )
        return dataclasses.replace(
            frame,
            intrinsics=self.intrinsics,
            depth_unit_mm=frame.depth_unit_mm * self.depth_scale,
            depth_bias=self.depth_bias,
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "created": self.created,
            "intrinsics": self.intrinsics.to_dict(),
            "intrinsics_std_px": list(self.intrinsics_std_px),
            "depth_scale": self.depth_scale,
            "depth_scale_std": self.depth_scale_std,
            "reprojection_rms_px": self.reprojection_rms_px,
            "views": self.views,
            "board": self.board,
            "depth_bias": None if self.depth_bias is None else self.depth_bias.to_dict(),
        }

    def save(self, path: Path) -> None:
        tmp = path.with_name(path.name + ".new")
        tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> CameraCalibration:
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise CalibrationFileError(f"{path}: cannot read: {exc.strerror}") from None
        except ValueError as exc:
            raise CalibrationFileError(f"{path}: not JSON: {exc}") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise CalibrationFileError(f"{path}: not a needled camera calibration")
        if data.get("version") != VERSION:
            raise CalibrationFileError(f"{path}: version {data.get('version')!r} unknown")
        try:
            intr = Intrinsics.from_dict(data["intrinsics"])
            scale = float(data["depth_scale"])
            rms = float(data["reprojection_rms_px"])
            std = tuple(float(v) for v in data.get("intrinsics_std_px", (0, 0, 0, 0)))
            bias_data = data.get("depth_bias")
            bias = None if bias_data is None else DepthBias.from_dict(bias_data)
        except DepthBiasError as exc:
            raise CalibrationFileError(f"{path}: {exc}") from None
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationFileError(f"{path}: malformed: {exc!r}") from None
        if bias is not None and (bias.width_px, bias.height_px) != (intr.width_px, intr.height_px):
            raise CalibrationFileError(f"{path}: depth bias map is for another image size")
        values = [intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px, scale, rms, *intr.distortion]
        if not all(math.isfinite(v) for v in values) or intr.fx_px <= 0 or intr.fy_px <= 0:
            raise CalibrationFileError(f"{path}: intrinsics must be finite, focal > 0")
        if not 0.8 < scale < 1.25:
            raise CalibrationFileError(f"{path}: depth scale {scale} is not plausible")
        if len(std) != 4:
            raise CalibrationFileError(f"{path}: intrinsics_std_px needs four values")
        return cls(
            intr,
            scale,
            rms,
            int(data.get("views", 0)),
            dict(data.get("board", {})),
            (std[0], std[1], std[2], std[3]),
            float(data.get("depth_scale_std", 0.0)),
            str(data.get("created", "")),
            bias,
        )
