"""Move to an approved plan under the camera's supervision.

The plan gives whole motor steps. After the move the camera says where each joint really
is; converted to motor counts with the calibrated zeros, any channel more than
``lost_step_tolerance_steps`` (``coupled_tolerance_steps`` for a coupled pair, whose two
motors may end up one step apart) away from the MCU's count has lost steps. The MCU is told the
true count of those channels and the move is repeated, up to ``max_corrections`` times;
POSITIONED is reached only when every channel is within tolerance.

The check is a sequential reading: it ends before ``fine_frames`` once, after
``fine_min_frames``, every channel's verdict (lost or not) lies more than
``clear_margin_sigmas`` of its reading's standard error from the tolerance, so that more
frames could turn it only through a reading that far off. A borderline channel still gets
every frame.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from needled.kinematics.stepplan import StepPlan
from needled.kinematics.steps import StepModel
from needled.motion.controller import MotionController
from needled.procedure.observe import Averaged, JointObserver
from needled.procedure.settings import ProcedureConfig

# How far (in its own sigmas) a camera reading may be from the MCU's count and still be the
# model's error, not a step lost: the positioning's tolerance and the following error's.
MODEL_SIGMAS = 2.5
# Steps a move may have lost (the window an ambiguous camera reading is resolved in: a
# folded marker pair's two fits, one near the MCU's count). A move at the safe rate loses
# one now and then; four in one move, on one channel, is beyond what the motors do.
NEAR_WINDOW_STEPS = 4.0


def lost_step_tolerance(
    cfg: ProcedureConfig, steps: StepModel, channel: int, model_sigma: float
) -> float:
    """The deviation (steps) beyond which a channel has lost steps. Lost steps are told from
    the camera's reading only beyond what the model's own error could explain: a robot whose
    markers are known to 0.4 mm (not identified) reads a joint up to a step or two off, and
    "correcting" that would move it off its target (``MODEL_SIGMAS`` of that error, else the
    configured tolerance). ``model_sigma`` is the reading's, in the joint's units; on an
    identified robot, with its markers known to the fit's residual (``drift_sigma``): with
    their placement standard errors it was 1.5-2.5 steps on channels 2 and 3, and a step lost
    on both motors of a pair went uncorrected, while the camera and the counts agreed to
    0.17 steps or better at all 14 targets (bench targets, seed 2000)."""
    spec = steps.channels[channel]
    base = cfg.coupled_tolerance_steps if len(spec.motors) > 1 else cfg.lost_step_tolerance_steps
    return max(base, MODEL_SIGMAS * model_sigma / spec.step)


class PositioningError(Exception):
    """The robot could not be brought to the plan within tolerance."""


@dataclass(frozen=True)
class PositionResult:
    commanded_steps: dict[int, int]
    # MCU count minus the count the camera sees, per channel, at the end (steps).
    final_deviation_steps: dict[int, float]
    measured_joints: dict[str, float]
    corrections: int  # lost steps corrected, summed over channels
    rounds: int
    # Target to the tip the needle would reach along the line the camera measured, at the
    # planned depth (mm); set by the caller, which knows the target.
    predicted_tip_error_mm: float | None = None
    # The channels moved alone first, to draw the guides off an electrode (each leg's
    # targets): what the clearance check's route needed (needled/procedure/clearance.py).
    legs: tuple[dict[int, int], ...] = ()
    # Frames each camera check took (a clear one ends at fine_min_frames), in order.
    check_frames: tuple[int, ...] = ()

    def as_dict(self) -> dict[str, object]:
        return {
            "predicted_tip_error_mm": None
            if self.predicted_tip_error_mm is None
            else round(self.predicted_tip_error_mm, 4),
            "commanded_steps": {str(c): s for c, s in self.commanded_steps.items()},
            "final_deviation_steps": {
                str(c): round(d, 3) for c, d in self.final_deviation_steps.items()
            },
            "measured_joints": {j: round(v, 7) for j, v in self.measured_joints.items()},
            "corrected_steps": self.corrections,
            "rounds": self.rounds,
            "legs": [{str(c): n for c, n in leg.items()} for leg in self.legs],
            "check_frames": list(self.check_frames),
        }


def camera_counts(steps: StepModel, joints: dict[str, float]) -> dict[int, float]:
    """Motor counts (fractional) of camera-measured joints under the calibrated zeros."""
    return {
        c: spec.to_steps_float(joints[spec.joint])
        for c, spec in steps.channels.items()
        if spec.joint in joints
    }


class Positioner:
    def __init__(
        self,
        controller: MotionController,
        observer: JointObserver,
        cfg: ProcedureConfig,
        stage: Callable[[str], None] = lambda _: None,
    ) -> None:
        """``stage`` hears each stage begin, in words (the clinician's progress)."""
        self._stage = stage
        self._ctl = controller
        self._obs = observer
        self._cfg = cfg

    def _verdicts(
        self, steps: StepModel, targets: dict[int, int], seen: dict[str, Averaged]
    ) -> dict[int, tuple[float, float, float]]:
        """Per channel, in steps: the MCU's count minus the camera's, the tolerance beyond
        which that is lost steps, and the camera reading's standard error."""
        cam = camera_counts(steps, {j: a.value for j, a in seen.items()})
        counts = self._ctl.reported_steps or {}
        out = {}
        for c in targets:
            spec = steps.channels[c]
            reading = seen[spec.joint]
            out[c] = (
                counts[c] - cam[c],
                lost_step_tolerance(self._cfg, steps, c, reading.model_sigma),
                reading.std_error / spec.step,
            )
        return out

    def _near(self, steps: StepModel) -> dict[str, tuple[float, float]]:
        """Where each joint is known to lie: at its MCU count, within the steps a move
        could have lost (``NEAR_WINDOW_STEPS``)."""
        counts = self._ctl.reported_steps or {}
        return {
            spec.joint: (float(spec.to_joint(counts[c])), NEAR_WINDOW_STEPS * spec.step)
            for c, spec in steps.channels.items()
            if c in counts
        }

    def _clear(self, steps: StepModel, targets: dict[int, int], seen: dict[str, Averaged]) -> bool:
        """Every channel's verdict lies beyond ``clear_margin_sigmas`` standard errors of its
        reading from its tolerance: the check has its answer."""
        margin = self._cfg.clear_margin_sigmas
        return all(
            abs(abs(d) - tol) > margin * sem
            for d, tol, sem in self._verdicts(steps, targets, seen).values()
        )

    async def run(self, plan: StepPlan, legs: Sequence[dict[int, int]] = ()) -> PositionResult:
        """Move to ``plan``: through ``legs`` first (channels moved alone, to draw the guides
        off the electrode they let go of: needled/procedure/clearance.py), then every
        channel at once, then the camera's check and any correction."""
        cfg = self._cfg
        targets = dict(plan.steps)
        corrected = 0
        check_frames: list[int] = []
        for leg in legs:
            self._stage("drawing the guides off the electrode they let go of")
            await self._ctl.move_steps(leg, rate_hz=cfg.move_rate_hz)
        for attempt in range(cfg.max_corrections + 1):
            self._stage(
                "moving to the plan"
                if attempt == 0
                else f"moving again after correcting lost steps ({attempt} of "
                f"at most {cfg.max_corrections})"
            )
            await self._ctl.move_steps(targets, rate_hz=cfg.move_rate_hz)
            self._stage("checking the position with the camera")
            steps = self._ctl.steps
            joints = list(steps.joint_channels)
            seen = await self._obs.measure(
                joints,
                cfg.fine_frames,
                cfg.measurement_timeout_s,
                answered=functools.partial(self._clear, steps, targets),
                min_frames=cfg.fine_min_frames,
                near=self._near(steps),
            )
            check_frames.append(max(a.frames + a.rejected for a in seen.values()))
            measured = {j: a.value for j, a in seen.items()}
            verdicts = self._verdicts(steps, targets, seen)
            deviation = {c: d for c, (d, _, _) in verdicts.items()}
            lost = {c: d for c, (d, tol, _) in verdicts.items() if abs(d) > tol}
            if not lost:
                return PositionResult(
                    targets,
                    deviation,
                    measured,
                    corrected,
                    attempt + 1,
                    legs=tuple(legs),
                    check_frames=tuple(check_frames),
                )
            if attempt == cfg.max_corrections:
                break
            # The motor is where the camera sees it: tell the MCU, then move again.
            cam = camera_counts(steps, measured)
            counts = self._ctl.reported_steps or {}
            truth = {c: round(cam[c]) for c in lost}
            corrected += sum(abs(counts[c] - truth[c]) for c in lost)
            await self._ctl.declare_position(truth)
        worst = max(lost, key=lambda c: abs(lost[c]))
        raise PositioningError(
            f"channel {worst} still {lost[worst]:+.2f} steps from the camera's reading after "
            f"{cfg.max_corrections} corrections"
        )
