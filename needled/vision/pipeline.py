"""Capture + tracking + measurement in one thread; results handed to the event loop.

The vision thread owns the camera, the tracker and its own copy of the marker model; it
never touches shared state. Each processed frame becomes an immutable
``JointMeasurement`` that the loop publishes on ``vision.joints`` (via
``loop.call_soon_threadsafe``); a ``VisionStatus`` (fps, latency, drops, camera status)
is published about once a second on ``vision.status``, and an annotated JPEG is kept for
the UI (at most ``jpeg_max_hz``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import queue
import statistics
import threading
import time
from collections import deque
from dataclasses import dataclass

import cv2

from needled import realtime
from needled.events import EventBus, Subscription, Topic
from needled.vision.baseplane import DepthView
from needled.vision.camera import Camera
from needled.vision.detect import ArucoDetector, ColourBands, MarkerClass
from needled.vision.frame import Frame, Intrinsics
from needled.vision.markers import MarkerModel
from needled.vision.measure import JointReading, JointSolver, points_from_observations
from needled.vision.settings import VisionConfig
from needled.vision.track import Observation
from needled.vision.trackers import make_tracker
from needled.vision.wrongblob import WrongBlobWatch

log = logging.getLogger("needled.vision")


@dataclass(frozen=True)
class JointMeasurement:
    """Joint values measured from one frame. Times on the monotonic clock (s)."""

    seq: int
    capture_s: float
    latency_ms: float  # capture -> measurement ready
    processing_ms: float  # tracking + measurement of this frame
    joints: tuple[JointReading, ...]
    markers_seen: tuple[str, ...]
    # (name, x, y, z) of each marker centre in the CAMERA frame (mm), for the 3D view.
    marker_points_mm: tuple[tuple[str, float, float, float], ...] = ()
    # Markers not seen in this frame (out of view, hidden, or only predicted).
    markers_hidden: tuple[str, ...] = ()
    # What the camera reports of itself for this frame (the view draws its frustum).
    intrinsics: Intrinsics | None = None

    def reading(self, joint: str) -> JointReading | None:
        return next((j for j in self.joints if j.joint == joint), None)


@dataclass(frozen=True)
class VisionStatus:
    camera: str
    detail: str
    tracker: str
    fps_hz: float
    latency_ms: float  # median over the last second
    processing_ms: float  # median over the last second
    frames: int
    dropped_frames: int  # sequence gaps: lost in the camera or its transport
    reconnects: int
    tracker_failures: int
    errors: int


VISION_JOINTS: Topic[JointMeasurement] = Topic("vision.joints", JointMeasurement)
VISION_STATUS: Topic[VisionStatus] = Topic("vision.status", VisionStatus)
#: A marker's name: what its track holds is not that marker (the procedure's judgement,
#: needled/procedure/hubcheck.py); the tracker lets it go as vision/wrongblob.py's would.
VISION_REJECT: Topic[str] = Topic("vision.reject", str)


class VisionPipeline:
    """Owns the vision thread. ``start``/``stop`` from the event loop."""

    def __init__(
        self, cfg: VisionConfig, camera: Camera, markers: MarkerModel, bus: EventBus
    ) -> None:
        self.cfg = cfg
        self.camera = camera
        self.markers = markers
        self.bus = bus
        self.latest: JointMeasurement | None = None
        self.latest_jpeg: bytes | None = None
        self.status: VisionStatus | None = None
        # Since start, written by the vision thread: the longest wall time between two
        # measurements handed to the loop, the slowest frame's processing and the oldest
        # frame at its hand-over (ms). What a stale-camera fault is told apart by: frames
        # that came late, or frames this thread was slow with (bench.simrun.lateness).
        self.delivery_gap_max_ms = 0.0
        self.processing_max_ms = 0.0
        self.latency_max_ms = 0.0
        self.error: str | None = None  # set if the thread died; the daemon should FAULT
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        # Markers the procedure says are held on the wrong disc (VISION_REJECT), for the
        # vision thread's tracker.
        self._rejects: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._follow: asyncio.Task[None] | None = None
        # Depth images the loop asked for (depth_views): how many, and the future to fill.
        self._depth_asks: queue.SimpleQueue[tuple[int, asyncio.Future[list[DepthView]]]] = (
            queue.SimpleQueue()
        )

    async def start(self) -> None:
        if self._thread is not None:
            return
        self._loop = asyncio.get_running_loop()
        self._stop.clear()
        sub = self.bus.subscribe(VISION_REJECT.name, maxsize=16)
        self._follow = asyncio.create_task(self._follow_rejects(sub), name="vision.rejects")
        self._thread = threading.Thread(target=self._run, name="needled-vision", daemon=True)
        self._thread.start()

    async def _follow_rejects(self, sub: Subscription) -> None:
        try:
            async for event in sub:
                self._rejects.put(event.payload)
        finally:
            sub.close()

    async def stop(self) -> None:
        follow, self._follow = self._follow, None
        if follow is not None:
            follow.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await follow
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop.set()
        await asyncio.to_thread(thread.join, 5.0)

    async def depth_views(self, n: int, timeout_s: float) -> list[DepthView]:
        """The depth images of the next ``n`` frames (copies, with what reads them); fewer
        (none) where a frame comes without depth. TimeoutError where the frames do not come
        in ``timeout_s``."""
        fut: asyncio.Future[list[DepthView]] = asyncio.get_running_loop().create_future()
        self._depth_asks.put((n, fut))
        return await asyncio.wait_for(fut, timeout_s)

    # ----- loop side -----------------------------------------------------------------
    def _deliver(self, m: JointMeasurement) -> None:
        self.latest = m
        self.bus.publish(VISION_JOINTS, m)

    def _deliver_status(self, s: VisionStatus) -> None:
        self.status = s
        self.bus.publish(VISION_STATUS, s)

    def _deliver_jpeg(self, jpeg: bytes) -> None:
        self.latest_jpeg = jpeg

    def _hand(self, fn: object, arg: object) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            # The loop may close between the check and the call.
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(fn, arg)  # type: ignore[arg-type]

    # ----- vision thread ---------------------------------------------------------------
    def _run(self) -> None:
        # A control thread: a starved vision thread is a stale frame, which faults a move.
        realtime.control_thread()
        try:
            self._loop_body()
        except Exception as exc:  # never die silently: tell the loop
            log.exception("vision thread failed")
            self.error = repr(exc)
            self._hand(self._deliver_status, self._status_now(0, 0, 0, 0, [], []))
        finally:
            self.camera.close()

    def _loop_body(self) -> None:
        cfg = self.cfg
        cv2.setNumThreads(1)  # one core for vision: the rest of the daemon keeps the others
        markers = self.markers.copy()
        bands = ColourBands(cfg.colours)
        classes = [
            MarkerClass(s.name, bands.classify_rgba(s.rgba), s.radius_m) for s in markers.specs
        ]
        radius = {s.name: s.radius_m for s in markers.specs}
        tracker = make_tracker(
            cfg.track.tracker, classes, bands, cfg.detect, cfg.measure, cfg.track
        )
        aruco = ArucoDetector(cfg.aruco) if cfg.marker_type == "aruco" else None
        solver = JointSolver(markers, cfg.pairs, cfg.measure)
        wrong = WrongBlobWatch(
            {j: solver.pairs_for(j) for j in solver.pairs},
            cfg.track.wrong_blob_frames,
            cfg.track.wrong_blob_residual_mm,
        )
        last_seq: int | None = None
        dropped = errors = frames = 0
        lat: deque[float] = deque(maxlen=64)
        proc: deque[float] = deque(maxlen=64)
        stamps: deque[float] = deque(maxlen=64)
        next_status = next_jpeg = time.monotonic()
        asked: tuple[int, asyncio.Future[list[DepthView]]] | None = None
        kept: list[DepthView] = []
        while not self._stop.is_set():
            frame = self.camera.read_fresh(0.2)
            if asked is None and not self._depth_asks.empty():
                asked, kept = self._depth_asks.get(), []
            if asked is not None and frame is not None:
                if frame.depth is not None:
                    # A copy: a camera may hand the next frame in the same buffer.
                    kept.append(
                        DepthView(
                            frame.depth.copy(),
                            frame.intrinsics,
                            frame.depth_unit_mm,
                            frame.depth_bias,
                            frame.colour_bgr.copy(),
                        )
                    )
                if frame.depth is None or len(kept) >= asked[0]:  # none: a colour-only camera
                    self._hand(_fulfil, (asked[1], kept))
                    asked = None
            now = time.monotonic()
            if now >= next_status:
                next_status = now + 1.0
                self._hand(
                    self._deliver_status,
                    self._status_now(
                        frames,
                        dropped,
                        errors,
                        tracker.failures,
                        list(lat),
                        list(proc),
                        list(stamps),
                    ),
                )
            if frame is None:
                continue
            if last_seq is not None and frame.seq > last_seq + 1:
                dropped += frame.seq - last_seq - 1
            last_seq = frame.seq
            t0 = time.perf_counter()
            try:
                if aruco is not None:
                    obs = {
                        n: Observation(
                            n,
                            d.u_px,
                            d.v_px,
                            cfg.track.kalman_measurement_px,
                            d.major_px,
                            d.depth_mm,
                            d.depth_sigma_mm,
                            "ok",
                        )
                        for n, d in aruco.detect(frame, cfg.measure).items()
                    }
                else:
                    obs = tracker.update(frame)
                points = points_from_observations(obs, frame.intrinsics, radius)
                coasting = frozenset(n for n, o in obs.items() if o.status != "ok")
                readings = solver.solve(points, coasting)
                # Drained every frame, ArUco or not: nothing else empties the queue.
                told = []
                while not self._rejects.empty():
                    told.append(self._rejects.get())
                if aruco is None:  # an ArUco marker carries its id: it cannot be misnamed
                    for name in [*wrong.update(readings.values(), obs), *told]:
                        o = obs.get(name)
                        if o is None:
                            continue
                        # Once per wrong_blob_frames at most: a disc there worth a look.
                        log.warning(
                            "marker track dropped: the geometry refuses what it holds",
                            extra={"marker": name, "u_px": round(o.u_px), "v_px": round(o.v_px)},
                        )
                        tracker.reject(name, frame.capture_s)
            except Exception:  # one bad frame must not stop the camera: count it
                errors += 1
                log.exception("vision frame failed", extra={"seq": frame.seq})
                continue
            done = time.monotonic()
            frames += 1
            proc.append((time.perf_counter() - t0) * 1000.0)
            lat.append((done - frame.capture_s) * 1000.0)
            if stamps:
                self.delivery_gap_max_ms = max(
                    self.delivery_gap_max_ms, (done - stamps[-1]) * 1000.0
                )
            self.processing_max_ms = max(self.processing_max_ms, proc[-1])
            self.latency_max_ms = max(self.latency_max_ms, lat[-1])
            stamps.append(done)
            m = JointMeasurement(
                frame.seq,
                frame.capture_s,
                lat[-1],
                proc[-1],
                tuple(readings.values()),
                tuple(sorted(obs)),
                tuple(
                    (n, float(p.p_mm[0]), float(p.p_mm[1]), float(p.p_mm[2]))
                    for n, p in sorted(points.items())
                ),
                tuple(sorted(n for n in markers.names if n not in obs or n in coasting)),
                frame.intrinsics,
            )
            self._hand(self._deliver, m)
            if cfg.jpeg_max_hz > 0 and done >= next_jpeg:
                next_jpeg = done + 1.0 / cfg.jpeg_max_hz
                self._hand(
                    self._deliver_jpeg,
                    annotate_jpeg(frame, obs, readings, solver, cfg.jpeg_quality),
                )

    def _status_now(
        self,
        frames: int,
        dropped: int,
        errors: int,
        failures: int,
        lat: list[float],
        proc: list[float],
        stamps: list[float] | None = None,
    ) -> VisionStatus:
        fps = 0.0
        if stamps and len(stamps) > 1 and stamps[-1] > stamps[0]:
            fps = (len(stamps) - 1) / (stamps[-1] - stamps[0])
        return VisionStatus(
            camera=self.camera.status.value if self.error is None else "error",
            detail=self.camera.detail if self.error is None else self.error,
            tracker=self.cfg.track.tracker if self.cfg.marker_type == "colour" else "aruco",
            fps_hz=fps,
            latency_ms=statistics.median(lat) if lat else 0.0,
            processing_ms=statistics.median(proc) if proc else 0.0,
            frames=frames,
            dropped_frames=dropped,
            reconnects=self.camera.reconnects,
            tracker_failures=failures,
            errors=errors,
        )


def _fulfil(item: tuple[asyncio.Future[list[DepthView]], list[DepthView]]) -> None:
    fut, views = item
    if not fut.done():  # its asker may have timed out
        fut.set_result(views)


def annotate_jpeg(
    frame: Frame,
    obs: dict[str, Observation],
    readings: dict[str, JointReading],
    solver: JointSolver,
    quality: int,
) -> bytes:
    """Half-size JPEG: marker circles and names, each configured pair's line and distance."""
    img = cv2.resize(frame.colour_bgr, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)

    def pt(o: Observation) -> tuple[int, int]:
        return round(o.u_px * 0.5), round(o.v_px * 0.5)

    for joint, ref in solver.pairs.items():
        a, b = obs.get(joint), obs.get(ref)
        if a is None or b is None:
            continue
        cv2.line(img, pt(a), pt(b), (255, 255, 255), 1, cv2.LINE_AA)
        r = readings.get(joint)
        if r is not None and r.distance_mm is not None:
            mid = ((pt(a)[0] + pt(b)[0]) // 2, (pt(a)[1] + pt(b)[1]) // 2)
            cv2.putText(
                img,
                f"{r.distance_mm:.1f} mm",
                mid,
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                (255, 255, 255),
                1,
                cv2.LINE_AA,
            )
    for name, o in obs.items():
        colour = (0, 255, 0) if o.status == "ok" else (0, 165, 255)
        cv2.circle(img, pt(o), max(int(o.radius_px * 0.5) + 3, 3), colour, 1, cv2.LINE_AA)
        cv2.putText(
            img,
            name,
            (pt(o)[0] + 8, pt(o)[1] - 8),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            colour,
            1,
            cv2.LINE_AA,
        )
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return bytes(buf.tobytes()) if ok else b""
