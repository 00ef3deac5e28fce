"""Benchmarks on as-built robots: each repetition a fresh simulated robot ([sim.build] drawn
from its seed), learned as a user would learn it (``needled calibrate-camera`` with the
simulator's hand holding the board, then a calibration and ``needled identify`` through the
daemon), so a bench can run the same robot as "ours" (camera calibration +
identification) and as "nominal" (the URDF and the camera's own report)."""

from __future__ import annotations

import asyncio
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from needled import config
from needled.bench import simrun
from needled.daemon import Daemon
from needled.procedure.machine import State
from needled.sim.device import SimDevice
from needled.vision.camcal import SimHand, calibrate
from needled.vision.camera import Camera, source_factory
from needled.vision.charuco import BoardSpec


@dataclass
class LearnedRobot:
    seed: int
    camera_path: Path
    identification_path: Path
    camera: dict[str, Any]
    identification: dict[str, Any]
    timings_s: dict[str, float]
    # Simulator truth taken while the robot was still powered (its MCU counts match): the
    # build, and where each marker truly was at each stop of the sweep (camera frame, mm).
    build: dict[str, Any]
    markers_at_stops: list[dict[str, Any]]
    # The stops (sweep order) at which a motor's rack truly fell out of step with its count.
    lost_at_stops: list[int]


# A 300 mm vernier caliper across the board's 270 mm (1 sigma, mm): +-0.03 mm resolution,
# and where the squares' edges are on paper (an estimate).
CALIPER_MM = 0.05


def configs(seed: int, folder: Path) -> tuple[config.Config, config.Config]:
    """(nominal, ours) configs of one simulated robot: same world, same seed."""
    nominal = simrun.bench_config(seed, folder)
    cam = nominal.vision.camera.model_copy(
        update={"calibration_path": str(folder / f"camera-{seed}.json")}
    )
    ours = nominal.model_copy(
        update={
            "vision": nominal.vision.model_copy(update={"camera": cam}),
            "kinematics": nominal.kinematics.model_copy(
                update={"identification_path": str(folder / f"identification-{seed}.json")}
            ),
        }
    )
    return nominal, ours


async def calibrate_camera(cfg: config.Config, out: Path) -> dict[str, Any]:
    """The board views in this robot's simulator (started for it, left on for the daemon)."""
    device = SimDevice(cfg, simrun.REPO)
    await device.start()
    assert device.client is not None
    cam_cfg = cfg.vision.camera.model_copy(
        update={"type": "shm", "shm_path": device.frames_path, "calibration_path": ""}
    )
    cam = Camera(source_factory(cam_cfg), cam_cfg)
    try:
        board = BoardSpec()
        # The person measures the printed board with a caliper, as `calibrate-camera`
        # asks; the simulator's print is what they measure, the caliper's error theirs.
        printed = float((await device.client.request("build"))["board_print_scale"])
        caliper = np.random.default_rng(cfg.sim.seed + 7000)
        width_mm = board.columns * board.square_mm * printed + caliper.normal(0, CALIPER_MM)
        board = board.measured(width_mm)
        res = await calibrate(cam, SimHand(device.client, BoardSpec()), board, person=False)
    finally:
        cam.close()
        await device.detach()
    res["calibration"].save(out)
    return res["calibration"].to_dict()


async def identify(d: Daemon, timeout_s: float = 600.0) -> dict[str, Any]:
    runner = d.service.identification
    assert runner is not None
    await runner.start("bench")
    state = await simrun.wait_state(d, State.IDENTIFYING, timeout_s)
    if state != State.READY or runner.last is None:
        why = runner.error or d.service.machine.latched_reason or "no cause recorded"
        raise RuntimeError(f"identification ended in {state.value}: {why}")
    return dict(runner.last)


async def learn_as_a_user(seed: int, folder: Path, failures: list[str]) -> bool:
    """Learn robot ``seed`` before a bench's "ours" row, as a service engineer would: an
    attempt that fails (a fault of the VM's, say: a loop stalled past its limit) is recorded
    with its cause and made once more. Whether the robot was learned."""
    for attempt in (1, 2):
        try:
            await learn(seed, folder)
            return True
        except Exception as exc:  # a robot that could not be learned: a result
            failures.append(f"seed {seed}, attempt {attempt}: {exc!r}")
            print(f"seed {seed}: learning failed, attempt {attempt}: {exc}", file=sys.stderr)
    return False


