"""Telling a folded reading's two values apart by the markers of the other joints.

A joint read from one folded pair alone (Joint_3_1 with Ref_2 hidden: its pair to the
Joint_1_1 marker) has two values that fit wherever the joint lies within the fold's mirror
of its travel (``JointReading.branches``). The joint's tables hold every other joint at
zero, so they can use only pairs that depend on this joint alone; but in a frame where the
other joints are measured, a pair from this joint's marker to theirs (to Ref_1, Joint_0,
Ref_0, Joint_1_2) has a model distance at each branch, the others at their readings. The
branch these pairs fit best, by ``CROSS_BRANCH_CHI2`` over every other, each of its pairs
fitting, is the reading, refined by them (they are not folded: 0.3-0.9 mm per mm), its sigma
carrying the other joints' own. Seen on seed 2002's robot (diag, the URDF's markers): 2 mm off the
fold the right branch left 0.15-1.7 mm residuals on its four cross pairs, the mirror
2.6-3.8 mm on three of them; that pose was a positioning FAULT ("camera did not measure
Joint_3_1 in 3.0 s"). On 20 as-built robots (seeds 0-19, 25 poses each, the slider within
the mirror band, skews to 8 mrad, 0.1 mm camera noise) read with the URDF's markers: 345 of
500 resolved, none on the wrong branch, error p50 0.55 mm, max 1.86, where the same poses
with Ref_2 seen read p50 0.51, max 2.52. Their sigma is optimistic by about 1.5x (error over
sigma p50 1.06, p95 2.41; seen, 0.64 and 1.89): a skewed carriage moves these pairs, not the
slider's own, and no model has the skew.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from needled.vision.markers import MarkerModel

if TYPE_CHECKING:
    from needled.vision.measure import JointReading

# A branch is taken where every other branch's chi-square over the cross pairs exceeds its
# own by this much (5 sigma): a mirror 3 mm off misses by ~10 sigma of a hand-placed pair.
CROSS_BRANCH_CHI2 = 25.0
# Finite-difference step for the cross pairs' slopes (m or rad: 0.01 mm, 0.6 mdeg).
_H = 1e-5

#: (a, b) -> (measured distance mm, its variance mm^2), scaled as the joint's own pairs.
Measured = Callable[[str, str], tuple[float, float]]


class CrossPairs:
    """For each joint, the marker pairs that depend on it and on other measured joints."""

    def __init__(
        self,
        markers: MarkerModel,
        dependence: Mapping[tuple[str, str], set[str]],
        own_pairs: Mapping[str, list[tuple[str, str]]],
        assumed: Mapping[str, set[str]],
    ) -> None:
        """``own_pairs``: each joint's table pairs (left out here); ``assumed``: the joints
        its tables already hold at zero besides it (a passive tilt): no cross pair needs a
        joint beyond those and the measured ones."""
        self._markers = markers.copy()  # its own scratch data: it runs on the vision thread
        moved = _moved_by(markers)
        # A joint read through a marker this joint moves (the needle hub's, against the
        # Joint_3_1 marker) cannot vouch for this joint's value.
        self._pairs: dict[str, list[tuple[str, str, frozenset[str]]]] = {}
        for joint, own in own_pairs.items():
            through = {
                j
                for j, pairs in own_pairs.items()
                if j != joint and any(a in moved[joint] or b in moved[joint] for a, b in pairs)
            }
            self._pairs[joint] = [
                (a, b, frozenset(js - {joint} - assumed.get(joint, set())))
                for (a, b), js in dependence.items()
                if joint in js
                and len(js) > 1
                and (a, b) not in own
                and (b, a) not in own
                and not js & through
            ]

    def resolve(
        self,
        reading: JointReading,
        measured: Mapping[str, tuple[float, float]],
        seen: frozenset[str],
        geometry: Measured,
        model_var: Callable[[str, str], float],
        fits: Callable[[float, float], bool],
    ) -> JointReading | None:
        """``reading`` (with branches) at the branch the cross pairs single out, refined by
        them, or None: no cross pair seen with its joints measured, or no clear branch.
        ``measured``: the other joints measured this frame (value, sigma); ``seen``: markers
        seen, not predicted."""
        joint = reading.joint
        usable = [
            (a, b)
            for a, b, needs in self._pairs.get(joint, [])
            if a in seen and b in seen and needs <= measured.keys()
        ]
        if not usable or not reading.branches:
            return None
        values = {j: v for j, (v, _) in measured.items()}
        dist = [(*geometry(a, b), model_var(a, b)) for a, b in usable]
        d = np.array([m for m, _, _ in dist])
        var = np.array([v + model for _, v, model in dist])
        scores: list[tuple[float, bool, float]] = []
        for q in reading.branches:
            r = d - self._distances(usable, {**values, joint: q})
            ok = all(fits(float(x), float(v)) for x, v in zip(r, var, strict=True))
            scores.append((float(np.sum(r * r / var)), ok, q))
        best = min(scores)
        if not best[1] or any(s[0] < best[0] + CROSS_BRANCH_CHI2 for s in scores if s is not best):
            return None
        q, sigma = self._refined(joint, best[2], usable, d, var, measured)
        # The folded pair's own reading, independent but for the joint's marker: weighed in.
        w_own, w_cross = 1.0 / reading.q_sigma**2, 1.0 / sigma**2
        q = (w_own * best[2] + w_cross * q) / (w_own + w_cross)
        sigma = 1.0 / math.sqrt(w_own + w_cross)
        r = d - self._distances(usable, {**values, joint: q})
        if not all(fits(float(x), float(v)) for x, v in zip(r, var, strict=True)):
            return None
        drift = min(reading.drift_sigma, sigma) if math.isfinite(reading.drift_sigma) else math.nan
        return dataclasses.replace(
            reading,
            q=q,
            q_sigma=sigma,
            valid=True,
            branches=(),
            drift_sigma=drift,
            pairs_used=reading.pairs_used + len(usable),
        )

    def _distances(self, pairs: list[tuple[str, str]], joints: Mapping[str, float]) -> NDArray:
        c = self._markers.centres_m(joints)
        return np.array([np.linalg.norm(c[a] - c[b]) * 1000.0 for a, b in pairs])

    def _refined(
        self,
        joint: str,
        q0: float,
        pairs: list[tuple[str, str]],
        d: NDArray,
        var: NDArray,
        measured: Mapping[str, tuple[float, float]],
    ) -> tuple[float, float]:
        """The joint from the cross pairs alone (two Gauss-Newton steps from the chosen
        branch) and its sigma, the other joints' own sigmas carried through: their errors
        move every cross pair at once, so they do not average out over the pairs."""
        values = {j: v for j, (v, _) in measured.items()}
        w = 1.0 / var
        q = q0
        for _ in range(2):
            m0 = self._distances(pairs, {**values, joint: q})
            s = (self._distances(pairs, {**values, joint: q + _H}) - m0) / _H
            info = float(np.sum(w * s * s))
            if info <= 0.0:
                return q0, math.inf
            q += float(np.sum(w * s * (d - m0))) / info
        m0 = self._distances(pairs, {**values, joint: q})
        s = (self._distances(pairs, {**values, joint: q + _H}) - m0) / _H
        info = float(np.sum(w * s * s))
        if info <= 0.0:
            return q0, math.inf
        carried = 0.0
        for j, (v, sig) in measured.items():
            g = (self._distances(pairs, {**values, joint: q, j: v + _H}) - m0) / _H
            carried += (float(np.sum(w * s * g)) / info * sig) ** 2
        return q, math.sqrt(1.0 / info + carried)


def _moved_by(markers: MarkerModel) -> dict[str, set[str]]:
    """For each joint, the markers whose place changes when it alone moves."""
    out: dict[str, set[str]] = {}
    for j in markers.joint_names():
        lo, hi = markers.joint_range(j)
        c0 = markers.centres_m({j: lo + 0.3 * (hi - lo)})
        c1 = markers.centres_m({j: lo + 0.7 * (hi - lo)})
        out[j] = {n for n in c0 if float(np.linalg.norm(c1[n] - c0[n])) > 1e-9}
    return out
