"""The simulated D435i as a device of its own: a process that renders the robot at its TRUE
joints at the frame rate and publishes each frame into a shared-memory frame ring
(needled/vision/shm.py), which the daemon reads as it would read a camera.

A process, not a thread of the simulator: the renderer holds the GIL for a few ms at a time,
and a thread holding it when a busy PC preempted it kept the simulated MCU's clock (the
simulator's event loop) waiting 60-240 ms with two busy processes beside; the daemon then
faulted on STATE reports that a real MCU, a chip of its own, would have sent on time. Apart,
the clock's longest gap under the same load was 3 ms.

The simulator hands the process the true joints through shared memory (:class:`TruthShare`,
a sequence lock: never half old, half new), and a calibration board to hold through a pipe.
Exposure ends at each frame tick; the joints are interpolated between the two latest truth
snapshots for motion blur. A dropped frame still uses its sequence number (so the gap
shows); a frame is published ``latency_ms`` after its exposure, as a USB camera delivers it.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.sharedctypes import Synchronized
from pathlib import Path
from typing import Any

import numpy as np

from needled import realtime
from needled.sim.board import BoardPlacement, HeldBoard
from needled.sim.lens import Lens
from needled.sim.render import SimRenderer
from needled.sim.settings import SimCameraConfig
from needled.vision.frame import Frame
from needled.vision.shm import FrameRingWriter

log = logging.getLogger("needled.sim")

_ERROR_BYTES = 1024
_BOARD_TIMEOUT_S = 30.0  # preparing a board (its patch through the lens) takes ~1 s


@dataclass(frozen=True)
class CameraSpec:
    """Everything the camera process builds its renderer from (pickled to it)."""

    cfg: SimCameraConfig
    urdf_text: str  # the robot AS BUILT: where its markers truly are
    seed: int
    lens: Lens | None = None  # the TRUE optics (None: exactly what the camera reports)
    aruco_ids: Mapping[str, int] | None = None
    aruco_dictionary: str = "DICT_4X4_50"
    depth_bias: tuple[float, float] | None = None


def make_renderer(spec: CameraSpec) -> SimRenderer:
    """The camera's renderer (seeded: the same spec always builds the same scene, noise
    banks and depth bias, which is what the simulator's truth queries rely on)."""
    import pinocchio as pin

    from needled.vision.markers import MarkerModel

    markers = MarkerModel(pin.buildModelFromXML(spec.urdf_text), spec.urdf_text)
    return SimRenderer(
        spec.cfg,
        markers,
        spec.seed,
        aruco_ids=spec.aruco_ids,
        aruco_dictionary=spec.aruco_dictionary,
        lens=spec.lens,
        depth_bias=spec.depth_bias,
    )


class TruthShare:
    """The true joints (m, rad) in shared memory under a sequence lock: the writer bumps the
    counter to odd, writes, bumps it to even; a reader keeps only a copy taken between two
    equal even counts. No lock the camera could hold while preempted, so the simulator's
    clock never waits on it."""

    def __init__(self, names: Sequence[str]) -> None:
        self.names = tuple(names)
        self._a = multiprocessing.RawArray(ctypes.c_double, 1 + len(self.names))

    def write(self, joints: Mapping[str, float]) -> None:
        a = self._a
        a[0] += 1.0
        for i, n in enumerate(self.names, start=1):
            a[i] = float(joints[n])
        a[0] += 1.0

    def read(self) -> dict[str, float]:
        a = self._a
        while True:
            before = a[0]
            values = a[1:]
            if before % 2.0 == 0.0 and a[0] == before:
                return dict(zip(self.names, values, strict=True))


def _interp(
    a: tuple[float, dict[str, float]], b: tuple[float, dict[str, float]]
) -> Callable[[float], dict[str, float]]:
    (ta, ja), (tb, jb) = a, b

    def at(t: float) -> dict[str, float]:
        f = 1.0 if tb <= ta else min(max((t - ta) / (tb - ta), 0.0), 1.0)
        return {k: ja.get(k, v) + f * (v - ja.get(k, v)) for k, v in jb.items()}

    return at