async def learn(seed: int, folder: Path) -> LearnedRobot:
    """Camera calibration, calibration and identification of robot ``seed``; the daemon
    that identified it is stopped (its world saved) so the next one loads the result."""
    _nominal, ours = configs(seed, folder)
    timings = {}
    t0 = time.monotonic()
    camera = await calibrate_camera(ours, Path(ours.vision.camera.calibration_path))
    timings["camera_calibration_s"] = time.monotonic() - t0
    d = Daemon(ours)
    await d.start()
    try:
        t0 = time.monotonic()
        await simrun.calibrate(d)
        timings["calibration_s"] = time.monotonic() - t0
        t0 = time.monotonic()
        assert d.sim is not None and d.sim.client is not None
        client = d.sim.client
        racks = RackRecorder(d)
        recorder = asyncio.get_running_loop().create_task(racks.run())
        try:
            result = await identify(d)
        finally:
            recorder.cancel()
            # Its end retrieved: a recorder that failed must not log a stray traceback.
            await asyncio.gather(recorder, return_exceptions=True)
        timings["identification_s"] = time.monotonic() - t0
        build = await client.request("build")
        # Each stop's truth at the racks as they were then: a step lost later in the sweep
        # moved the counts against the racks, not the stop's markers.
        stop_counts = result["fit"]["stop_counts"]
        at_stops = racks.at_stops(stop_counts)
        truth = [
            (await client.request("markers_at_counts", racks=r))["markers_camera_mm"]
            for r in at_stops
        ]
    finally:
        await d.stop()
    return LearnedRobot(
        seed,
        Path(ours.vision.camera.calibration_path),
        Path(ours.kinematics.identification_path),
        camera,
        result,
        timings,
        build,
        truth,
        lost_at_stops(stop_counts, at_stops),
    )


def lost_at_stops(stops: list[dict[str, int]], racks: list[list[list[int]]]) -> list[int]:
    """The stops at which some motor's count minus its rack changed since the stop before:
    a step lost (or gained) on the way there, as the simulator's truth has it."""

    def slack(k: int) -> list[int]:
        counts = [int(stops[k][c]) for c in sorted(stops[k], key=int)]
        return [counts[c] - r for c, motors in enumerate(racks[k]) for r in motors]

    return [k for k in range(1, len(stops)) if slack(k) != slack(k - 1)]


class RackRecorder:
    """The simulator's true rack steps beside the MCU's counts while the robot is still,
    sampled through the sweep (truth for scoring each stop)."""

    def __init__(self, d: Daemon) -> None:
        self._d = d
        self.samples: list[tuple[dict[int, int], list[list[int]]]] = []

    async def run(self) -> None:
        d = self._d
        while True:
            client = d.sim.client if d.sim is not None else None
            if client is None:  # the simulator's link is being made anew: no truth to read
                await asyncio.sleep(0.1)
                continue
            truth = await client.truth()
            counts = d.service.controller.reported_steps
            if counts is not None and truth["moving_mask"] == 0:
                racks: dict[int, list[int]] = {}
                for m in truth["motors"]:
                    racks.setdefault(int(m["channel"]), []).append(int(m["rack_steps"]))
                self.samples.append((dict(counts), [racks[c] for c in sorted(racks)]))
            await asyncio.sleep(0.1)

    def at_stops(self, stops: list[dict[str, int]]) -> list[list[list[int]]]:
        """The racks recorded at each stop's counts, in order."""
        out, i = [], 0
        for stop in stops:
            want = {int(c): int(n) for c, n in stop.items()}
            while i < len(self.samples) and self.samples[i][0] != want:
                i += 1
            if i == len(self.samples):
                raise RuntimeError(f"no rack sample at the stop's counts {want}")
            out.append(self.samples[i][1])
            while i < len(self.samples) and self.samples[i][0] == want:
                i += 1
        return out


ROWS = {
    "nominal": "the URDF as given and the camera's own report",
    "ours": "camera calibration (ChArUco) + identification, learned per robot",
}


def parse_rows(prog: str, text: str) -> list[str]:
    """The ``--rows`` of a bench (comma-separated names of ROWS); SystemExit otherwise."""
    rows = [r for r in text.split(",") if r]
    if not rows or set(rows) - set(ROWS):
        raise SystemExit(f"{prog}: --rows from {', '.join(ROWS)}")
    return rows


def error_model(cfg: config.Config) -> dict[str, Any]:
    """The error model a bench ran under (what each JSON states)."""
    return {
        "sim_build": cfg.sim.build.model_dump(),
        "marker_placement_prior_mm": cfg.vision.measure.marker_position_sigma_mm,
        "needle_clearance_mm_per_guide": cfg.sim.needle.clearance_mm_per_guide,
        "depth_scale_error_frac": cfg.sim.camera.depth_scale_error_frac,
        "board_caliper_sigma_mm": CALIPER_MM,
    }
