"""``needled record``: write camera frames to a folder that the ``replay`` source reads.

Layout: ``meta.json`` (intrinsics, depth unit, source type) and ``frames.jsonl`` (one line
per frame: seq, capture_s, colour and depth file names), with lossless PNGs (16-bit for
depth). The command is needled/tools/record.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2

from needled.vision.frame import Frame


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
