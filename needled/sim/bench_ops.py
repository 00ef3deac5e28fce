"""The simulator's bench and calibration ops (its control channel): the robot as built,
where its markers truly are at given counts, and the hand that holds a calibration board.
Truth for benches and tests, never for the daemon's control."""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, Any

from needled.sim.board import held_where_asked
from needled.sim.camera import make_renderer
from needled.sim.control import SimError
from needled.sim.render import SimRenderer

if TYPE_CHECKING:
    from needled.sim.world import SimWorld


def planned_joints(req: dict[str, Any]) -> dict[str, float]:
    """A request's ``planned_joints`` (joint name -> value, SI): where the hand's needle
    settles from. Refused with the reason when it is not an object of numbers."""
    planned = req.get("planned_joints", {})
    if not isinstance(planned, dict):
        raise SimError("planned_joints must be an object of joint values")
    try:
        return {str(k): float(v) for k, v in planned.items()}
    except (TypeError, ValueError) as exc:
        raise SimError(f"planned_joints must be numbers: {exc}") from None


class BenchOps:
    def __init__(self, world: SimWorld) -> None:
        self._w = world
        self._geometry: SimRenderer | None = None
        self._geometry_lock = asyncio.Lock()

    async def _camera_geometry(self) -> SimRenderer:
        """The camera's scene as its process builds it (same spec, same seed: the same lens,
        pose and depth bias), built here once for truth queries; it never renders a frame."""
        camera = self._w.camera
        if camera is None:
            raise SimError("this simulator has no camera")
        async with self._geometry_lock:
            if self._geometry is None:
                loop = asyncio.get_running_loop()
                self._geometry = await loop.run_in_executor(None, make_renderer, camera.spec)
        return self._geometry

    async def build(self, req: dict[str, Any]) -> dict[str, Any]:
        """The robot as built (truth, for benches): what was drawn, and the URDF."""
        return {
            "enabled": self._w.cfg.sim.build.enabled,
            "seed": self._w.cfg.sim.seed,
            **self._w.built.offsets,
            "urdf": self._w.built.urdf_text if req.get("urdf") else None,
        }

    async def board(self, req: dict[str, Any]) -> dict[str, Any]:
        """A person holds the calibration board where asked (``pose``, camera frame), as
        steadily as a hand does, or takes it away (``pose`` null)."""
        camera = self._w.camera
        if camera is None:
            raise SimError("this simulator has no camera")
        loop = asyncio.get_running_loop()
        if req.get("pose") is None:
            await loop.run_in_executor(None, camera.hold_board, None)
            return {"held": None}
        try:
            placement = held_where_asked(
                req, self._w.cfg.sim.build, self._w.built.board_print_scale, self._w.hand_rng
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise SimError(f"board: {exc}") from None
        try:
            await loop.run_in_executor(None, camera.hold_board, placement)
        except RuntimeError as exc:
            raise SimError(str(exc)) from None
        return {"held": placement.pose.to_dict(), "print_scale": placement.print_scale}

    async def markers_at_counts(self, req: dict[str, Any]) -> dict[str, Any]:
        """Truth for benches: where the camera would truly see each marker (its frame, mm)
        if the MCU's counts were ``counts`` (channel -> count), the racks keeping their
        present offsets from the counts (no steps lost on the way); or at ``racks`` (per
        channel, per motor: true rack steps a bench recorded)."""
        renderer = await self._camera_geometry()
        motors = self._w.motors
        try:
            if "racks" in req:
                racks = [[int(n) for n in row] for row in req["racks"]]
            else:
                counts = {int(c): int(n) for c, n in req["counts"].items()}
                racks = [
                    [
                        n + counts[ch] - self._w.mcu.logic.ch[ch].position
                        for n in motors.true_steps(ch)
                    ]
                    for ch in range(motors.channels)
                ]
            joints = {
                **motors.joint_positions(racks),
                **self._w.built.skews(motors.motor_positions(racks)),
            }
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
            raise SimError(
                f"markers_at_counts needs counts (or racks) of every channel: {exc!r}"
            ) from None
        markers = renderer.markers.copy().centres_m(joints)
        return {
            "markers_camera_mm": {
                n: [float(v) for v in renderer.to_camera(p)[0] * 1000.0] for n, p in markers.items()
            },
            "joints_si": joints,
        }

    async def markers_now(self, req: dict[str, Any]) -> dict[str, Any]:
        """Truth for benches: where the camera truly sees each marker drawn now (its frame,
        mm): the robot's, and the needle-hub marker's while a needle is in the guides (where
        the hand has it, with its play and roll)."""
        renderer = await self._camera_geometry()
        centres = renderer.true_camera_centres_m(self._w.rendered_truth())
        return {"markers_camera_mm": {n: [float(v * 1e3) for v in p] for n, p in centres.items()}}

    async def guides(self, req: dict[str, Any]) -> dict[str, Any]:
        """Truth for benches: where the needle's guide holes truly are now (robot frame,
        mm), the passive joints settled from ``planned_joints`` as a needle would settle
        them: what the model's prediction of the line is scored against; and the actuated
        joints there (each coupled carriage's skew too, SI)."""
        joints = self._w.built_joints()
        top_m, bottom_m, _ = self._w.line.settle(joints, planned_joints(req))
        return {
            "top_mm": [float(v * 1e3) for v in top_m],
            "bottom_mm": [float(v * 1e3) for v in bottom_m],
            "joints_si": {j: float(v) for j, v in joints.items()},
        }

    async def depth_bias_at(self, req: dict[str, Any]) -> dict[str, Any]:
        """Truth for tests and benches: the depth unit's true fixed bias at ``pixels``
        ([[u, v], ...]) as ``bias_mm = bias_per_mm2 * z^2`` (zeros with no bias drawn)."""
        renderer = await self._camera_geometry()
        field = renderer.depth_bias_per_mm2
        try:
            pixels = [(int(u), int(v)) for u, v in req["pixels"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise SimError(f"depth_bias_at needs pixels [[u, v], ...]: {exc!r}") from None
        h, w = renderer.shape
        if any(not (0 <= u < w and 0 <= v < h) for u, v in pixels):
            raise SimError(f"depth_bias_at: pixels must lie in the {w} x {h} image")
        values = [0.0 if field is None else float(field[v, u]) for u, v in pixels]
        return {"bias_per_mm2": values}
