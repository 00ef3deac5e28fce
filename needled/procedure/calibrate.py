"""Vision-guided zeroing: where is each joint's zero in motor steps?

The motors have no encoder; the MCU counts steps from wherever the robot powered up. For
each group of joints, in the configured order (by default the thesis's: rotation; top side
with middle; bottom side), calibration:

0. first squares each coupled pair: two motors on one valve pair power up a few steps
   apart and skew their carriage (a fixed ~1 mm on the camera's reading of the joint), so
   the pair is driven past its travel into the nearer end stop, where each motor stops on
   its own, and back by the travel's end to near its zero (``square_overdrive_steps``);
   on that leg back every other joint makes its first approach too, so each group
   begins near its zero;
1. reads the joint from the camera and steps towards its zero, coarsely, until within
   1.5 steps (a reading after a step is a fine one: where it lands close enough, it is
   step 2's);
2. estimates the zero count ``z`` (fractional: the rack's teeth need not sit on the joint's
   zero) from the mean of up to ``fine_frames`` frames (fewer once its standard error is
   within ``zero_precision_steps``): ``z = s - sign * q / step``;
3. verifies it by a known move ``+k`` steps and back, re-estimating ``z`` each time; the
   estimates must agree within ``verify_tolerance_steps`` (a lost step, a wrong step size or
   a wrong marker shows up here), and their mean is the result;
4. finally sets the firmware zero on the nearest whole step, keeping the fraction in the
   host's step model.

Each joint's zero comes with its standard error (from the camera's frame-to-frame spread)
in mm or degrees. Anything unexpected raises ``CalibrationError`` with the reason; the
caller leaves the robot holding where it is.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass

from needled.kinematics.steps import StepModel
from needled.motion.controller import MotionController
from needled.procedure.observe import Averaged, JointObserver, MeasurementError
from needled.procedure.settings import ProcedureConfig

# A joint read within this of its zero needs no further approach step (steps 1 and 2 of the
# module's note; squaring's leg back moves a joint that is further off).
APPROACH_WITHIN_STEPS = 1.5


class CalibrationError(Exception):
    """Calibration could not finish; ``str()`` says which joint and why."""


class _VerificationFailed(Exception):
    """The zero estimates of one group disagreed: retried, then a CalibrationError."""


@dataclass(frozen=True)
class JointZero:
    joint: str
    channel: int
    zero_steps: float  # in the MCU's counts before the zero was set
    std_error_steps: float
    estimates_steps: tuple[float, ...]
    unit: str  # "mm" or "deg"
    std_error: float  # in ``unit``

    def as_dict(self) -> dict[str, object]:
        return {
            "joint": self.joint,
            "channel": self.channel,
            "zero_steps": round(self.zero_steps, 4),
            "std_error_steps": round(self.std_error_steps, 4),
            "estimates_steps": [round(e, 4) for e in self.estimates_steps],
            f"std_error_{self.unit}": round(self.std_error, 4),
        }


@dataclass(frozen=True)
class CalibrationResult:
    zeros: dict[str, JointZero]
    # The MCU count declared at the end, per channel, and the fractional zero that stays
    # in the host's step model (joint = sign * (count - zero) * step).
    declared_steps: dict[int, int]
    zero_offsets_steps: dict[int, float]
    duration_s: float
    # The least time the travel this calibration needed could take: per channel, squaring's
    # legs to the end stop and back, the approach from there (or from power-up) to the zero
    # and the verify move's round trip, at the move rate, every channel at once (the
    # longest one's).
    travel_bound_s: float = float("nan")

    def as_dict(self) -> dict[str, object]:
        return {
            "joints": [z.as_dict() for z in self.zeros.values()],
            "declared_steps": {str(c): s for c, s in self.declared_steps.items()},
            "zero_offsets_steps": {str(c): round(z, 4) for c, z in self.zero_offsets_steps.items()},
            "duration_s": round(self.duration_s, 2),
            "travel_bound_s": round(self.travel_bound_s, 2),
        }


class Calibrator:
    def __init__(
        self,
        controller: MotionController,
        observer: JointObserver,
        steps: StepModel,
        cfg: ProcedureConfig,
        revolute: frozenset[str],
        stage: Callable[[str], None] = lambda _: None,
    ) -> None:
        """``stage`` hears each stage begin, in words (the clinician's progress)."""
        self._revolute = revolute  # joints whose errors are reported in degrees
        self._stage = stage
        self._ctl = controller
        self._obs = observer
        self._steps = steps
        self._cfg = cfg
        self._channel: dict[str, int] = {}
        self._square_travel: dict[int, int] = {}  # steps, both legs, per channel
        # Joints squaring's leg back has moved towards their zeros: the reading it moved on,
        # and every joint it left near its zero (those, the pairs too).
        self._approached: dict[str, tuple[int, float]] = {}
        self._landed: set[str] = set()
        for joint, chans in steps.joint_channels.items():
            if len(chans) != 1:
                # A decoupled pair needs one marker per motor to be zeroed separately.
                raise CalibrationError(f"{joint}: calibrating a decoupled pair is not supported")
            self._channel[joint] = chans[0]
        order = [j for group in cfg.calibration_order for j in group]
        missing = set(self._channel) - set(order)
        unknown = set(order) - set(self._channel)
        if missing or unknown:
            raise CalibrationError(
                f"calibration_order must list the actuated joints: missing {sorted(missing)}, "
                f"unknown {sorted(unknown)}"
            )

    def _travel_steps(self, joint: str) -> int:
        lo, hi = self._steps.channel_limits_steps[self._channel[joint]]
        return hi - lo

    def _counts(self) -> dict[int, int]:
        rep = self._ctl.reported_steps
        if rep is None:
            raise CalibrationError("no state report from the MCU")
        return dict(rep)

    async def _zero_estimates(
        self, joints: list[str], frames: int
    ) -> dict[str, tuple[float, float]]:
        """Per joint: (zero count estimate, its standard error) at the current position. A
        fine reading ends once every estimate is within ``zero_precision_steps`` (after
        ``fine_min_frames``); a coarse one only steers, and takes its frames."""
        cfg = self._cfg

        def precise(seen: dict[str, Averaged]) -> bool:
            return all(
                seen[j].std_error / self._steps.channels[self._channel[j]].step
                <= cfg.zero_precision_steps
                for j in joints
            )

        readings = await self._obs.measure(
            joints,
            frames,
            cfg.measurement_timeout_s,
            answered=precise if frames == cfg.fine_frames else None,
            min_frames=cfg.fine_min_frames,
            max_sigma={
                j: cfg.zero_reading_max_sigma_steps * self._steps.channels[self._channel[j]].step
                for j in joints
            },
        )
        counts = self._counts()
        out = {}
        for j in joints:
            spec = self._steps.channels[self._channel[j]]
            r = readings[j]
            z = counts[spec.channel] - spec.sign * r.value / spec.step
            out[j] = (z, r.std_error / spec.step)
        return out

    async def _move(self, targets: dict[int, int]) -> None:
        await self._ctl.move_steps(targets, rate_hz=self._cfg.move_rate_hz)

    async def _group(self, joints: list[str]) -> dict[str, JointZero]:
        """Zero one group; a verification spoiled by a lost step is started over (the
        motors lose a step now and then: that is why the verification exists)."""
        for attempt in range(1, self._cfg.verify_attempts + 1):
            try:
                # Out the other way on each new attempt: a pose where a marker reads wrong
                # (partly hidden) spoils one side only; a lost step or a wrong step size
                # spoils both.
                return await self._group_once(joints, 1 if attempt % 2 else -1)
            except _VerificationFailed as exc:
                if attempt == self._cfg.verify_attempts:
                    raise CalibrationError(f"{exc} ({attempt} attempts)") from None
        raise AssertionError("unreachable")

    async def _group_once(self, joints: list[str], direction: int) -> dict[str, JointZero]:
        cfg = self._cfg
        implausible: list[str] = []
        # (count, seen steps) per joint, from the reading before the last approach
        before = {j: self._approached.pop(j) for j in joints if j in self._approached}
        # Where squaring's leg back brought every joint of the group near its zero, the
        # first reading is a landing's (see below).
        frames = cfg.fine_frames if self._landed.issuperset(joints) else cfg.coarse_frames
        self._landed.difference_update(joints)
        for _ in range(cfg.max_coarse_iterations):
            est = await self._zero_estimates(joints, frames)
            counts = self._counts()
            implausible = self._implausible(est, counts)
            if implausible:
                continue  # a misread marker: measure again, never move on it
            now = {
                j: (counts[self._channel[j]], counts[self._channel[j]] - z)
                for j, (z, _) in est.items()
            }
            self._check_seen_move(before, now)
            before = now
            far = {
                self._channel[j]: round(z)
                for j, (z, _) in est.items()
                if abs(counts[self._channel[j]] - z) > APPROACH_WITHIN_STEPS
            }
            if not far:
                break
            await self._move(far)
            # An approach lands within reach of the zero: read the landing with the fine
            # count, so that reading is the verification's first round, not a coarse check
            # followed by a fine reading of the same pose (~0.5 s a group).
            frames = cfg.fine_frames
        else:
            why = "; ".join(implausible) or "steps lost or marker misread"
            raise CalibrationError(
                f"{', '.join(joints)}: still more than {APPROACH_WITHIN_STEPS} steps from zero "
                f"after {cfg.max_coarse_iterations} approaches ({why})"
            )
        k = direction * cfg.verify_offset_steps
        home = {self._channel[j]: self._counts()[self._channel[j]] for j in joints}
        landed = frames == cfg.fine_frames  # the last reading, at home, was a fine one
        rounds = [est if landed else await self._zero_estimates(joints, cfg.fine_frames)]
        await self._move({c: s + k for c, s in home.items()})
        rounds.append(await self._zero_estimates(joints, cfg.fine_frames))
        await self._move(home)
        rounds.append(await self._zero_estimates(joints, cfg.fine_frames))
        zeros = {}
        for j in joints:
            values = [r[j][0] for r in rounds]
            if max(values) - min(values) > cfg.verify_tolerance_steps:
                raise _VerificationFailed(
                    f"{j}: zero estimates {', '.join(f'{v:.2f}' for v in values)} steps "
                    f"disagree by more than {cfg.verify_tolerance_steps} after moving "
                    f"{k:+d} steps and back (lost steps or a wrong step size)"
                )
            sem = math.sqrt(sum(r[j][1] ** 2 for r in rounds)) / len(rounds)
            spec = self._steps.channels[self._channel[j]]
            unit, scale = (
                ("deg", math.degrees(spec.step)) if j in self._revolute else ("mm", spec.step * 1e3)
            )
            zeros[j] = JointZero(
                j, spec.channel, sum(values) / len(values), sem, tuple(values), unit, sem * scale
            )
        return zeros

    def _implausible(
        self, est: dict[str, tuple[float, float]], counts: dict[int, int]
    ) -> list[str]:
        """Readings no robot can give. The zero lies within one full travel of wherever the
        joint is now, and reaching it must stay inside the window the MCU allows before
        calibration (one full travel either side of power-up)."""
        out = []
        for j, (z, _) in est.items():
            c = self._channel[j]
            travel = self._travel_steps(j)
            if abs(z - counts[c]) > travel or abs(z) > travel:
                out.append(f"{j} reads {counts[c] - z:+.1f} steps from zero at count {counts[c]}")
        return out

    def _check_seen_move(
        self, before: dict[str, tuple[int, float]], now: dict[str, tuple[int, float]]
    ) -> None:
        """The camera must see each joint move as far as it was stepped. A few lost steps
        are normal; a joint that does not follow (its marker taken for another, a stalled
        motor) must not be driven on towards its end stop."""
        for j, (count, seen) in now.items():
            if j not in before:
                continue  # its first reading, or its last move ended in a stop
            commanded = count - before[j][0]
            observed = seen - before[j][1]
            if abs(observed - commanded) > max(3.0, 0.25 * abs(commanded)):
                raise CalibrationError(
                    f"{j}: stepped {commanded:+d} steps but the camera saw it move "
                    f"{observed:+.1f}: a marker mistaken for another, or the motor stalled; "
                    "calibration stopped with the robot holding"
                )

    async def _unread(self, joints: list[str]) -> list[str]:
        """The joints of ``joints`` the camera does not read here: all of them in one frame
        first (at rest, so no settling: the usual answer costs a frame), then one by one."""
        timeout_s = self._cfg.find_marker_timeout_s
        try:
            await self._obs.measure(joints, 1, timeout_s, settle_s=0.0)
            return []
        except MeasurementError:
            if len(joints) == 1:
                return list(joints)
        out = []
        for j in joints:
            try:
                await self._obs.measure([j], 1, timeout_s, settle_s=0.0)
            except MeasurementError:
                out.append(j)
        return out

    async def _bring_into_view(self) -> None:
        """Start where the camera reads every joint. A STOP or a fault may leave the robot
        where something hides a marker; every reading would time out there. Each unread
        joint is stepped towards count 0 (where it powered up, or its zero), then as far the
        other way, one step further out each try; a joint read stays where it was found. A camera
        that reads no joint at all is covered or looks elsewhere: nothing is moved then."""
        cfg = self._cfg
        unread = await self._unread(list(self._channel))
        if not unread:
            return
        if len(unread) == len(self._channel) or cfg.find_marker_tries == 0:
            raise CalibrationError(
                f"the camera does not read {', '.join(unread)} here (a marker hidden, or the "
                "camera covered or looking elsewhere); nothing moved"
            )
        self._stage(f"looking for {', '.join(unread)}: the camera does not read it here")
        start = self._counts()
        moved: set[int] = set()
        reach = 0
        for k in range(1, cfg.find_marker_tries + 1):
            reach = (k + 1) // 2 * cfg.find_marker_step_steps
            targets = {}
            for j in unread:
                c = self._channel[j]
                # Count 0: where it powered up, or the joint's zero once calibrated.
                towards = -1 if start[c] > 0 else 1
                targets[c] = start[c] + (towards if k % 2 else -towards) * reach
            await self._move(targets)
            moved |= set(targets)
            unread = await self._unread(unread)
            if not unread:
                return
        # Every channel moved is off where it began: the last try left it out by ``reach``.
        await self._move({c: start[c] for c in moved})
        raise CalibrationError(
            f"the camera did not read {', '.join(unread)} here nor up to {reach} steps either "
            "way (a marker hidden); calibration stopped with the robot back where it began"
        )

    async def _square(self) -> None:
        """Drive every coupled pair into its nearer end stop and back to near its zero (see
        the module's docstring). Where the stop is comes from the camera's reading of the
        joint against the configured travel, so the overdrive also covers the reading's
        error."""
        over = self._cfg.square_overdrive_steps
        pairs = [j for j, c in self._channel.items() if len(self._steps.channels[c].motors) > 1]
        if over <= 0 or not pairs:
            return
        self._stage(f"squaring {', '.join(pairs)} in their end stops")
        # A calibrated robot (calibrated again) has the travel as its limits: the stops lie
        # beyond them, and once there the counts no longer say where the motors are.
        await self._ctl.release_limits()
        singles = [j for j in self._channel if j not in pairs]
        est = await self._zero_estimates(pairs + singles, self._cfg.coarse_frames)
        counts = self._counts()
        implausible = self._implausible({j: est[j] for j in pairs}, counts)
        if implausible:
            raise CalibrationError("cannot square the coupled pairs: " + "; ".join(implausible))
        out: dict[int, int] = {}
        back: dict[int, int] = {}
        for j in pairs:
            z, c = est[j][0], self._channel[j]
            zero = self._steps.channels[c].zero_offset_steps
            lo, hi = (n - zero for n in self._steps.channel_limits_steps[c])
            seen = counts[c] - z  # steps from the joint's zero, in count direction
            up, down = hi - seen, seen - lo
            out[c] = counts[c] + round(up + over if up <= down else -(down + over))
            # Back from the stop by the travel's end: near the zero (the stop lies a little
            # beyond that end), so the pair's own approach is a step or two, not a second
            # trip from where it powered up; both pairs approach at once this way, where
            # their groups would approach one after the other.
            back[c] = out[c] - round(hi if up <= down else lo)
            self._square_travel[c] = abs(out[c] - counts[c]) + abs(back[c] - out[c])
        # The other joints make their first approach on that leg (no stop: the camera's
        # check that each followed its steps is its group's first reading); a reading no
        # robot gives moves nothing here, its group reads it again.
        self._landed = set(pairs)
        for j in singles:
            z, c = est[j][0], self._channel[j]
            if self._implausible({j: est[j]}, counts):
                continue
            self._landed.add(j)
            if abs(counts[c] - z) > APPROACH_WITHIN_STEPS:
                back[c] = round(z)
                self._square_travel[c] = abs(back[c] - counts[c])
                self._approached[j] = (counts[c], counts[c] - z)
        # A joint read here that the legs would leave where it is goes a step out and back
        # with them. A motor powered up two phases off its valves (a T-26 then stays where
        # it is) takes its first step the wrong way: 2 steps off its count. Here that costs
        # nothing; in the group's verification it spoiled the rounds, and the group started
        # over (~2 s). One read implausibly is not moved at all.
        for j in singles:
            c = self._channel[j]
            if c not in back and j in self._landed:
                out[c], back[c] = counts[c] + 1, counts[c]
                self._square_travel[c] = 2
        await self._move(out)
        await self._move(back)

    async def run(self, clock_s: float) -> CalibrationResult:
        """Zero every group in order; ``clock_s`` is the loop time at the start."""
        await self._bring_into_view()
        self._square_travel, self._approached, self._landed = {}, {}, set()
        await self._square()
        squared = self._counts()  # the approach starts here (a stop's lost steps are in it)
        zeros: dict[str, JointZero] = {}
        order = self._cfg.calibration_order
        for k, group in enumerate(order, start=1):
            self._stage(f"zeroing {', '.join(group)} (group {k} of {len(order)})")
            zeros.update(await self._group(list(group)))
        counts = self._counts()
        declared: dict[int, int] = {}
        offsets: dict[int, float] = {}
        for j, z in zeros.items():
            c = self._channel[j]
            # Declare the current position as the whole count nearest to "current - zero";
            # the remaining fraction of a step is the zero the host keeps.
            declared[c] = round(counts[c] - z.zero_steps)
            offsets[c] = declared[c] - (counts[c] - z.zero_steps)
        # The controller takes the calibrated zeros only with its SET_ZEROs, under its latch:
        # a calibration stopped here changes neither.
        await self._ctl.declare_position(declared, self._steps.calibrated(offsets))
        travel = {
            c: self._square_travel.get(c, 0)
            + abs(round(zeros[j].zero_steps) - squared[c])
            + 2 * self._cfg.verify_offset_steps
            for j, c in self._channel.items()
        }
        return CalibrationResult(
            zeros,
            declared,
            offsets,
            asyncio.get_running_loop().time() - clock_s,
            max(travel.values(), default=0) / self._cfg.move_rate_hz,
        )
