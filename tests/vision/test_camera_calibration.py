"""Camera calibration: the file format, how a camera applies it, and `needled calibrate-camera`
against the simulator's true (as-built) lens."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from needled import config
from needled.sim.device import SimDevice
from needled.vision.calibration import CalibrationFileError, CameraCalibration
from needled.vision.camera import Camera, FrameSource
from needled.vision.depthbias import DepthBias
from needled.vision.frame import Frame, Intrinsics
from needled.vision.settings import CameraConfig

REPO = Path(__file__).resolve().parents[2]
INTR = Intrinsics(1280, 720, 921.5, 920.7, 638.2, 357.9, (0.07, -0.21, 1e-4, -2e-4, 0.05))


def _cal(**kw: object) -> CameraCalibration:
    base: dict[str, object] = {
        "intrinsics": INTR,
        "depth_scale": 0.996,
        "reprojection_rms_px": 0.08,
        "views": 19,
        "board": {"columns": 9},
    }
    return CameraCalibration(**{**base, **kw})  # type: ignore[arg-type]


def test_file_round_trip_and_refusals(tmp_path: Path) -> None:
    path = tmp_path / "cam.json"
    grid = np.zeros((19, 33))
    grid[9, 16] = 1.5e-6
    _cal(depth_bias=DepthBias(40, 1280, 720, grid)).save(path)
    again = CameraCalibration.load(path)
    assert again.intrinsics == INTR and again.depth_scale == 0.996
    assert again.depth_bias is not None and again.depth_bias.at(640.0, 360.0) == 1.5e-6
    data = json.loads(path.read_text())
    small = DepthBias(40, 640, 480, np.zeros((13, 17))).to_dict()
    for bad, why in (
        ({**data, "format": "x"}, "not a needled camera calibration"),
        ({**data, "version": 9}, "version 9 unknown"),
        ({**data, "depth_scale": 1.7}, "not plausible"),
        ({**data, "intrinsics": {**data["intrinsics"], "fx_px": float("nan")}}, "finite"),
        ({k: v for k, v in data.items() if k != "intrinsics"}, "malformed"),
        ({**data, "depth_bias": {**data["depth_bias"], "cell_px": 20}}, "does not fit"),
        ({**data, "depth_bias": small}, "another image size"),
    ):
        path.write_text(json.dumps(bad))
        with pytest.raises(CalibrationFileError, match=why):
            CameraCalibration.load(path)
    # A file from before the bias map loads, without one.
    path.write_text(json.dumps({k: v for k, v in data.items() if k != "depth_bias"}))
    assert CameraCalibration.load(path).depth_bias is None
    path.write_text("{not json")
    with pytest.raises(CalibrationFileError, match="not JSON"):
        CameraCalibration.load(path)


class _Source(FrameSource):
    def __init__(self, intr: Intrinsics) -> None:
        self.intrinsics = intr
        self.seq = 0

    def open(self) -> None:
        pass

    def read(self, timeout_s: float) -> Frame | None:
        self.seq += 1
        colour = np.zeros((self.intrinsics.height_px, self.intrinsics.width_px, 3), np.uint8)
        return Frame(self.seq, 0.0, colour, None, self.intrinsics, 1.0)

    def close(self) -> None:
        pass


def test_a_calibrated_camera_delivers_its_own_optics() -> None:
    reported = Intrinsics(1280, 720, 920.0, 920.0, 640.0, 360.0)
    cam = Camera(lambda: _Source(reported), CameraConfig(), calibration=_cal())
    frame = cam.read_fresh(0.1)
    assert frame is not None and frame.intrinsics == INTR
    assert frame.depth_unit_mm == pytest.approx(0.996)
    assert cam.intrinsics == INTR
    # A file for another image size is refused: the camera reports why and delivers nothing.
    small = Camera(
        lambda: _Source(Intrinsics(640, 480, 460, 460, 320, 240)),
        CameraConfig(),
        calibration=_cal(),
    )
    assert small.read_fresh(0.1) is None
    assert "another image size" in small.detail


def test_calibrate_camera_finds_the_simulated_lens(
    full_config: config.Config, tmp_path: Path
) -> None:
    """The simulator's hand holds the board where the tool asks; the tool's intrinsics must
    match the simulator's TRUE lens (not what its camera reports) to issue 11's bounds."""
    cfg_path = tmp_path / "needled.toml"
    text = (REPO / "config.toml").read_text()
    text = text.replace(
        'urdf_path = "urdf/needle_robot.urdf"', f'urdf_path = "{REPO}/urdf/needle_robot.urdf"'
    )
    text = text.replace('path = "var/journal.sqlite3"', f'path = "{tmp_path}/journal.sqlite3"')
    cfg_path.write_text(text)
    cfg, _ = config.load(cfg_path)
    import asyncio

    # The image's middle, where the robot's markers are seen.
    pixels = [[u, v] for u in range(300, 1000, 40) for v in range(150, 580, 40)]

    async def truth() -> tuple[dict[str, object], list[float]]:
        device = SimDevice(cfg, tmp_path)
        await device.start()
        assert device.client is not None
        built = await device.client.request("build")
        bias = (await device.client.request("depth_bias_at", pixels=pixels))["bias_per_mm2"]
        await device.detach()
        return built, bias

    built, true_bias_per_mm2 = asyncio.run(truth())
    out = tmp_path / "cam.json"
    try:
        run = subprocess.run(
            [
                sys.executable,
                "-m",
                "needled",
                "calibrate-camera",
                "--config",
                str(cfg_path),
                "--out",
                str(out),
                "--json",
                # The person's caliper reads the print exactly here: the print's scale
                # must then leave the depth scale (the simulator's hand holds the board
                # it has, not the size it is told; a told size counted the scale twice).
                "--board-width-mm",
                f"{270.0 * float(built['board_print_scale']):.4f}",  # type: ignore[arg-type]
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
    finally:

        async def off() -> None:
            device = SimDevice(cfg, tmp_path)
            await device.start()
            await device.stop()

        asyncio.run(off())
    assert run.returncode == 0, run.stderr[-2000:]
    cal = CameraCalibration.load(out)
    true = built["camera_true"]
    reported = built["camera_reported"]
    assert isinstance(true, dict) and isinstance(reported, dict)
    i = cal.intrinsics
    assert cal.reprojection_rms_px <= 0.3
    for key in ("fx_px", "fy_px"):
        assert abs(i.to_dict()[key] / true[key] - 1.0) <= 0.002, (key, i, true)
    for key in ("cx_px", "cy_px"):
        assert abs(i.to_dict()[key] - true[key]) <= 1.0, (key, i, true)
    # ... and it is the calibration that is right, not the camera's report.
    assert abs(reported["fx_px"] / true["fx_px"] - 1.0) > abs(i.fx_px / true["fx_px"] - 1.0)
    # Depth: the unit reads [sim.camera] depth_scale_error_frac long; the measured board is
    # the length reference. 0.05 %: 0.2 mm at the robot (seen: 0.01-0.04 % over seeds).
    expected = 1.0 / (1.0 + cfg.sim.camera.depth_scale_error_frac)
    assert math.isclose(cal.depth_scale, expected, rel_tol=0.0005), (cal.depth_scale, expected)
    # The depth unit's bias, fitted from the board at 0.26-0.43 m, at the robot's 450 mm.
    assert cal.depth_bias is not None
    z_mm = 450.0
    true_mm = np.array(true_bias_per_mm2) * z_mm**2
    fitted_mm = np.array([cal.depth_bias.bias_mm(z_mm, u, v) for u, v in pixels])
    left_rms = float(np.sqrt(np.mean((fitted_mm - true_mm) ** 2)))
    true_rms = float(np.sqrt(np.mean(true_mm**2)))
    mean_mm = float(np.mean(fitted_mm - true_mm))
    print(f"depth bias at 450 mm: {true_rms:.3f} mm RMS, {left_rms:.3f} left ({mean_mm:.3f} mean)")
    assert true_rms > 0.15  # there is a bias to find (config: 0.4 mm at 450 mm)
    # Seen: 0.239 mm RMS, 0.067 left (-0.056 mm of it a mean offset the scale took).
    assert left_rms < 0.45 * true_rms, (left_rms, true_rms)


def test_a_measured_board_is_the_length_reference() -> None:
    from needled.vision.charuco import BoardSpec

    nominal = BoardSpec()
    printed = nominal.measured(270.45)  # a caliper across the 9 squares: 0.17 % large
    assert printed.square_mm == pytest.approx(30.05)
    assert printed.marker_mm == pytest.approx(22.0 * 270.45 / 270.0)
    assert printed.columns == nominal.columns and printed.dictionary == nominal.dictionary
    for wrong in (250.0, float("nan")):  # another board, or no number
        with pytest.raises(ValueError, match="is not this one"):
            nominal.measured(wrong)
