"""Robot identification (service role, once per assembled robot and after any repair):
sweep each channel over its travel under the camera, take the median of every marker at
each stop, and fit what the data identify (needled/kinematics/identify_fit.py); then, where
a hand can hold a needle in the guides, hold one at a few poses, pushed to two depths or
more, and fit where the needle really lies from the needle-hub marker
(needled/kinematics/needle_line_fit.py). The robot moves only with no needle in the guides.

Runs from READY (calibrated: the sweep's stops are placed in the joint's travel) as the
IDENTIFYING state, a moving state like calibration: STOP and every safety monitor end it.
The result is a versioned file tied to the URDF; the next start loads it. It is refused
with the reason when the fit does not fit.
"""

from __future__ import annotations

import asyncio
import logging
import math
import multiprocessing
from collections.abc import Awaitable, Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from needled import realtime
from needled.kinematics.identified import (
    Identification,
    MarkerFix,
    NeedleLineFix,
    OriginFix,
    PitchFix,
    next_version,
    urdf_sha256,
)
from needled.kinematics.identify_fit import IdentificationRefused, Stop, find_lost_steps
from needled.kinematics.identify_worker import IdentifyOutcome, NeedleRequest, SweepRequest
from needled.kinematics.needle_line_fit import HUB
from needled.motion.controller import MotionError, MoveStopped
from needled.procedure.errors import RequestError
from needled.procedure.identify_plate import PlateRequest, identify_with_plate
from needled.procedure.observe import MeasurementError
from needled.procedure.tasks import Ticket
from needled.vision.baseplane import DepthView

if TYPE_CHECKING:
    from needled.procedure.service import ProcedureService

log = logging.getLogger(__name__)
TASK = "procedure.identification"


@dataclass(frozen=True)
class IdentifySetup:
    """What the daemon tells identification: where to write, and the camera's calibration
    (the length reference; "" = none, the configured pitch is the reference then)."""

    output_path: Path
    camera_calibration: str
    placement_sigma_mm: float


# The needle line's poses: every channel within this fraction of its half travel about its
# middle (the needle then points well into the workspace the targets use).
NEEDLE_TRAVEL_FRAC = 0.45


@dataclass(frozen=True)
class HeldNeedle:
    """A needle held at a stop: its roll about its axis (rad) and the hub seen at each push
    (camera frame, mm)."""

    roll_rad: float
    hub_mm: list[np.ndarray]


def needle_plan(svc: ProcedureService) -> list[dict[int, int]]:
    """Stop counts of the needle line's poses (a fixed pattern: reruns are comparable), in
    the order that visits each next the nearest (a move lasts as long as its longest
    channel's travel), from zero."""
    steps = svc.controller.steps
    rng = np.random.default_rng(1000 + svc.cfg.identify.needle_poses)
    left = []
    for _ in range(svc.cfg.identify.needle_poses):
        stop = {}
        for c in steps.channels:
            lo, hi = steps.channel_limits_steps[c]
            mid, half = (lo + hi) / 2.0, (hi - lo) / 2.0
            stop[c] = round(mid + rng.uniform(-1.0, 1.0) * NEEDLE_TRAVEL_FRAC * half)
        left.append(stop)
    plan: list[dict[int, int]] = []
    at = dict.fromkeys(steps.channels, 0)
    while left:
        nearest = min(left, key=lambda s: max(abs(s[c] - at[c]) for c in at))
        left.remove(nearest)
        plan.append(nearest)
        at = nearest
    return plan


def sweep_plan(svc: ProcedureService) -> list[dict[int, int]]:
    """Stop counts: all at zero, then each channel alone over its travel, then mixed."""
    cfg = svc.cfg.identify
    steps = svc.controller.steps
    model = svc._kin.model
    assert model is not None
    zero = {c: 0 for c in steps.channels}
    plan = [dict(zero)]
    halves = {}
    for c, spec in steps.channels.items():
        lo, hi = steps.channel_limits_steps[c]
        revolute = model.joints[spec.joint].kind == "revolute"
        frac = cfg.rotation_travel_frac if revolute else cfg.travel_frac
        halves[c] = (lo, hi, frac)
        for f in (-1.0, -0.6, -0.2, 0.25, 0.65, 1.0):
            mid, half = (lo + hi) / 2.0, (hi - lo) / 2.0
            plan.append({**zero, c: round(mid + f * frac * half)})
    rng = np.random.default_rng(len(plan))  # a fixed pattern: reruns are comparable
    for _ in range(cfg.mixed_stops):
        stop = {}
        for c, (lo, hi, frac) in halves.items():
            mid, half = (lo + hi) / 2.0, (hi - lo) / 2.0
            stop[c] = round(mid + rng.uniform(-0.6, 0.6) * frac * half)
        plan.append(stop)
    return plan


