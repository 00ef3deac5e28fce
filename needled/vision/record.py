"""``needled record``: write camera frames to a folder that the ``replay`` source reads.

Layout: ``meta.json`` (intrinsics, depth unit, source type) and ``frames.jsonl`` (one line
per frame: seq, capture_s, colour and depth file names), with lossless PNGs (16-bit for
depth). The camera is the one configured in ``[vision.camera]`` (``--config``), or the
simulated camera when the config file cannot be read.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2

from needled.vision.camera import Camera, build_camera, source_factory
from needled.vision.frame import Frame
from needled.vision.markers import MarkerModel
from needled.vision.settings import SimCameraConfig, VisionConfig


class Recorder:
    """Appends frames to a recording folder (created if missing; must be empty)."""

    def __init__(self, folder: str | Path, source_type: str) -> None:
        self.folder = Path(folder)
        self.source_type = source_type
        self.count = 0
        self._index: object = None

    def __enter__(self) -> Recorder:
        self.folder.mkdir(parents=True, exist_ok=True)
        if (self.folder / "frames.jsonl").exists():
            raise FileExistsError(f"{self.folder} already holds a recording")
        self._index = (self.folder / "frames.jsonl").open("w")
        return self

    def write(self, frame: Frame) -> None:
        if self.count == 0:
            meta = {
                "intrinsics": frame.intrinsics.to_dict(),
                "depth_unit_mm": frame.depth_unit_mm,
                "source": self.source_type,
                "format": 1,
            }
            (self.folder / "meta.json").write_text(json.dumps(meta, indent=1))
        colour = f"{frame.seq:07d}.png"
        cv2.imwrite(str(self.folder / colour), frame.colour_bgr)
        rec: dict[str, object] = {
            "seq": frame.seq,
            "capture_s": frame.capture_s,
            "colour": colour,
            "depth": None,
        }
        if frame.depth is not None:
            depth = f"{frame.seq:07d}_depth.png"
            cv2.imwrite(str(self.folder / depth), frame.depth)
            rec["depth"] = depth
        self._index.write(json.dumps(rec) + "\n")  # type: ignore[attr-defined]
        self._index.flush()  # type: ignore[attr-defined]
        self.count += 1

    def __exit__(self, *exc: object) -> None:
        if self._index is not None:
            self._index.close()  # type: ignore[attr-defined]


def _configured(path: str | None) -> tuple[VisionConfig, SimCameraConfig, str, int]:
    try:
        from needled import config

        cfg, _ = config.load(path)
        return cfg.vision, cfg.sim.camera, cfg.kinematics.urdf_path, cfg.sim.seed
    except Exception as exc:  # a missing/invalid file: record the simulated camera
        if path is not None:
            raise
        print(
            f"needled record: no usable config ({exc}); using the simulated camera", file=sys.stderr
        )
        default_urdf = Path(__file__).resolve().parents[2] / "urdf" / "needle_robot.urdf"
        return VisionConfig(), SimCameraConfig(), str(default_urdf), 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="needled record", description=__doc__.split("\n")[0])
    ap.add_argument("out", help="folder to write (new or empty)")
    ap.add_argument("--config", default=None)
    ap.add_argument("--frames", type=int, default=90, help="frames to record")
    ap.add_argument("--timeout-s", type=float, default=30.0, help="give up after this long")
    args = ap.parse_args(argv)
    vcfg, simcam, urdf, seed = _configured(args.config)
    if vcfg.camera.type == "sim":
        cam = build_camera(vcfg, simcam, MarkerModel.from_urdf(urdf), seed)
    else:
        cam = Camera(source_factory(vcfg.camera), vcfg.camera)
    deadline = time.monotonic() + args.timeout_s
    try:
        with Recorder(args.out, vcfg.camera.type) as rec:
            while rec.count < args.frames and time.monotonic() < deadline:
                frame = cam.read_fresh(0.5)
                if frame is not None:
                    rec.write(frame)
            n = rec.count
    except FileExistsError as exc:
        print(f"needled record: {exc}", file=sys.stderr)
        return 2
    finally:
        cam.close()
    print(
        f"recorded {n} frames to {args.out} (camera {vcfg.camera.type}, status {cam.status.value})"
    )
    return 0 if n == args.frames else 1


if __name__ == "__main__":
    sys.exit(main())
