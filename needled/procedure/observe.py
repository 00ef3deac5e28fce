"""Averaged camera measurements of joints, for calibration and positioning checks.

The camera publishes one ``JointMeasurement`` per frame on ``vision.joints``. A decision to
move a robot should not rest on one noisy frame, so callers ask for the mean over ``frames``
fresh frames: frames captured after the request (after the motors stopped), with the joint
seen as valid in each.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import statistics
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from needled.events import EventBus
from needled.vision.pipeline import VISION_JOINTS, JointMeasurement


class MeasurementError(Exception):
    """The camera could not measure what was asked (markers hidden, camera stalled)."""


@dataclass(frozen=True)
class Averaged:
    """Mean of one joint over ``frames`` frames (m or rad) and its standard error."""

    joint: str
    value: float
    std_error: float
    spread: float  # standard deviation of the single frames kept
    frames: int  # frames averaged
    rejected: int = 0  # outlying frames left out
    # How far the reading may be off the counts here (1 sigma, m or rad): a bias that
    # averaging frames does not remove (the markers' places as the model knows them, after
    # identification the fit's residual: ``JointReading.drift_sigma``).
    model_sigma: float = 0.0


class JointObserver:
    def __init__(self, bus: EventBus) -> None:
        self._bus = bus
        # Measurements in progress (what the stop benchmark calls "the camera is read").
        self.measuring = 0

    async def measure(
        self,
        joints: Sequence[str],
        frames: int,
        timeout_s: float,
        settle_s: float = 0.1,
        *,
        answered: Callable[[dict[str, Averaged]], bool] | None = None,
        min_frames: int | None = None,
        near: Mapping[str, tuple[float, float]] | None = None,
        max_sigma: Mapping[str, float] | None = None,
    ) -> dict[str, Averaged]:
        """Mean of each joint over ``frames`` valid frames captured ``settle_s`` from now.

        With ``answered``, a sequential reading: from ``min_frames`` frames on, the running
        means are handed to ``answered`` after each frame, and the reading ends as soon as
        it says they answer the caller's question (a verdict, a precision): frames beyond
        that only cost the clinician time. ``frames`` stays the most it takes, and each
        result's ``frames + rejected`` says how many it took.

        ``near``: per joint, where it is known to lie (value, window: the MCU's counts and
        the steps a move could have lost); a reading that two values fit is taken at the
        one of them there (``JointReading.near``).

        ``max_sigma``: per joint, the most model sigma (``JointReading.check_sigma``) a frame
        may carry and count: a joint left a lone oblique pair while a marker hides reads a
        few mm off its usual pairs, and a mean over both kinds is neither."""
        loop = asyncio.get_running_loop()
        first_look = frames if answered is None else max(1, min(min_frames or frames, frames))
        start_s = loop.time() + settle_s
        sub = self._bus.subscribe(VISION_JOINTS.name, maxsize=frames * 4 + 16)
        samples: dict[str, list[float]] = {j: [] for j in joints}
        sigmas: dict[str, list[float]] = {j: [] for j in joints}
        missing: dict[str, int] = dict.fromkeys(joints, 0)
        uncertain: dict[str, int] = dict.fromkeys(joints, 0)
        hidden: tuple[str, ...] = ()
        self.measuring += 1
        try:
            async with asyncio.timeout(timeout_s):
                while min(len(v) for v in samples.values()) < frames:
                    event = await sub.get()
                    m: JointMeasurement = event.payload
                    if m.capture_s < start_s:
                        continue  # exposed before the robot settled
                    hidden = m.markers_hidden
                    for j in joints:
                        r = m.reading(j)
                        if r is not None and r.branches and near and j in near:
                            r = r.near(*near[j])
                        # Only frames that saw the markers: a coasting track repeats
                        # its prediction, which cannot show a step lost meanwhile.
                        if r is None or not r.measured:
                            missing[j] += 1
                        elif max_sigma and r.check_sigma > max_sigma.get(j, math.inf):
                            uncertain[j] += 1
                            missing[j] += 1
                        elif len(samples[j]) < frames:
                            samples[j].append(r.q)
                            sigmas[j].append(r.check_sigma)
                    taken = min(len(v) for v in samples.values())
                    if answered is not None and first_look <= taken < frames:
                        means = _averages(samples, sigmas)
                        # Frames dropped as outliers leave a reading less sure than its
                        # spread says: it goes on until the minimum is kept, not taken.
                        kept = min(a.frames for a in means.values())
                        if kept >= first_look and answered(means):
                            break
        except TimeoutError:
            short = sorted(j for j, v in samples.items() if len(v) < frames)
            seen_none = f"; markers not seen: {', '.join(hidden)}" if hidden else ""
            vague = max(uncertain[j] for j in short)
            too_uncertain = f", {vague} of them too uncertain" if vague else ""
            raise MeasurementError(
                f"camera did not measure {', '.join(short)} in {timeout_s:.1f} s "
                f"(missing in {max(missing[j] for j in short)} frames{too_uncertain}"
                f"{seen_none})"
            ) from None
        finally:
            self.measuring -= 1
            sub.close()
        return _averages(samples, sigmas)

    async def measure_points(
        self, frames: int, timeout_s: float, settle_s: float = 0.3
    ) -> tuple[dict[str, tuple[float, float, float]], dict[str, float]]:
        """Each marker's camera-frame centre (mm), the per-axis median over ``frames`` frames
        captured ``settle_s`` from now in which it was seen (not predicted), and each joint's
        median reading over the same frames; markers or joints seen in fewer than half of
        them are left out."""
        loop = asyncio.get_running_loop()
        start_s = loop.time() + settle_s
        sub = self._bus.subscribe(VISION_JOINTS.name, maxsize=frames * 4 + 16)
        seen: dict[str, list[tuple[float, float, float]]] = {}
        readings: dict[str, list[float]] = {}
        taken = 0
        self.measuring += 1
        try:
            async with asyncio.timeout(timeout_s):
                while taken < frames:
                    m: JointMeasurement = (await sub.get()).payload
                    if m.capture_s < start_s:
                        continue
                    taken += 1
                    hidden = set(m.markers_hidden)
                    for name, x, y, z in m.marker_points_mm:
                        if name not in hidden:
                            seen.setdefault(name, []).append((x, y, z))
                    for r in m.joints:
                        if r.measured:
                            readings.setdefault(r.joint, []).append(r.q)
        except TimeoutError:
            raise MeasurementError(
                f"camera gave {taken} of {frames} frames in {timeout_s:.1f} s"
            ) from None
        finally:
            self.measuring -= 1
            sub.close()
        out = {}
        for name, pts in seen.items():
            if len(pts) * 2 >= frames:
                xs, ys, zs = zip(*pts, strict=True)
                out[name] = (statistics.median(xs), statistics.median(ys), statistics.median(zs))
        joints = {j: statistics.median(v) for j, v in readings.items() if len(v) * 2 >= frames}
        return out, joints


def _averages(
    samples: dict[str, list[float]], sigmas: dict[str, list[float]]
) -> dict[str, Averaged]:
    """Each joint's robust mean over its frames so far."""
    return {
        j: dataclasses.replace(_robust_mean(j, values), model_sigma=statistics.median(sigmas[j]))
        for j, values in samples.items()
    }


def _robust_mean(joint: str, values: list[float]) -> Averaged:
    """Mean of the frames after dropping outliers (beyond 5 robust sigmas of the median):
    one frame with a half-hidden marker must not move a calibration zero."""
    med = statistics.median(values)
    mad_sigma = 1.4826 * statistics.median(abs(v - med) for v in values)
    kept = [v for v in values if abs(v - med) <= 5.0 * mad_sigma] if mad_sigma > 0 else values
    n = len(kept)
    mean = sum(kept) / n
    spread = math.sqrt(sum((v - mean) ** 2 for v in kept) / max(n - 1, 1))
    return Averaged(joint, mean, spread / math.sqrt(n), spread, n, len(values) - n)