class SimCamera:
    """The camera process, as the simulator holds it: ``start`` forks it (it builds its
    renderer, ~1-2 s with its noise banks), ``wait_ready`` waits for its first ring, ``stop``
    ends it. ``frames`` counts published frames; ``error`` says why it died, if it did."""

    def __init__(
        self,
        spec: CameraSpec,
        truth: TruthShare,
        ring_path: Path,
        active: Callable[[], bool] = lambda: True,
    ) -> None:
        """``active``: whether anyone is there to look; while not, no frame is rendered
        (an orphaned simulator would otherwise burn a core on frames nobody reads)."""
        self.spec = spec  # also what the simulator's truth queries build their scene from
        self._active_fn = active
        # Forked, not spawned: the child starts with this process's imports (numpy, OpenCV,
        # Pinocchio), 0.6 s sooner, before any thread of the simulator exists but BLAS's.
        ctx = multiprocessing.get_context("fork")
        self._active: Synchronized[int] = ctx.Value(ctypes.c_int, 1, lock=False)  # type: ignore[assignment]
        self._frames: Synchronized[int] = ctx.Value(ctypes.c_longlong, 0, lock=False)  # type: ignore[assignment]
        # The longest wall time between two frames published while someone looked (ms): what
        # tells a renderer this PC held back from a daemon that fell behind, when the
        # daemon's camera-freshness check trips (the MCU clock's gap is the link's twin).
        self._gap_max_ms: Synchronized[float] = ctx.Value(ctypes.c_double, 0.0, lock=False)  # type: ignore[assignment]
        self._error = ctx.RawArray(ctypes.c_char, _ERROR_BYTES)
        self._ready = ctx.Event()
        self._stop = ctx.Event()
        self._conn, child_conn = ctx.Pipe()
        self._proc = ctx.Process(
            target=_camera_main,
            args=(spec, truth, ring_path, self._active, self._frames, self._error),
            kwargs={
                "ready": self._ready,
                "stop": self._stop,
                "conn": child_conn,
                "gap_max_ms": self._gap_max_ms,
            },
            name="needled-sim-camera",
            daemon=True,
        )
        self._board_lock = threading.Lock()

    def start(self) -> None:
        self._proc.start()

    def wait_ready(self, timeout_s: float) -> bool:
        return self._ready.wait(timeout_s)

    def stop(self) -> None:
        self._stop.set()
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=5.0)

    @property
    def pid(self) -> int | None:
        """The camera process's id once started (what a test stalls, as a starved PC would)."""
        return self._proc.pid

    def follow_active(self) -> None:
        """Copy whether anyone looks into the process (the simulator calls it periodically)."""
        self._active.value = 1 if self._active_fn() else 0

    @property
    def frames(self) -> int:
        return int(self._frames.value)

    @property
    def frame_gap_max_ms(self) -> float:
        return float(self._gap_max_ms.value)

    @property
    def error(self) -> str | None:
        said = bytes(self._error).rstrip(b"\0").decode(errors="replace")
        if said:
            return said
        if self._proc.exitcode is not None and not self._stop.is_set():
            return f"camera process exited (code {self._proc.exitcode})"
        return None

    def hold_board(self, placement: BoardPlacement | None) -> None:
        """A board held where ``placement`` says (None: taken away), once the camera has it
        in its next frames (blocking: call it from an executor). RuntimeError if the camera
        could not take it."""
        with self._board_lock:
            self._conn.send(placement)
            if not self._conn.poll(_BOARD_TIMEOUT_S):
                raise RuntimeError("the camera did not take the board")
            reply = self._conn.recv()
        if reply is not None:
            raise RuntimeError(str(reply))


