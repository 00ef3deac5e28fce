"""``needled record``: write frames of the configured camera for the ``replay`` source.

The output is a folder of PNGs (needled/vision/record.py) or, named ``OUT.db3``, a
librealsense recording (needled/vision/rsfile.py). In simulation that camera is the
simulator's: one already serving the config's state folder, or one started for the
recording (switched off again after it)."""

from __future__ import annotations

import argparse
import asyncio
import sys
import time

from needled import config
from needled.vision.camera import Camera, CameraError, realsense_sdk, source_factory
from needled.vision.record import Recorder
from needled.vision.rsfile import WRITES, RealSenseRecorder
from needled.vision.settings import CameraConfig


def _camera_config(cfg: config.Config, base: object) -> tuple[CameraConfig, object | None]:
    if not cfg.sim.enabled:
        return cfg.vision.camera, None
    from needled.sim.device import SimDevice

    device = SimDevice(cfg, base)  # type: ignore[arg-type]
    asyncio.run(device.start())
    cam_cfg = cfg.vision.camera.model_copy(update={"type": "shm", "shm_path": device.frames_path})
    return cam_cfg, device


def _switch_off(cfg: config.Config, base: object, device: object | None) -> None:
    from needled.sim.device import SimDevice

    if isinstance(device, SimDevice) and device.started_here:

        async def off() -> None:
            again = SimDevice(cfg, base)  # type: ignore[arg-type]
            await again.start()
            await again.stop()

        asyncio.run(off())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="needled record", description=__doc__.split("\n")[0])
    ap.add_argument(
        "out", help="folder to write (new or empty), or a new .db3 file (librealsense's format)"
    )
    ap.add_argument("--config", default=None)
    ap.add_argument("--frames", type=int, default=90, help="frames to record")
    ap.add_argument("--timeout-s", type=float, default=30.0, help="give up after this long")
    ap.add_argument(
        "--png-compression",
        type=int,
        default=3,
        choices=range(10),
        metavar="0-9",
        help="zlib level of the lossless PNGs (default 3; 0 fastest and largest)",
    )
    args = ap.parse_args(argv)
    try:
        cfg, path = config.load(args.config)
    except config.ConfigError as exc:
        print(f"needled record: {exc}", file=sys.stderr)
        return 2
    source = "sim" if cfg.sim.enabled else cfg.vision.camera.type
    recorder: Recorder | RealSenseRecorder
    if args.out.lower().endswith(WRITES):
        try:  # before a simulator is started for it
            realsense_sdk()
        except CameraError as exc:
            print(f"needled record: a .db3 recording: {exc}", file=sys.stderr)
            return 2
        recorder = RealSenseRecorder(args.out, source)
        exists = recorder.path.exists()
    else:
        recorder = Recorder(args.out, source, args.png_compression)
        exists = (recorder.folder / "frames.jsonl").exists()
    if exists:
        print(f"needled record: {args.out} already holds a recording", file=sys.stderr)
        return 2
    cam_cfg, device = _camera_config(cfg, path.parent)
    cam = Camera(source_factory(cam_cfg), cam_cfg)
    deadline = time.monotonic() + args.timeout_s
    try:
        with recorder as rec:
            while rec.count < args.frames and time.monotonic() < deadline:
                frame = cam.read_fresh(0.5)
                if frame is not None:
                    rec.write(frame)
            n = rec.count
    finally:
        cam.close()
        _switch_off(cfg, path.parent, device)
    per_frame_mb = recorder.bytes_written / max(n, 1) / 1e6
    print(
        f"recorded {n} frames to {args.out} ({per_frame_mb:.2f} MB a frame; camera"
        f" {cam_cfg.type}, status {cam.status.value})"
    )
    return 0 if n == args.frames else 1


if __name__ == "__main__":
    sys.exit(main())
