"""The simulated world in a process of its own: the robot's true motors, the MCU on a
pseudo-terminal, the camera into shared memory, the needle in the patient, and the control
channel for truth and faults.

It reads the robot's design as the daemon does (URDF and config); it hands the daemon
nothing but bytes on its serial line and pixels in its frame ring. Its world survives
restarts: it saves the true motor positions while they change and at exit, and a simulator
started on the same folder powers up where the last one stopped, as a robot left on the
table would.

Run it with ``needled sim`` (foreground; a daemon started later finds it), or let the
daemon start it (then it exits once no daemon has held its control channel for
``[sim] orphan_timeout_s``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from needled import realtime
from needled.config import Config
from needled.kinematics.model import RobotModel, resolve_urdf
from needled.kinematics.steps import StepModel
from needled.sim.asbuilt import (
    INSERTION_TOP,
    NEEDLE_PLAY,
    NEEDLE_ROLL,
    TILT_TOP,
    ChannelLayout,
    TrueNeedleLine,
    draw_as_built,
)
from needled.sim.bench_ops import BenchOps, planned_joints
from needled.sim.camera import CameraSpec, SimCamera, TruthShare
from needled.sim.control import ControlServer, SimError
from needled.sim.mcu import SimMcu
from needled.sim.motors import SimMotors
from needled.sim.needle import NEEDLE_IN_GUIDES, SimNeedle
from needled.sim.paths import BackgroundWriter, SimPaths, write_atomic

log = logging.getLogger("needled.sim")

TRUTH_PERIOD_S = 0.004  # the camera's view of the true joints: well above 30 fps
SAVE_PERIOD_S = 0.25
CAMERA_READY_TIMEOUT_S = 30.0


class SimWorld:
    def __init__(
        self, cfg: Config, base_dir: Path | None, paths: SimPaths, orphan_timeout_s: float | None
    ) -> None:
        self.cfg = cfg
        self.paths = paths
        self.orphan_timeout_s = orphan_timeout_s
        sim = cfg.sim
        # The robot as designed (its own copy of the URDF and the motor layout), then the
        # robot as built from it: that one is rendered, stepped and scored.
        # (Never the daemon's identification: the simulator is the robot, not a model of it;
        # and no planner: nothing here plans a move.)
        design = RobotModel.load(resolve_urdf(cfg.kinematics, base_dir))
        steps = StepModel.from_config(cfg.kinematics, design)
        # A sixth stream for the needle's parts: the first five stay what they were.
        seeds = np.random.SeedSequence(sim.seed).spawn(6)
        self.hand_rng = np.random.default_rng(seeds[4])
        layout = [
            ChannelLayout(steps.channels[c].joint, len(steps.channels[c].motors))
            for c in sorted(steps.channels)
        ]
        self.built = draw_as_built(
            sim.build,
            sim.camera,
            Path(design.urdf_path).read_text(),
            layout,
            np.random.default_rng(seeds[3]),
            np.random.default_rng(seeds[5]),
        )
        self.line = TrueNeedleLine(self.built.urdf_text)
        self.motors = SimMotors.from_robot(
            sim.motors,
            np.random.default_rng(seeds[0]),
            steps,
            design,
            pitch_scale=self.built.pitch_scale,
            upper_stop_frac=self.built.upper_stop_frac,
        )
        self.needle_tip_mm: list[float] | None = None
        self._last_boot_id: int | None = None
        self.restored = self._restore()
        # A simulator started again is the robot powered up again: its MCU boots anew.
        self.mcu = SimMcu(
            sim.motors, np.random.default_rng(seeds[1]), self.motors, self._last_boot_id
        )
        self.needle = SimNeedle(sim.needle, np.random.default_rng(seeds[2]))
        vis = cfg.vision
        # The cart has a camera only where the config reads one ([vision] enabled): a world
        # without one renders nothing (most tests, a motion-only bench).
        self.camera: SimCamera | None = None
        # While a needle is in the guides: the top tilt it settled at (rad) and its play
        # (needle_joints), and the top chain's insertion joint as a linear map of the hand's
        # push (m at no push, m per m).
        self._needle_joints: tuple[dict[str, float], float, float] | None = None
        self._truth_share = TruthShare(list(self.rendered_truth()))
        if vis.enabled:
            spec = CameraSpec(
                sim.camera,
                self.built.urdf_text,
                sim.seed,
                self.built.lens,
                aruco_ids=dict(vis.aruco.ids) if vis.marker_type == "aruco" else None,
                aruco_dictionary=vis.aruco.dictionary,
                depth_bias=(sim.build.depth_bias_mm, sim.build.depth_bias_correlation_px)
                if sim.build.enabled
                else None,
            )
            self.camera = SimCamera(
                spec,
                self._truth_share,
                paths.frames,
                active=lambda: self.control.clients > 0,
            )
        self._ops = BenchOps(self)
        self.control = ControlServer(
            {
                "hello": self._hello,
                "truth": self._truth_op,
                "build": self._ops.build,
                "board": self._ops.board,
                "markers_at_counts": self._ops.markers_at_counts,
                "depth_bias_at": self._ops.depth_bias_at,
                "guides": self._ops.guides,
                "markers_now": self._ops.markers_now,
                "fault": self._fault,
                "slip": self._slip,
                "steps_after": self._steps_after,
                "load_needle": self._load_needle,
                "insert_needle": self._insert_needle,
                "withdraw_needle": self._withdraw_needle,
                "push_needle": self._push_needle,
                "retract_needle": self._retract_needle,
                "shutdown": self._shutdown_op,
            }
        )
        self._done = asyncio.Event()
        self._started_s = time.monotonic()
        self._saved = ""
        self._saver = BackgroundWriter(self.paths.world)

    # ----------------------------------------------------------------- lifecycle
    async def run(self) -> None:
        if self.camera is not None:
            # First: forked before the loop holds signals, a pty or a socket, and at the
            # process's normal priority, before the clock's rises.
            self.camera.start()
        self._saver.start()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self._done.set)
        self.paths.folder.mkdir(parents=True, exist_ok=True)
        await self.mcu.start()
        assert self.mcu.port_path is not None
        tmp = self.paths.tty.with_name("mcu.tty.new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(self.mcu.port_path, tmp)
        os.replace(tmp, self.paths.tty)
        # Only this loop is the MCU's clock: the executor's threads (the camera's start and
        # stop, a board handed over, the truth queries' scene built in 1-2 s of CPU) run at
        # normal priority, though created by this thread after its priority rose.
        loop.set_default_executor(ThreadPoolExecutor(initializer=realtime.reset_to_normal))
        sched = realtime.enter(
            self.cfg.sim.mcu_realtime_priority, "simulated MCU clock", "[sim] mcu_realtime_priority"
        )
        tasks = [
            asyncio.create_task(self._follow_truth(), name="sim.truth"),
            asyncio.create_task(self._keep_saved(), name="sim.save"),
        ]
        if self.camera is not None:
            await loop.run_in_executor(None, self.camera.wait_ready, CAMERA_READY_TIMEOUT_S)
        await self.control.start()
        write_atomic(
            self.paths.endpoint,
            json.dumps(
                {
                    "pid": os.getpid(),
                    "control_host": "127.0.0.1",
                    "control_port": self.control.port,
                    "tty": str(self.paths.tty),
                    "frames": str(self.paths.frames),
                }
            ),
        )
        log.info(
            "simulator ready",
            extra={
                "tty": self.mcu.port_path,
                "control_port": self.control.port,
                "restored": self.restored,
            },
        )
        if self.orphan_timeout_s is not None:
            tasks.append(asyncio.create_task(self._exit_when_orphaned(), name="sim.orphan"))
        try:
            await self._done.wait()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await self.control.stop()
            if self.camera is not None:
                await loop.run_in_executor(None, self.camera.stop)
            await self.mcu.stop()
            realtime.leave(sched)
            self._save()
            self._saver.close()
            if self._saver.failure is not None:
                log.error("world not saved", extra={"error": self._saver.failure})
            for p in (self.paths.endpoint, self.paths.tty):
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
            log.info("simulator stopped", extra={"steps_total": self.mcu.steps_total})

    async def _follow_truth(self) -> None:
        while True:
            self._truth_share.write(self.rendered_truth())
            if self.camera is not None:
                self.camera.follow_active()
            await asyncio.sleep(TRUTH_PERIOD_S)

    def built_joints(self) -> dict[str, float]:
        """The as-built robot's joints: each carriage's centre and each coupled one's skew."""
        return {
            **self.motors.joint_positions(),
            **self.built.skews(self.motors.motor_positions()),
        }

    def rendered_truth(self) -> dict[str, float]:
        """What the camera draws: the robot, and the needle where the hand has it now (its
        tilt and insertion joint; with no needle in the guides, none is drawn)."""
        held, joints = self.needle.held, self._needle_joints
        hand = {TILT_TOP: 0.0, **dict.fromkeys((*NEEDLE_PLAY, NEEDLE_ROLL), 0.0)}
        hand[INSERTION_TOP] = 0.0
        hand[NEEDLE_IN_GUIDES] = 0.0
        if held is not None and joints is not None:
            fixed, q0, per_m = joints
            push = held.push_m(time.monotonic())
            hand = {**hand, **fixed, INSERTION_TOP: q0 + per_m * push, NEEDLE_IN_GUIDES: 1.0}
        return {**self.built_joints(), **hand}

    async def _keep_saved(self) -> None:
        while True:
            await asyncio.sleep(SAVE_PERIOD_S)
            self._save()

    async def _exit_when_orphaned(self) -> None:
        assert self.orphan_timeout_s is not None
        alone_since = time.monotonic()
        while True:
            await asyncio.sleep(0.5)
            if self.control.clients > 0:
                alone_since = time.monotonic()
            elif time.monotonic() - alone_since > self.orphan_timeout_s:
                log.warning("no daemon for a while: the simulator stops")
                self._done.set()
                return

    def _save(self) -> None:
        text = json.dumps(
            {
                "seed": self.cfg.sim.seed,
                "motors": self.motors.state(),
                "needle_tip_mm": self.needle_tip_mm,
                "mcu_boot_id": self.mcu.boot_id,
            }
        )
        if text != self._saved:
            self._saver.submit(text)
            self._saved = text

    def _restore(self) -> bool:
        try:
            data = json.loads(self.paths.world.read_text())
        except (OSError, ValueError):
            return False
        if data.get("seed") != self.cfg.sim.seed or not self.motors.restore(data["motors"]):
            log.warning("saved world is another robot's: powering up fresh")
            return False
        tip = data.get("needle_tip_mm")
        self.needle_tip_mm = [float(v) for v in tip] if tip else None
        boot = data.get("mcu_boot_id")
        self._last_boot_id = int(boot) if isinstance(boot, int) else None
        return True

    # ----------------------------------------------------------------- control ops
    async def _hello(self, req: dict[str, Any]) -> dict[str, Any]:
        return {
            "pid": os.getpid(),
            "seed": self.cfg.sim.seed,
            "orphan_timeout_s": self.orphan_timeout_s,
            "restored": self.restored,
            "camera_error": self.camera.error if self.camera is not None else None,
            "uptime_s": time.monotonic() - self._started_s,
        }

    async def _truth_op(self, req: dict[str, Any]) -> dict[str, Any]:
        joints = self.motors.joint_positions()
        motors = self.motors.truth()
        return {
            "joints_si": joints,
            "units": {t.joint: t.unit for t in motors},
            "motors": [
                {
                    "channel": t.channel,
                    "motor": t.motor,
                    "joint": t.joint,
                    "rack_steps": t.steps,
                    "lost_steps": t.lost_steps,
                }
                for t in motors
            ],
            "steps_total": self.mcu.steps_total,
            "last_step_s": self.mcu.last_step_s if self.mcu.steps_total else None,
            "moving_mask": self.mcu.logic.moving_mask(),
            "mcu_uptime_ms": self.mcu.uptime_ms,
            "mcu_resets": self.mcu.resets,
            "mcu_boot_id": self.mcu.boot_id,
            "camera_frames": self.camera.frames if self.camera is not None else 0,
            "needle_tip_mm": self.needle_tip_mm,
            # The hand's push from the top guide along the real needle (mm), None: no needle.
            "needle_push_mm": None
            if self.needle.held is None
            else self.needle.held.push_m(time.monotonic()) * 1e3,
            "mcu_clock_gap_max_ms": self.mcu.clock_gap_max_ms,
            "mcu_clock_stalls": self.mcu.clock_stalls,
            "mcu_clock_worst_stall": (
                self.mcu.worst_stall.to_dict() if self.mcu.worst_stall is not None else None
            ),
            "camera_frame_gap_max_ms": self.camera.frame_gap_max_ms if self.camera else 0.0,
        }

    def _channel(self, req: dict[str, Any]) -> int:
        ch = req.get("channel")
        if not isinstance(ch, int) or isinstance(ch, bool) or not 0 <= ch < self.motors.channels:
            raise SimError(f"channel {ch!r}: the robot has channels 0..{self.motors.channels - 1}")
        return ch

    async def _fault(self, req: dict[str, Any]) -> dict[str, Any]:
        kind = req.get("kind")
        if kind == "mcu_reset":
            self.mcu.reset()
        elif kind == "estop_pin":
            if not isinstance(req.get("pressed"), bool):
                raise SimError("estop_pin needs pressed: true or false")
            self.mcu.set_estop(req["pressed"])
        elif kind == "motor_stall":
            ch = self._channel(req)
            if not isinstance(req.get("stalled"), bool):
                raise SimError("motor_stall needs channel and stalled")
            (self.motors.stalled.add if req["stalled"] else self.motors.stalled.discard)(ch)
        elif kind == "link_bytes":
            drop, corrupt = req.get("drop_probability"), req.get("corrupt_probability")
            if drop is None and corrupt is None:
                raise SimError("link_bytes needs drop_probability or corrupt_probability")
            for p in (drop, corrupt):
                if p is not None and not (isinstance(p, int | float) and 0.0 <= p <= 1.0):
                    raise SimError(f"probability {p!r} is not in [0, 1]")
            for faults in (self.mcu.rx_faults, self.mcu.tx_faults):
                if drop is not None:
                    faults.drop_probability = float(drop)
                if corrupt is not None:
                    faults.corrupt_probability = float(corrupt)
        else:
            raise SimError(f"unknown fault kind {kind!r}")
        return {"injected": kind}

    async def _slip(self, req: dict[str, Any]) -> dict[str, Any]:
        steps = req.get("steps")
        if not isinstance(steps, int) or isinstance(steps, bool):
            raise SimError("slip needs steps (an integer)")
        self.motors.slip(self._channel(req), steps)
        return {}

    async def _steps_after(self, req: dict[str, Any]) -> dict[str, Any]:
        """How many steps the motors took after ``t_s`` (the shared monotonic clock), and
        when the last one was: what a STOP's latency is measured against."""
        t = req.get("t_s")
        if not isinstance(t, int | float):
            raise SimError("steps_after needs t_s (monotonic seconds)")
        times = self.mcu.step_times_s
        count = 0
        for x in reversed(times):  # newest first: stop at the first step before t
            if x <= t:
                break
            count += 1
        return {
            "count": count,
            "last_step_s": times[-1] if times else None,
            "steps_total": self.mcu.steps_total,
        }

    async def _load_needle(self, req: dict[str, Any]) -> dict[str, Any]:
        """The simulated hand puts a needle through the guides, its tip on the skin, and
        pushes it toward ``push_from_top_guide_m`` along the line the robot truly holds (its
        passive joints settled from the plan's) at the hand's speed."""
        push = req.get("push_from_top_guide_m")
        if not isinstance(push, int | float) or not 0.0 < push < 1.0:
            raise SimError(f"{req['op']} needs push_from_top_guide_m in (0, 1) m")
        roll = req.get("roll_rad", 0.0)
        if isinstance(roll, bool) or not isinstance(roll, int | float) or not -4.0 <= roll <= 4.0:
            raise SimError(f"{req['op']}: roll_rad must be in [-4, 4] rad")
        robot = self.built_joints()
        top_m, bottom_m, passive = self.line.settle(robot, planned_joints(req))
        try:
            held = self.needle.load(top_m, bottom_m, float(push), time.monotonic())
            # The drawn needle (and its hub marker) on the line the hand's needle lies on.
            play, q0, per_m = self.line.needle_joints(
                {**robot, **passive}, held.top_m, held.axis, float(roll)
            )
        except ValueError as exc:
            self.needle.unload()  # none held where none can be drawn
            raise SimError(str(exc)) from None
        self._needle_joints = ({TILT_TOP: passive[TILT_TOP], **play}, q0, per_m)
        return {"skin_push_mm": held.skin_push_m * 1e3}

    async def _insert_needle(self, req: dict[str, Any]) -> dict[str, Any]:
        """The clinician confirms the push complete: the tip is where the hand's push ends
        (a needle loaded now if none was)."""
        if self.needle.held is None:
            await self._load_needle(req)
        now = time.monotonic()
        tip = self.needle.finish(now)
        held = self.needle.held
        assert held is not None  # loaded above
        self.needle_tip_mm = [float(v * 1e3) for v in tip]
        push_m = held.push_m(now)
        return {
            "tip_mm": self.needle_tip_mm,
            "push_mm": push_m * 1e3,
            "depth_mm": (push_m - held.skin_push_m) * 1e3,
        }

    async def _push_needle(self, req: dict[str, Any]) -> dict[str, Any]:
        """The hand moves the needle it holds to ``push_from_top_guide_m`` and holds it there
        (the same needle, as it lies in the holes: no new load)."""
        push = req.get("push_from_top_guide_m")
        if not isinstance(push, int | float) or not 0.0 < push < 1.0:
            raise SimError(f"{req['op']} needs push_from_top_guide_m in (0, 1) m")
        held = self.needle.held
        if held is None:
            raise SimError("no needle in the guides to push")
        held.goal_push_m = float(push)
        self.needle.finish(time.monotonic())
        return {"push_mm": float(push) * 1e3}

    async def _withdraw_needle(self, req: dict[str, Any]) -> dict[str, Any]:
        """The hand starts pulling the needle out (its tip back to the skin)."""
        if self.needle.held is not None:
            self.needle.withdraw(time.monotonic())
        return {}

    async def _retract_needle(self, req: dict[str, Any]) -> dict[str, Any]:
        """The needle leaves the guides (pulled out, or let go of in the patient)."""
        self.needle.unload()
        self._needle_joints = None
        self.needle_tip_mm = None
        return {}

    async def _shutdown_op(self, req: dict[str, Any]) -> dict[str, Any]:
        asyncio.get_running_loop().call_soon(self._done.set)
        return {}
