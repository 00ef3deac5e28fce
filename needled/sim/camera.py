"""The simulated D435i as a device: renders the robot at its TRUE joints at the frame rate
and publishes each frame into a shared-memory frame ring (needled/vision/shm.py), which the
daemon reads as it would read a camera.

Exposure ends at each frame tick; the joints are interpolated between the two latest truth
snapshots for motion blur. A dropped frame still uses its sequence number (so the gap
shows); a frame is published ``latency_ms`` after its exposure, as a USB camera delivers it.
The renderer runs in this thread only (it is not thread-safe).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from needled.sim.render import SimRenderer
from needled.sim.settings import SimCameraConfig
from needled.vision.shm import FrameRingWriter

log = logging.getLogger("needled.sim")

#: Thread-safe snapshot of the simulator's TRUE joint values (m, rad).
TruthFn = Callable[[], Mapping[str, float]]


def _interp(
    a: tuple[float, dict[str, float]], b: tuple[float, dict[str, float]]
) -> Callable[[float], dict[str, float]]:
    (ta, ja), (tb, jb) = a, b

    def at(t: float) -> dict[str, float]:
        f = 1.0 if tb <= ta else min(max((t - ta) / (tb - ta), 0.0), 1.0)
        return {k: ja.get(k, v) + f * (v - ja.get(k, v)) for k, v in jb.items()}

    return at


class SimCamera:
    """The camera thread: ``start`` builds the renderer (its noise banks take a second) and
    the frame ring, then renders until ``stop``. ``error`` holds why it died, if it did."""

    def __init__(
        self,
        cfg: SimCameraConfig,
        renderer_factory: Callable[[], SimRenderer],
        truth: TruthFn,
        ring_path: Path,
        seed: int,
        active: Callable[[], bool] = lambda: True,
    ) -> None:
        """``active``: whether anyone is there to look; while not, no frame is rendered
        (an orphaned simulator would otherwise burn a core on frames nobody reads)."""
        self.cfg = cfg
        self._factory = renderer_factory
        self._truth = truth
        self.ring_path = ring_path
        self._rng = np.random.default_rng(seed)
        self._active = active
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self.renderer: SimRenderer | None = None
        self.frames = 0
        self.error: str | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="sim.camera", daemon=True)
        self._thread.start()

    def wait_ready(self, timeout_s: float) -> bool:
        return self._ready.wait(timeout_s)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        try:
            renderer = self.renderer = self._factory()
            ring = FrameRingWriter(self.ring_path, renderer.intrinsics, self.cfg.depth_unit_mm)
        except Exception as exc:  # the world reports it; the daemon sees no camera
            self.error = f"camera failed to start: {exc!r}"
            log.error("sim camera failed", extra={"reason": self.error})
            self._ready.set()
            return
        self._ready.set()
        try:
            self._loop(renderer, ring)
        except Exception as exc:
            self.error = f"camera died: {exc!r}"
            log.error("sim camera died", extra={"reason": self.error})
        finally:
            ring.close()

    def _loop(self, renderer: SimRenderer, ring: FrameRingWriter) -> None:
        cfg = self.cfg
        period = 1.0 / cfg.fps_hz
        next_s = time.monotonic()
        prev: tuple[float, dict[str, float]] | None = None
        seq = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if next_s > now:
                time.sleep(next_s - now)
            t_end = next_s
            next_s += period
            if not self._active():
                prev = None
                continue
            if next_s < time.monotonic() - period:  # fell behind: skip, don't burst
                next_s = time.monotonic() + period
            joints = dict(self._truth())
            before = prev if prev is not None else (t_end - period, joints)
            prev = (t_end, joints)
            this_seq, seq = seq, seq + 1
            if self._rng.random() < cfg.drop_probability:
                continue
            frame = renderer.render(
                t_end - cfg.exposure_ms / 2000.0, _interp(before, (t_end, joints)), this_seq
            )
            wait = t_end + cfg.latency_ms / 1000.0 - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            ring.publish(frame.seq, frame.capture_s, frame.colour_bgr, frame.depth)
            self.frames += 1