def _camera_main(
    spec: CameraSpec,
    truth: TruthShare,
    ring_path: Path,
    active: Any,
    frames: Any,
    error: Any,
    *,
    ready: Any,
    stop: Any,
    conn: Connection,
    gap_max_ms: Any,
) -> None:
    # A device apart: at normal priority whatever the simulator's clock runs at, and Ctrl-C
    # reaches the simulator, which stops this process in order.
    realtime.reset_to_normal()
    # The simulator's signal handlers are its event loop's: a signal here must neither stop
    # this process out of order nor be written to the loop's wakeup fd, which the fork
    # shares (the simulator would take it as its own).
    signal.set_wakeup_fd(-1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)

    def say(text: str) -> None:
        error.value = text.encode()[: _ERROR_BYTES - 1]

    try:
        renderer = make_renderer(spec)
        ring = FrameRingWriter(ring_path, renderer.intrinsics, spec.cfg.depth_unit_mm)
    except Exception as exc:  # the world reports it; the daemon sees no camera
        say(f"camera failed to start: {exc!r}")
        ready.set()
        return
    ready.set()
    try:
        _render_loop(spec, renderer, ring, truth, active, frames, stop, conn, gap_max_ms)
    except Exception as exc:
        say(f"camera died: {exc!r}")
    finally:
        ring.close()


def _take_board(renderer: SimRenderer, conn: Connection) -> None:
    """A board the simulator handed over (or took away), prepared before it is shown."""
    while conn.poll():
        placement: BoardPlacement | None = conn.recv()
        reply: str | None = None
        if placement is None:
            renderer.board = None
        else:
            try:
                board = HeldBoard(placement.spec, placement.pose, placement.print_scale)
                board.prepare(renderer.lens, renderer.rays, renderer.shape)
                renderer.board = board
            except Exception as exc:
                reply = f"board: {exc!r}"
        conn.send(reply)


def _render_loop(
    spec: CameraSpec,
    renderer: SimRenderer,
    ring: FrameRingWriter,
    truth: TruthShare,
    active: Any,
    frames: Any,
    stop: Any,
    conn: Connection,
    gap_max_ms: Any,
) -> None:
    cfg = spec.cfg
    rng = np.random.default_rng(spec.seed)  # which frames drop
    period = 1.0 / cfg.fps_hz
    latency_s = cfg.latency_ms / 1000.0
    next_s = time.monotonic()
    prev: tuple[float, dict[str, float]] | None = None
    seq = 0
    # Rendered frames waiting out the transport's latency (publish time, frame): the next
    # exposure does not wait for them. Waited for in line, a latency longer than the period
    # (45 ms against 33) held every exposure back behind the last frame's delivery.
    in_transit: deque[tuple[float, Frame]] = deque()
    published_s: float | None = None  # the last frame's publication while looked at
    parent = os.getppid()
    # Ends with the simulator, even one killed (-9) that could not stop it.
    while not stop.is_set() and os.getppid() == parent:
        _take_board(renderer, conn)
        now = time.monotonic()
        if in_transit and in_transit[0][0] <= now:
            frame = in_transit.popleft()[1]
            ring.publish(frame.seq, frame.capture_s, frame.colour_bgr, frame.depth)
            frames.value += 1
            if published_s is not None:
                gap_max_ms.value = max(gap_max_ms.value, (now - published_s) * 1000.0)
            published_s = now
            continue
        wake_s = min(next_s, in_transit[0][0]) if in_transit else next_s
        if wake_s > now:
            time.sleep(wake_s - now)
            continue  # a delivery or an exposure is due: which one, the top decides
        t_end = next_s
        next_s += period
        if not active.value:
            prev = published_s = None
            in_transit.clear()
            continue
        if next_s < time.monotonic() - period:  # fell behind: skip, don't burst
            next_s = time.monotonic() + period
        joints = truth.read()
        # The exposure ends when the truth is read: a renderer woken late (a starved process)
        # shows the joints of now, and stamped with the slot it missed it said they were
        # older than they were (a wake 378 ms late: a frame that looked 378 ms stale, joints
        # off their stamp by the motion meanwhile). The next slot stays on the schedule.
        t_end = max(t_end, time.monotonic())
        before = prev if prev is not None else (t_end - period, joints)
        prev = (t_end, joints)
        this_seq, seq = seq, seq + 1
        if rng.random() < cfg.drop_probability:
            continue
        frame = renderer.render(
            t_end - cfg.exposure_ms / 2000.0, _interp(before, (t_end, joints)), this_seq
        )
        in_transit.append((t_end + latency_s, frame))
