"""The kinematics component for the daemon: robot model, solvers and step model in one place.

``__init__`` does no I/O; :meth:`start` loads the URDF and derives every constant. The
solvers own scratch buffers (``pin.Data``) and are not thread-safe, so every call runs on
this component's single worker thread: the event loop never blocks on a numerical solve
and two requests never share buffers. Inputs in mm (robot frame); joints in URDF units.
"""

from __future__ import annotations

import asyncio
import logging
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

from scipy.spatial import ConvexHull

from needled import realtime
from needled.kinematics.compensate import CompensatedPlanner
from needled.kinematics.geometry import UnsupportedGeometry
from needled.kinematics.identified import Identification, with_identified_steps
from needled.kinematics.ik import ClosedFormIK, IkResult, PointMm
from needled.kinematics.model import RobotModel, resolve_urdf
from needled.kinematics.numik import NumericalIK
from needled.kinematics.settings import KinematicsConfig
from needled.kinematics.stepplan import StepPlan, StepPlanner
from needled.kinematics.steps import StepModel
from needled.kinematics.targetonly import TargetOnlyPlanner
from needled.kinematics.workspace import sample_tips

log = logging.getLogger(__name__)

OUTLINE_SAMPLES = 3000  # ~50 ms a depth; the hull's edge to within a millimetre or so
T = TypeVar("T")
# The design's planner, or it corrected for an identified robot (same interface).
Planner = StepPlanner | CompensatedPlanner


class Kinematics:
    """Model + closed-form IK + target-only + step-aware planning + numerical fallback."""

    name = "kinematics"

    def __init__(self, cfg: KinematicsConfig, base_dir: Path | None = None) -> None:
        self.cfg = cfg
        self.base_dir = base_dir
        self._pool: ThreadPoolExecutor | None = None
        self.model: RobotModel | None = None
        self.ik: ClosedFormIK | None = None
        self.steps: StepModel | None = None
        self.planner: Planner | None = None
        self.numeric: NumericalIK | None = None
        self.closed_form_unsupported = ""
        self.identification: Identification | None = None
        self._outlines: dict[int, list[tuple[float, float]]] = {}

    async def start(self) -> None:
        self._pool = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="kinematics", initializer=realtime.control_thread
        )
        await self._run(self._build)

    async def stop(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    def health(self) -> dict[str, Any]:
        if self.model is None:
            return {"ok": False, "detail": "model not loaded"}
        # The file's name, not its path: /status is public, and a path tells a caller on
        # the network how the cart is laid out.
        return {"ok": True, "detail": self.model.urdf_path.name}

    def use_step_model(self, steps: StepModel) -> None:
        """Plan with ``steps`` from now on (calibration measured the zeros). A plan being
        computed keeps the model it started with."""
        if self.ik is None:
            raise RuntimeError("kinematics component not started")
        self.steps = steps
        self.planner = self._planner(self.ik, steps)

    def _planner(self, ik: ClosedFormIK, steps: StepModel) -> Planner:
        """The design's step planner, corrected for the identified origins when there are
        some (the closed form covers the design, not its turned joints)."""
        planner = StepPlanner(ik, steps, TargetOnlyPlanner(ik))
        model = self.model
        if model is None or not model.origin_rotations_rad:
            return planner
        return CompensatedPlanner(planner, model)

    def build(self) -> None:
        """Load the model now, in this thread (a process that plans nothing: the simulator)."""
        self._build()

    def _build(self) -> None:
        urdf = resolve_urdf(self.cfg, self.base_dir)
        model = RobotModel.load(urdf)
        motors_cfg = self.cfg
        if self.cfg.identification_path:
            # This robot as identified: its markers' places and its racks' pitch.
            path = Path(self.cfg.identification_path)
            if not path.is_absolute():
                path = (self.base_dir or Path.cwd()) / path
            if path.exists():
                ident = Identification.load(path, urdf)
                self.identification = ident
                model = model.identified(ident)
                motors_cfg = with_identified_steps(self.cfg, ident)
            else:
                # Not identified yet (identification writes this file): the URDF as given.
                log.warning("no identification yet", extra={"path": str(path)})
        steps = StepModel.from_config(motors_cfg, model)
        self.model, self.steps = model, steps
        self.numeric = NumericalIK(model, self.cfg)
        try:
            # The closed form on the design; the identified model corrects its plans.
            ik = ClosedFormIK(model.design, self.cfg)
        except UnsupportedGeometry as exc:
            # A design outside the closed form's family: only the numerical solver applies.
            self.closed_form_unsupported = str(exc)
            return
        self.ik = ik
        self.planner = self._planner(ik, steps)

    async def _run(self, fn: Any, *args: Any) -> Any:
        if self._pool is None:
            raise RuntimeError("kinematics component not started")
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)

    def _ready(self) -> Planner:
        if self.planner is None:
            if self.closed_form_unsupported:
                raise RuntimeError(
                    "no closed form for this URDF (" + self.closed_form_unsupported + "): "
                    "use solve_line_numeric"
                )
            raise RuntimeError("kinematics component not started")
        return self.planner

    async def plan_line(
        self, target_mm: PointMm, entry_mm: PointMm, current: dict[str, float] | None = None
    ) -> StepPlan:
        """Whole-step plan for the needle line entry → target."""
        return await self._run(self._ready().plan_line, target_mm, entry_mm, current)

    async def plan_target(
        self, target_mm: PointMm, current: dict[str, float] | None = None, rule: str | None = None
    ) -> StepPlan:
        """Whole-step plan for a target-only request (line chosen by ``rule``)."""
        return await self._run(self._ready().plan_target, target_mm, current, rule)

    async def workspace_outline_mm(self, depth_mm: float) -> list[tuple[float, float]]:
        """The reachable tips at ``depth_mm`` below the skin along the needle, as the convex
        hull of sampled ones (x, y in mm, robot frame; needled/kinematics/workspace.py).
        Depths are taken to the nearest 2 mm and kept: a picture, not a reachability test."""
        key = 2 * round(depth_mm / 2)
        if key not in self._outlines:
            self._outlines[key] = await self._run(self._outline, float(key))
        return self._outlines[key]

    def _outline(self, depth_mm: float) -> list[tuple[float, float]]:
        if self.ik is None:
            return []
        tips = sample_tips(self.ik, depth_mm, OUTLINE_SAMPLES)
        if len(tips) < 3:
            return []
        hull = ConvexHull(tips[:, :2])
        return [(float(tips[i, 0]), float(tips[i, 1])) for i in hull.vertices]

    async def solve_line_numeric(
        self, target_mm: PointMm, entry_mm: PointMm, current: dict[str, float] | None = None
    ) -> IkResult:
        """The generic numerical solver (designs without a closed form, cross-checks)."""
        if self.numeric is None:
            raise RuntimeError("kinematics component not started")
        return await self._run(self.numeric.solve_line, target_mm, entry_mm, current)
