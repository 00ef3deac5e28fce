"""``needled record``: write camera frames to a folder that the ``replay`` source reads.

Layout: ``meta.json`` (intrinsics, depth unit, source type) and ``frames.jsonl`` (one line
per frame: seq, capture_s, colour and depth file names), with lossless PNGs (16-bit for
depth) at zlib ``png_compression`` (0-9; 3 by default: a D435 frame pair of 1280 x 720 is
~4.5 MB raw, ~1.7 MB at OpenCV's default 1). Encoding runs on ``workers`` threads so the
camera is read meanwhile; ``write`` blocks when ``max_pending`` frames wait, so a slow disk
slows the recording instead of losing frames. The command is needled/tools/record.py.
"""

from __future__ import annotations

import json
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2

from needled.vision.frame import Frame


class Recorder:
    """Appends frames to a recording folder (created if missing; must be empty)."""

    def __init__(
        self,
        folder: str | Path,
        source_type: str,
        png_compression: int = 3,
        workers: int = 2,
        max_pending: int = 8,
    ) -> None:
        if not 0 <= png_compression <= 9:
            raise ValueError(f"png_compression {png_compression} is not 0-9")
        self.folder = Path(folder)
        self.source_type = source_type
        self.count = 0
        self.bytes_written = 0
        self._params = [cv2.IMWRITE_PNG_COMPRESSION, png_compression]
        self._index: Any = None
        self._pool: ThreadPoolExecutor | None = None
        self._workers = workers
        self._slots = threading.BoundedSemaphore(max_pending)
        self._pending: list[Future[dict[str, object]]] = []
        self._lock = threading.Lock()

    def __enter__(self) -> Recorder:
        self.folder.mkdir(parents=True, exist_ok=True)
        if (self.folder / "frames.jsonl").exists():
            raise FileExistsError(f"{self.folder} already holds a recording")
        self._index = (self.folder / "frames.jsonl").open("w")
        self._pool = ThreadPoolExecutor(self._workers, thread_name_prefix="record")
        return self

    def write(self, frame: Frame) -> None:
        """Queue ``frame`` (its arrays are the caller's no longer: they are encoded later)."""
        assert self._pool is not None, "use Recorder as a context manager"
        if self.count == 0:
            meta = {
                "intrinsics": frame.intrinsics.to_dict(),
                "depth_unit_mm": frame.depth_unit_mm,
                "source": self.source_type,
                "format": 1,
            }
            (self.folder / "meta.json").write_text(json.dumps(meta, indent=1))
        self._slots.acquire()
        self._pending.append(self._pool.submit(self._encode, frame))
        self.count += 1
        self._flush_done()

    def _encode(self, frame: Frame) -> dict[str, object]:
        try:
            colour = f"{frame.seq:07d}.png"
            written = self._png(colour, frame.colour_bgr)
            rec: dict[str, object] = {
                "seq": frame.seq,
                "capture_s": frame.capture_s,
                "colour": colour,
                "depth": None,
            }
            if frame.depth is not None:
                depth = f"{frame.seq:07d}_depth.png"
                written += self._png(depth, frame.depth)
                rec["depth"] = depth
            with self._lock:
                self.bytes_written += written
            return rec
        finally:
            self._slots.release()

    def _png(self, name: str, image: Any) -> int:
        ok, buf = cv2.imencode(".png", image, self._params)
        if not ok:
            raise OSError(f"PNG encoding of {name} failed")
        (self.folder / name).write_bytes(buf.tobytes())
        return int(buf.size)

    def _flush_done(self, wait: bool = False) -> None:
        """Index lines in frame order for every frame encoded so far (all, with ``wait``)."""
        while self._pending and (wait or self._pending[0].done()):
            rec = self._pending.pop(0).result()  # an encoding error surfaces here
            self._index.write(json.dumps(rec) + "\n")
            self._index.flush()

    def __exit__(self, *exc: object) -> None:
        try:
            if self._pool is not None:
                self._flush_done(wait=True)
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
                self._pool = None
            if self._index is not None:
                self._index.close()
