"""Viser 3D view: the robot from the URDF at its measured joints, the commanded pose as a
ghost, the planned target / entry / needle line and insertion depth.

Threads: viser serves from its own thread. The update methods (``set_*``) may be called
from any thread; they compute FK with this view's own ``pin.Data`` under a lock and push
poses to viser. GUI callbacks run in viser's thread and never touch daemon state: they hand
the request to the daemon loop with ``loop.call_soon_threadsafe(on_request, name, args)``.
Scene paths: ``/robot/<geometry>``, ``/ghost/<geometry>``, ``/plan/...``. Scene units are
metres (robot frame); the ``set_plan`` arguments are millimetres.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pinocchio as pin

from needled.kinematics.model import RobotModel
from needled.kinematics.settings import KinematicsConfig

# Camera pose changes smaller than this are marker noise, not a moved camera (set_camera).
CAMERA_DEADBAND_M = 0.002
CAMERA_DEADBAND_RAD = float(np.deg2rad(0.5))

RequestHandler = Callable[[str, dict[str, Any]], None]
#: A point in mm: a 3-sequence or a numpy array.
PointMm = Sequence[float] | np.ndarray


def _rgb(rgba: np.ndarray) -> tuple[int, int, int]:
    return (int(rgba[0] * 255), int(rgba[1] * 255), int(rgba[2] * 255))


class RobotScene:
    """The daemon's 3D view component (``__init__`` does no I/O)."""

    def __init__(
        self,
        cfg: KinematicsConfig,
        model: RobotModel,
        host: str = "127.0.0.1",
        port: int = 8471,
        on_request: RequestHandler | None = None,
    ) -> None:
        self.cfg = cfg
        self.model = model
        self.host, self.port = host, port
        self.on_request = on_request
        self._server: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._lock = threading.Lock()
        self._data = model.new_data()
        self._gdata = pin.GeometryData(model.visual_model)
        self._handles: dict[str, dict[str, Any]] = {"robot": {}, "ghost": {}}
        self._plan: dict[str, Any] = {}
        self.measured: dict[str, float] = {}
        self.commanded: dict[str, float] | None = None
        self.needle: tuple[list[float], list[float]] | None = None
        self.camera_pose: tuple[np.ndarray, np.ndarray] | None = None

    # --------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        """Bind the port and build the scene (in a worker thread: it does socket I/O)."""
        self._loop = asyncio.get_running_loop()
        await self._loop.run_in_executor(None, self._build)

    async def stop(self) -> None:
        server, self._server = self._server, None
        if server is not None and self._loop is not None:
            await self._loop.run_in_executor(None, server.stop)

    @property
    def running(self) -> bool:
        return self._server is not None

    def _build(self) -> None:
        import rich
        import viser

        # viser writes "(viser) Server stopped" through rich's console on stdout whatever
        # `verbose` says; the daemon's stdout carries nothing (logs are on stderr, bench
        # JSON on stdout), so rich's global console, which only viser uses here, is quiet.
        rich.reconfigure(quiet=True)
        server = viser.ViserServer(host=self.host, port=self.port, verbose=False)
        actual = int(server.get_port())
        if self.port and actual != self.port:
            # viser moves to the next free port without a word: the panel's link and
            # /status would name a port nobody serves (or another program's).
            server.stop()
            raise RuntimeError(
                f"3D view: cannot listen on {self.host}:{self.port} (in use; [view] port)"
            )
        self.port = actual
        scene = server.scene
        scene.set_up_direction("+z")
        # Start close to the robot (it is 0.26 m wide): viser's default camera sits metres away.
        server.initial_camera.position = (0.35, -0.45, 0.40)
        server.initial_camera.look_at = (0.0, 0.0, 0.04)
        for layer, opacity in (("robot", None), ("ghost", 0.25)):
            for obj in self.model.visual_model.geometryObjects:
                self._handles[layer][obj.name] = self._add_geometry(
                    scene, f"/{layer}/{obj.name}", obj, opacity
                )
        for h in self._handles["ghost"].values():
            h.visible = False
        # The skin plane (z = 0): the needle goes in below it.
        scene.add_box("/skin", color=(230, 190, 170), dimensions=(0.30, 0.30, 0.0005), opacity=0.2)
        stop = server.gui.add_button("STOP")
        ghost = server.gui.add_checkbox("Show commanded pose", initial_value=True)

        @stop.on_click
        def _(_: Any) -> None:  # viser thread: hand over, never act here
            self._forward("stop", {})

        @ghost.on_update
        def _(_: Any) -> None:  # scene-only setting, stays inside the view
            with self._lock:
                show = bool(ghost.value) and self.commanded is not None
                for h in self._handles["ghost"].values():
                    h.visible = show

        self._server = server
        self._ghost_toggle = ghost
        self.set_measured_joints(self.measured)

    @staticmethod
    def _add_geometry(scene: Any, path: str, obj: Any, opacity: float | None) -> Any:
        g = obj.geometry
        colour = _rgb(obj.meshColor)
        if hasattr(g, "halfSide"):
            return scene.add_box(
                path, color=colour, dimensions=tuple(2.0 * g.halfSide), opacity=opacity
            )
        if hasattr(g, "halfLength"):
            return scene.add_cylinder(
                path,
                radius=float(g.radius),
                height=2.0 * float(g.halfLength),
                color=colour,
                opacity=opacity,
            )
        return scene.add_icosphere(path, radius=float(getattr(g, "radius", 0.002)), color=colour)

    def _forward(self, name: str, args: dict[str, Any]) -> None:
        if self.on_request is not None and self._loop is not None:
            self._loop.call_soon_threadsafe(self.on_request, name, args)

    # --------------------------------------------------------------- updates
    def _pose(
        self, layer: str, joints: dict[str, float]
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        q = self.model.q_from_joints(joints)
        pin.forwardKinematics(self.model.model, self._data, q)
        pin.updateGeometryPlacements(
            self.model.model, self._data, self.model.visual_model, self._gdata
        )
        poses = {}
        for obj, m in zip(self.model.visual_model.geometryObjects, self._gdata.oMg, strict=True):
            wxyz = pin.Quaternion(m.rotation).coeffs()  # x, y, z, w
            poses[obj.name] = (m.translation.copy(), np.array([wxyz[3], wxyz[0], wxyz[1], wxyz[2]]))
            h = self._handles[layer].get(obj.name)
            if h is not None:
                h.position = poses[obj.name][0]
                h.wxyz = poses[obj.name][1]
        return poses

    def set_measured_joints(self, joints: dict[str, float]) -> dict[str, Any]:
        """Show the robot at ``joints`` (URDF units); returns the geometry poses (m, wxyz)."""
        with self._lock:
            self.measured = dict(joints)
            return self._pose("robot", self.measured)

    def set_commanded_joints(self, joints: dict[str, float] | None) -> None:
        """Show the commanded pose as a ghost (None hides it)."""
        with self._lock:
            self.commanded = None if joints is None else dict(joints)
            show = self.commanded is not None and (
                self._server is None or bool(self._ghost_toggle.value)
            )
            if self.commanded is not None:
                self._pose("ghost", self.commanded)
            for h in self._handles["ghost"].values():
                h.visible = show

    def set_plan(
        self,
        target_mm: Sequence[float] | None,
        entry_mm: Sequence[float] | None = None,
        line_mm: tuple[PointMm, PointMm] | None = None,
        depth_mm: float | None = None,
        workspace_mm: np.ndarray | None = None,
    ) -> None:
        """Target, entry point, planned needle line (two points), depth and the reachable
        region's outline at that depth ((k, 3) mm, closed); None clears."""
        with self._lock:
            self._plan = {
                "target": target_mm,
                "entry": entry_mm,
                "line": line_mm,
                "depth": depth_mm,
                "workspace": None if workspace_mm is None else len(workspace_mm),
            }
            if self._server is None:
                return
            scene = self._server.scene
            # The old plan's nodes go first: a new plan may lack some (no entry point).
            for h in self._handles.pop("plan", {}).values():
                with contextlib.suppress(Exception):
                    h.remove()
            self._handles["plan"] = {}
            if target_mm is None:
                return
            hs: dict[str, Any] = {}
            t = np.asarray(target_mm, dtype=float) * 1e-3
            hs["target"] = scene.add_icosphere(
                "/plan/target", radius=0.002, color=(255, 40, 40), position=t
            )
            if entry_mm is not None:
                e = np.asarray(entry_mm, dtype=float) * 1e-3
                hs["entry"] = scene.add_icosphere(
                    "/plan/entry", radius=0.002, color=(40, 200, 255), position=e
                )
            if line_mm is not None:
                seg = np.asarray(line_mm, dtype=float).reshape(1, 2, 3) * 1e-3
                hs["line"] = scene.add_line_segments(
                    "/plan/line", seg, colors=(255, 160, 0), thickness=0.0008
                )
            if entry_mm is not None and line_mm is not None:
                # The stretch a manual insertion may use: entry to max_insertion_mm deep.
                e = np.asarray(entry_mm, dtype=float)
                u = np.asarray(line_mm[1], dtype=float) - np.asarray(line_mm[0], dtype=float)
                u /= np.linalg.norm(u)
                if u[2] > 0:
                    u = -u
                end = e + u * self.cfg.max_insertion_mm
                seg = np.stack([e, end]).reshape(1, 2, 3) * 1e-3
                hs["insertion"] = scene.add_line_segments(
                    "/plan/insertion_range", seg, colors=(120, 120, 255), thickness=0.0016
                )
            if depth_mm is not None:
                hs["depth"] = scene.add_label("/plan/depth", f"depth {depth_mm:.1f} mm", position=t)
            if workspace_mm is not None and len(workspace_mm) >= 3:
                pts = np.asarray(workspace_mm, dtype=float) * 1e-3
                segs = np.stack([pts, np.roll(pts, -1, axis=0)], axis=1)
                hs["workspace"] = scene.add_line_segments(
                    "/plan/workspace", segs, colors=(90, 200, 90), thickness=0.0006
                )
            self._handles["plan"] = hs

    def set_camera(
        self,
        r_robot_camera: np.ndarray,
        t_robot_camera_m: np.ndarray,
        fov_rad: float,
        aspect: float,
    ) -> None:
        """The camera's frustum at its pose in the robot frame (camera z = optical axis).

        A pose within ``CAMERA_DEADBAND_M`` / ``CAMERA_DEADBAND_RAD`` of the one shown is
        not drawn: the camera is fixed to the bed, so that much change is the markers'
        noise (the frustum visibly trembled at 10 updates a second); a bumped camera moves
        it by far more and is drawn at once."""
        r_new, t_new = np.asarray(r_robot_camera), np.asarray(t_robot_camera_m)
        with self._lock:
            if self.camera_pose is not None:
                r_shown, t_shown = self.camera_pose
                turned_rad = float(np.linalg.norm(pin.log3(r_shown.T @ r_new)))
                moved_m = float(np.linalg.norm(t_new - t_shown))
                if moved_m < CAMERA_DEADBAND_M and turned_rad < CAMERA_DEADBAND_RAD:
                    return
            self.camera_pose = (r_new, t_new)
            if self._server is None:
                return
            x, y, z, w = pin.Quaternion(np.asarray(r_robot_camera)).coeffs()
            position = tuple(float(v) for v in t_robot_camera_m)
            handle = self._handles.setdefault("camera", {}).get("frustum")
            if handle is None:
                self._handles["camera"]["frustum"] = self._server.scene.add_camera_frustum(
                    "/camera",
                    fov=fov_rad,
                    aspect=aspect,
                    scale=0.05,
                    color=(90, 90, 90),
                    wxyz=(w, x, y, z),
                    position=position,
                )
            else:  # moved, not rebuilt: 10 updates a second
                handle.wxyz = (w, x, y, z)
                handle.position = position

    def set_needle(self, line_mm: tuple[PointMm, PointMm] | None) -> None:
        """The needle as inserted, hub (top guide) to tip (mm); None: no needle in."""
        with self._lock:
            self.needle = None if line_mm is None else (list(line_mm[0]), list(line_mm[1]))
            if self._server is None:
                return
            old = self._handles.pop("needle", {}).get("line")
            if old is not None:
                old.remove()
            self._handles["needle"] = {}
            if line_mm is not None:
                seg = np.asarray(line_mm, dtype=float).reshape(1, 2, 3) * 1e-3
                self._handles["needle"]["line"] = self._server.scene.add_line_segments(
                    "/needle", seg, colors=(230, 230, 230), thickness=0.0012
                )

    @property
    def plan(self) -> dict[str, Any]:
        with self._lock:
            return dict(self._plan)