DepthSource = Callable[[int, float], Awaitable[list[DepthView]]]


class IdentificationRunner:
    def __init__(
        self, svc: ProcedureService, setup: IdentifySetup, depth: DepthSource | None = None
    ) -> None:
        """``depth``: the camera's next depth images (n, timeout s), for the base's tilt."""
        self._svc = svc
        self.setup = setup
        self._depth = depth
        self.last: dict[str, Any] | None = None
        self.error: str | None = None
        self.progress: tuple[int, int] | None = None

    async def start(self, actor: str) -> None:
        svc = self._svc
        if not svc.machine.can("identify"):
            raise svc.machine.refuse("identify")
        svc.require_no_electrodes("identification")
        svc._require_motion_ready()
        if not svc.controller.calibrated:
            raise RequestError("the robot is not calibrated: calibrate before identifying")
        await svc.machine.fire("identify", f"requested by {actor}", actor)
        svc.stands_at(None)  # the sweep moves every joint
        self.error = None
        await svc.tasks.spawn(TASK, self._run(svc.tasks.ticket()))

    async def _run(self, ticket: Ticket) -> None:
        svc = self._svc
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        try:
            stops, readings, held, views = await self._sweep()
            stops, losses = find_lost_steps(stops, readings, svc.controller.steps)
            svc.progress.stage(f"fitting the model to {len(stops)} poses (the robot is still)")
            result = await self._fit(stops, losses, held, views)
        except MoveStopped:
            return  # STOP or a fault ended it; that path has set the state
        except (IdentificationRefused, MeasurementError, MotionError) as exc:
            if not svc.tasks.still_current(ticket):
                return
            self.error = str(exc)
            await svc._journal.append("identification.failed", {"reason": str(exc)})
            try:
                await svc._halt(str(exc))
            finally:
                await svc.tasks.fire_if_current(ticket, "identification_failed", str(exc))
            return
        finally:
            self.progress = None
        if not svc.tasks.still_current(ticket):
            return
        result.fit["duration_s"] = round(loop.time() - t0, 1)
        path = self.setup.output_path
        result.save(path)
        self.last = {"file": str(path), **result.to_dict()}
        await svc._journal.append("identification.result", self.last)
        await svc.tasks.fire_if_current(
            ticket, "identification_done", f"version {result.version} saved to {path}"
        )

    def needle_skipped(self) -> str:
        """Why no needle line is measured ("" where one is)."""
        svc = self._svc
        model = svc._kin.model
        if svc.cfg.identify.needle_poses == 0:
            return "[procedure.identify] needle_poses = 0"
        if model is None or HUB not in model.markers:
            return "the URDF has no needle-hub marker"
        if svc.hand is None:
            return "no hand to hold the needle (on hardware the engineer's prompts are not built)"
        return ""

    async def _sweep(
        self,
    ) -> tuple[list[Stop], list[dict[str, float]], dict[int, HeldNeedle], list[DepthView]]:
        """The sweep's first stop (zero), the needle line's (a needle held at each), the
        rest of the sweep, then zero again: the stops, each one's joint readings, the
        needle held, by stop, and the depth images taken at the first stop. The needle
        comes early: an engineer holding it is there at the start, not after minutes of
        sweep."""
        svc = self._svc
        zero = {c: 0 for c in svc.controller.steps.channels}
        needle = needle_plan(svc) if not self.needle_skipped() else []
        sweep = sweep_plan(svc)
        # Every other needle pose holds it the other way round (half a turn about its axis):
        # the hub's offset across the needle then reverses and the holes' does not.
        rolls = [math.pi * (i % 2) for i in range(len(needle))]
        plan: list[tuple[dict[int, int], float | None]] = [(sweep[0], None)]
        plan += [*zip(needle, rolls, strict=True), *((c, None) for c in sweep[1:])]
        plan.append((zero, None))
        stops: list[Stop] = []
        readings: list[dict[str, float]] = []
        held: dict[int, HeldNeedle] = {}
        views: list[DepthView] = []
        for k, (counts, roll) in enumerate(plan):
            self.progress = (k, len(plan))
            svc.progress.stage(
                f"pose {k + 1} of {len(plan)}"
                + (" (back to zero)" if k == len(plan) - 1 else "")
                + (" with a needle held in the guides" if roll is not None else "")
            )
            await svc.controller.move_steps(counts, rate_hz=svc.cfg.move_rate_hz)
            if roll is not None:
                stop, joints, seen = await self._with_needle(roll)
                held[len(stops)] = HeldNeedle(roll, seen)
            else:
                stop, joints = await self._measure()
            if k == 0:
                views = await self._depth_views()
            stops.append(stop)
            readings.append(joints)
        return stops, readings, held, views

    async def _depth_views(self) -> list[DepthView]:
        """The depth images the base's tilt is read from ([] where there are none: a
        colour-only camera, or none asked for; the file then says so)."""
        n = self._svc.cfg.identify.plate_frames
        if self._depth is None or n == 0:
            return []
        try:
            views = await self._depth(n, self._svc.cfg.measurement_timeout_s + n / 10.0)
        except TimeoutError:
            views = []
        if len(views) < n:
            log.warning("no depth images for the base's tilt: identified without it")
            return []
        return views

    async def _measure(self) -> tuple[Stop, dict[str, float]]:
        svc, cfg = self._svc, self._svc.cfg.identify
        points, joints = await svc._observer.measure_points(
            cfg.frames, svc.cfg.measurement_timeout_s + cfg.frames / 10.0
        )
        reported = svc.controller.reported_steps
        if reported is None:
            raise MeasurementError("no state report from the MCU")
        return Stop(dict(reported), {n: np.array(p) for n, p in points.items()}), joints

    async def _with_needle(
        self, roll_rad: float = 0.0
    ) -> tuple[Stop, dict[str, float], list[np.ndarray]]:
        """The robot's markers read where it stands, then a needle held in the guides
        (turned ``roll_rad`` about its axis), moved to each push and the hub read at each it
        was seen, then taken out: the robot never moves with it in, and on STOP too the hand
        lets go of it. The markers are read with no needle in view: held the other way round
        its flag hangs over the top carriage's markers (the sweep's fit of seed 2002 missed
        the camera by 35 mm RMS when they were read with it there)."""
        svc = self._svc
        hand = svc.hand
        assert hand is not None  # needle_skipped says so
        stop, joints = await self._measure()
        pushes_m = [p / 1000.0 for p in svc.cfg.identify.needle_pushes_mm]
        seen: list[np.ndarray] = []
        try:
            await hand.load({}, pushes_m[0], roll_rad)
            for push_m in pushes_m:
                await hand.push(push_m)
                with_needle, _joints = await self._measure()
                if HUB in with_needle.points_mm:
                    seen.append(with_needle.points_mm[HUB])
        finally:
            await asyncio.shield(hand.remove())
        return stop, joints, seen

    async def _fit(
        self,
        stops: list[Stop],
        losses: list[dict[str, object]],
        held: dict[int, HeldNeedle],
        views: list[DepthView],
    ) -> Identification:
        """The fits, in a worker process (their CPU must not starve the camera thread or
        the control loop of the GIL), and the file. ``losses``: the steps lost the readings
        showed; the fit adds those it shows. ``held``: the needle held, by the stop it was
        held at. ``views``: the depth images the base plate's plane is read from."""
        svc, setup = self._svc, self.setup
        model, base = svc._kin.model, svc.controller.steps
        assert model is not None
        calibrated_camera = bool(setup.camera_calibration)
        loop = asyncio.get_running_loop()
        # The worker starts at normal priority whatever this thread runs at (SCHED_RR on the
        # cart): a real-time fit would starve everything else on the PC.
        ctx = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(1, mp_context=ctx, initializer=realtime.reset_to_normal)
        cfg = svc.cfg.identify
        needle = (
            NeedleRequest(
                {k: h.hub_mm for k, h in held.items()},
                {k: h.roll_rad for k, h in held.items()},
                cfg.guide_sigma_mm,
                cfg.needle_max_residual_mm,
            )
            if held
            else None
        )
        plate = (
            PlateRequest(
                views,
                cfg.plate_margin_mm,
                cfg.plate_gate_mm,
                cfg.plate_sigma_mrad / 1000.0,
                cfg.plate_height_sigma_mm,
                cfg.plate_edge_search_px,
                cfg.plate_edge_sigma_mm,
                cfg.plate_turn_sigma_mrad / 1000.0,
            )
            if views
            else None
        )
        try:
            out, plate_seen = await loop.run_in_executor(
                pool,
                identify_with_plate,
                SweepRequest(
                    str(model.urdf_path),
                    base,
                    setup.placement_sigma_mm,
                    not calibrated_camera,
                    stops,
                    cfg.max_residual_mm,
                ),
                needle,
                plate,
            )
        finally:
            # Never join the worker here: waiting for its exit stalled the event loop 280 ms
            # (the loop-lag monitor tripped), and a STOP must not wait for a fit to finish.
            pool.shutdown(wait=False, cancel_futures=True)
        r, names, stops, by_fit = out.result, out.names, out.stops, out.losses_by_fit
        reference = (
            f"the camera's calibration ({setup.camera_calibration}: the ChArUco board's squares)"
            if calibrated_camera
            else "the configured step pitch (the channels' mean pitch held at nominal); "
            "calibrate the camera for a length reference of its own"
        )
        return Identification(
            version=next_version(setup.output_path),
            urdf_sha256=urdf_sha256(Path(model.urdf_path)),
            markers={
                n: MarkerFix(_three(r.offsets_mm[n]), _three(r.offsets_std_mm[n]))
                for n in r.offsets_mm
            },
            pitch={j: PitchFix(r.pitch_scale[j], r.pitch_std[j]) for j in r.pitch_scale},
            # The marker offsets were fitted with these rotations: one without the other
            # misplaces the markers by 0.2-0.3 mm RMS (two robots, seeds 3000-3001).
            origins={
                j: OriginFix(
                    _three(r.origin_rotations_rad[j]),
                    _three(r.origin_std_rad[j]),
                    _three(r.origin_shifts_mm.get(j, np.zeros(3))),
                    _three(r.origin_shift_std_mm.get(j, np.zeros(3))),
                )
                for j in r.origin_rotations_rad
            },
            needle_line=_needle_fix(out),
            length_reference=reference,
            fit={
                "stops": len(stops),
                "points": r.points,
                "residual_rms_mm": round(r.residual_rms_mm, 4),
                "residual_max_mm": round(r.residual_max_mm, 4),
                "per_marker_rms_mm": {n: round(v, 4) for n, v in r.per_marker_rms_mm.items()},
                "camera_scale": r.camera_scale,
                "zero_counts": {str(c): round(z, 4) for c, z in r.zero_counts.items()},
                "unobservable": r.unobservable,
                "unobservable_note": (
                    "each named combination moves the images identically; it is held by the"
                    " markers' placement prior, so its parts stay as uncertain as that prior"
                    " (joint zeros stay calibration's; no marker rides a guide hole: the"
                    " holes are the needle line's, where a needle was held)"
                ),
                "lost_steps_found": [*losses, *by_fit],
                "needle_line": self._needle_summary(out, held),
                "base_plate": plate_seen,
                "stop_counts": [{str(c): n for c, n in s.counts.items()} for s in stops],
                "stop_segments": [{str(c): n for c, n in s.segment.items()} for s in stops],
                "stop_points_mm": [
                    {n: [round(float(v), 4) for v in p] for n, p in s.points_mm.items()}
                    for s in stops
                ],
                # Every fitted parameter (camera pose and origin rotations included), so a
                # bench can predict what the model expects the camera to see.
                "parameters": [float(v) for v in r.x],
                "parameter_names": names,
            },
            created=datetime.now(UTC).isoformat(timespec="seconds"),
        )

    def _needle_summary(self, out: IdentifyOutcome, held: dict[int, HeldNeedle]) -> dict[str, Any]:
        """What the file says of the needle line: measured and how well, or why not, and
        what the fit saw (the hub at each push, camera frame mm, and the needle's roll, by
        the stop held at)."""
        skipped = self.needle_skipped()
        if skipped:
            return {"measured": False, "reason": skipped}
        saw = {
            "hub_mm": {
                str(k): [[round(float(v), 4) for v in p] for p in h.hub_mm] for k, h in held.items()
            },
            "roll_rad": {str(k): h.roll_rad for k, h in held.items()},
        }
        line = out.needle
        if line is None:
            return {"measured": False, "reason": out.needle_refused or "no needle held", **saw}
        return {
            "measured": True,
            "poses": line.poses,
            "readings": line.readings,
            "poses_held": len(held),
            "residual_rms_mm": round(line.residual_rms_mm, 4),
            "residual_max_mm": round(line.residual_max_mm, 4),
            "hub_offset_mm": [round(float(v), 4) for v in line.hub_offset_mm],
            "unobservable": line.unobservable,
            **saw,
        }

    def status(self) -> dict[str, Any]:
        kin = self._svc._kin
        loaded = kin.identification.summary() if kin.identification is not None else None
        running = self._svc.tasks.running == TASK
        return {
            "running": running,
            "progress": list(self.progress) if self.progress else None,
            "loaded": loaded,
            "output_path": str(self.setup.output_path),
            "last": self.last,
            "error": self.error,
        }


def _needle_fix(out: IdentifyOutcome) -> NeedleLineFix | None:
    line = out.needle
    if line is None:
        return None
    return NeedleLineFix(
        _three(line.top_mm),
        _three(line.top_std_mm),
        _three(line.bottom_mm),
        _three(line.bottom_std_mm),
        float(line.turn_rad),
        float(line.turn_std_rad),
    )


def _three(v: Any) -> tuple[float, float, float]:
    a = [float(x) for x in v]
    if not all(math.isfinite(x) for x in a):
        raise IdentificationRefused("the fit gave a non-finite value")
    return (a[0], a[1], a[2])
