"""``needled calibrate-camera``: calibrate the configured camera from views of a ChArUco
board held where it asks, and save the result as the file ``[vision.camera]
calibration_path`` names (or ``--out``).

On the cart a person holds the board: each pose is printed, and the view is taken once
the board has been seen, still, for a moment. In simulation the simulator's hand holds it
(its ``board`` control op), as steadily as a hand would. Run it with the robot idle; it
reads the camera's raw frames (never a previous calibration's).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path

from needled import config, logs
from needled.vision.camcal import CalibrationRefused, Holder, Person, SimHand, calibrate
from needled.vision.camera import Camera, source_factory
from needled.vision.charuco import BoardSpec


async def _run(args: argparse.Namespace, cfg: config.Config, base: Path) -> int:
    board = BoardSpec()
    if args.board_width_mm is not None:
        try:
            board = board.measured(args.board_width_mm)
        except ValueError as exc:
            print(f"needled calibrate-camera: {exc}", file=sys.stderr)
            return 2
    else:
        print(
            "needled calibrate-camera: the board's nominal size is the length reference"
            " (a print is ~0.1 % off: 0.45 mm at the robot); measure it and pass"
            " --board-width-mm",
            file=sys.stderr,
        )
    device = None
    cam_cfg = cfg.vision.camera
    holder: Holder = Person()
    if cfg.sim.enabled:
        from needled.sim.device import SimDevice

        device = SimDevice(cfg, base)
        await device.start()
        cam_cfg = cam_cfg.model_copy(update={"type": "shm", "shm_path": device.frames_path})
        assert device.client is not None
        holder = SimHand(device.client, BoardSpec())
    cam = Camera(source_factory(cam_cfg), cam_cfg)
    out = Path(args.out or cfg.vision.camera.calibration_path or base / "camera-calibration.json")
    try:
        res = await calibrate(cam, holder, board, person=device is None)
    except CalibrationRefused as exc:
        print(f"needled calibrate-camera: refused: {exc}", file=sys.stderr)
        return 1
    finally:
        cam.close()
        if device is not None:
            # Switch off only a simulator started for this run; a daemon's stays on.
            await (device.stop() if device.spawned else device.detach())
    cal = res["calibration"]
    cal.save(out)
    summary = {"file": str(out), **cal.to_dict(), "views_taken": res["views"]}
    print(json.dumps(summary, indent=2 if not args.json else None))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="needled calibrate-camera", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--config", default=None)
    ap.add_argument(
        "--out", default=None, help="file to write (default: the config's calibration_path)"
    )
    ap.add_argument(
        "--board-width-mm",
        type=float,
        default=None,
        help="the printed board measured across its squares' outer edges along the long side"
        " (nominal 270 mm), e.g. with a caliper: the calibration's length reference",
    )
    ap.add_argument("--json", action="store_true", help="one line of JSON on stdout")
    args = ap.parse_args(argv)
    try:
        cfg, path = config.load(args.config)
    except config.ConfigError as exc:
        print(f"needled calibrate-camera: {exc}", file=sys.stderr)
        return 2
    logs.setup(cfg.daemon.log_level)
    return asyncio.run(_run(args, cfg, path.parent))


if __name__ == "__main__":
    sys.exit(main())
