"""The robot as identified (``needled identify``): what the camera showed of this assembled
robot that its URDF and motor config get wrong, as a versioned file tied to the URDF.

- each marker's offset from its URDF place, in its own frame (mm), with its standard error;
- each channel's step pitch as a fraction of the configured step, with its standard error;
- each actuated joint's origin rotation (its placement on the part before it, which tilts
  its axis and turns what it carries; for a coupled carriage also its yaw when its two
  racks sit apart), with its standard error;
- where a needle was held in the guides under the camera (the needle-hub marker): where
  each guide hole sits on its carriage and the needle's turn across the tilt plane
  (``kinematics/needle_line_fit.py``), with their standard errors.

Loaded at start (``[kinematics] identification_path``), it changes the model everyone uses:
vision measures with the identified marker places and origins (and their errors), step
planning and the workspace use the identified steps, and plans are corrected for the origins
(``kinematics/compensate.py``). A file made for another URDF (its SHA-256 differs) is
refused: it describes another robot.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from needled.kinematics.settings import KinematicsConfig

FORMAT = "needled.identification"


class IdentificationFileError(ValueError):
    """An identification file that cannot be used, with the reason."""


def urdf_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@dataclass(frozen=True)
class MarkerFix:
    offset_mm: tuple[float, float, float]  # in the marker's own (URDF) frame
    std_mm: tuple[float, float, float]


@dataclass(frozen=True)
class PitchFix:
    scale: float  # true step / configured step
    std: float


@dataclass(frozen=True)
class OriginFix:
    # Rotation vector (rad) and shift (mm, a revolute joint's; zero where not identified)
    # that move the joint's placement: placement * SE3(exp(rotation), shift).
    rotation_rad: tuple[float, float, float]
    std_rad: tuple[float, float, float]
    shift_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shift_std_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class NeedleLineFix:
    # Each guide hole and its slide moved on its middle carriage (its frame, mm), and both
    # slides turned about the carriages' x axis (rad): placement = SE3(turn, shift) * it.
    top_mm: tuple[float, float, float]
    top_std_mm: tuple[float, float, float]
    bottom_mm: tuple[float, float, float]
    bottom_std_mm: tuple[float, float, float]
    turn_rad: float
    turn_std_rad: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "top_mm": list(self.top_mm),
            "top_std_mm": list(self.top_std_mm),
            "bottom_mm": list(self.bottom_mm),
            "bottom_std_mm": list(self.bottom_std_mm),
            "turn_rad": self.turn_rad,
            "turn_std_rad": self.turn_std_rad,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NeedleLineFix:
        return cls(
            _three(d["top_mm"]),
            _three(d["top_std_mm"]),
            _three(d["bottom_mm"]),
            _three(d["bottom_std_mm"]),
            float(d["turn_rad"]),
            float(d["turn_std_rad"]),
        )


# An origin rotation beyond this is not a printing or assembly error (~2.9 degrees): a file
# that claims one describes another robot, or a failed fit.
MAX_ORIGIN_ROTATION_RAD = 0.05
# Nor an axis this far from its place (mm).
MAX_ORIGIN_SHIFT_MM = 5.0
# Nor is a guide hole this far from its place (mm), or a needle turned this far (rad).
MAX_HOLE_SHIFT_MM = 5.0
MAX_NEEDLE_TURN_RAD = 0.05


@dataclass(frozen=True)
class Identification:
    version: int
    urdf_sha256: str
    markers: dict[str, MarkerFix]
    pitch: dict[str, PitchFix]  # by joint
    length_reference: str
    fit: dict[str, Any] = field(default_factory=dict)
    created: str = ""
    origins: dict[str, OriginFix] = field(default_factory=dict)  # by joint
    needle_line: NeedleLineFix | None = None  # None: no needle was held (the URDF's holes)

    def summary(self) -> dict[str, Any]:
        """What /status shows."""
        return {
            "version": self.version,
            "created": self.created,
            "urdf_sha256": self.urdf_sha256[:16],
            "length_reference": self.length_reference,
            "residual_rms_mm": self.fit.get("residual_rms_mm"),
            "pitch_scale": {j: round(p.scale, 5) for j, p in self.pitch.items()},
            "marker_offset_max_mm": round(
                max((math.hypot(*m.offset_mm) for m in self.markers.values()), default=0.0), 3
            ),
            "origin_rotation_deg": {
                j: round(math.degrees(math.hypot(*o.rotation_rad)), 4)
                for j, o in self.origins.items()
            },
            "origin_shift_mm": {
                j: round(math.hypot(*o.shift_mm), 3)
                for j, o in self.origins.items()
                if any(o.shift_mm)
            },
            "needle_line": (
                None
                if self.needle_line is None
                else {
                    "top_hole_mm": [round(v, 3) for v in self.needle_line.top_mm],
                    "bottom_hole_mm": [round(v, 3) for v in self.needle_line.bottom_mm],
                    "turn_deg": round(math.degrees(self.needle_line.turn_rad), 4),
                }
            ),
        }

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": self.version,
            "created": self.created,
            "urdf_sha256": self.urdf_sha256,
            "length_reference": self.length_reference,
            "markers": {
                n: {"offset_mm": list(m.offset_mm), "std_mm": list(m.std_mm)}
                for n, m in sorted(self.markers.items())
            },
            "pitch_scale": {
                j: {"scale": p.scale, "std": p.std} for j, p in sorted(self.pitch.items())
            },
            "origin_rotations": {
                j: {
                    "rotation_rad": list(o.rotation_rad),
                    "std_rad": list(o.std_rad),
                    "shift_mm": list(o.shift_mm),
                    "shift_std_mm": list(o.shift_std_mm),
                }
                for j, o in sorted(self.origins.items())
            },
            "needle_line": None if self.needle_line is None else self.needle_line.to_dict(),
            "fit": self.fit,
        }

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".new")
        tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path, urdf: Path) -> Identification:
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise IdentificationFileError(f"{path}: cannot read: {exc.strerror}") from None
        except ValueError as exc:
            raise IdentificationFileError(f"{path}: not JSON: {exc}") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise IdentificationFileError(f"{path}: not a needled identification")
        digest = urdf_sha256(urdf)
        if data.get("urdf_sha256") != digest:
            raise IdentificationFileError(
                f"{path}: made for another URDF (sha256 {str(data.get('urdf_sha256'))[:12]}..., "
                f"{urdf.name} is {digest[:12]}...): identify this robot again"
            )
        try:
            markers = {
                str(n): MarkerFix(_three(m["offset_mm"]), _three(m["std_mm"]))
                for n, m in data["markers"].items()
            }
            pitch = {
                str(j): PitchFix(float(p["scale"]), float(p["std"]))
                for j, p in data["pitch_scale"].items()
            }
            # Files from before origins were identified have none: the URDF's origins; from
            # before their shifts were, none shifted.
            origins = {
                str(j): OriginFix(
                    _three(o["rotation_rad"]),
                    _three(o["std_rad"]),
                    _three(o.get("shift_mm", [0.0, 0.0, 0.0])),
                    _three(o.get("shift_std_mm", [0.0, 0.0, 0.0])),
                )
                for j, o in data.get("origin_rotations", {}).items()
            }
            # Files from before the needle line was identified, or without a needle held.
            line = data.get("needle_line")
            needle_line = None if line is None else NeedleLineFix.from_dict(line)
            version = int(data["version"])
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise IdentificationFileError(f"{path}: malformed: {exc!r}") from None
        for j, p in pitch.items():
            if not (math.isfinite(p.scale) and 0.8 < p.scale < 1.25):
                raise IdentificationFileError(
                    f"{path}: pitch scale of {j} = {p.scale} is implausible"
                )
        for n, m in markers.items():
            if not all(math.isfinite(v) and abs(v) < 10.0 for v in m.offset_mm):
                raise IdentificationFileError(
                    f"{path}: marker {n} offset {m.offset_mm} mm is implausible"
                )
        for j, o in origins.items():
            if not all(math.isfinite(v) for v in o.rotation_rad) or (
                math.hypot(*o.rotation_rad) > MAX_ORIGIN_ROTATION_RAD
            ):
                raise IdentificationFileError(
                    f"{path}: origin rotation of {j} = {o.rotation_rad} rad is implausible"
                )
            if not all(math.isfinite(v) for v in o.shift_mm) or (
                math.hypot(*o.shift_mm) > MAX_ORIGIN_SHIFT_MM
            ):
                raise IdentificationFileError(
                    f"{path}: origin shift of {j} = {o.shift_mm} mm is implausible"
                )
        if needle_line is not None:
            _check_needle_line(path, needle_line)
        return cls(
            version,
            digest,
            markers,
            pitch,
            str(data.get("length_reference", "")),
            dict(data.get("fit", {})),
            str(data.get("created", "")),
            origins,
            needle_line,
        )


def _check_needle_line(path: Path, line: NeedleLineFix) -> None:
    for name, shift in (("top", line.top_mm), ("bottom", line.bottom_mm)):
        if not all(math.isfinite(v) for v in shift) or math.hypot(*shift) > MAX_HOLE_SHIFT_MM:
            raise IdentificationFileError(
                f"{path}: the {name} guide hole moved {list(shift)} mm is implausible"
            )
    if not (math.isfinite(line.turn_rad) and abs(line.turn_rad) <= MAX_NEEDLE_TURN_RAD):
        raise IdentificationFileError(
            f"{path}: the needle turned {line.turn_rad} rad across its tilt is implausible"
        )


def _three(values: Any) -> tuple[float, float, float]:
    v = [float(x) for x in values]
    if len(v) != 3:
        raise ValueError("three values expected")
    return (v[0], v[1], v[2])


def with_identified_steps(cfg: KinematicsConfig, ident: Identification) -> KinematicsConfig:
    """The motor config with each identified joint's step scaled by its measured pitch."""
    motors = []
    for m in cfg.motors:
        fix = ident.pitch.get(m.joint)
        if fix is None:
            motors.append(m)
            continue
        update: dict[str, float] = {}
        if m.step_mm is not None:
            update["step_mm"] = m.step_mm * fix.scale
        if m.step_rad is not None:
            update["step_rad"] = m.step_rad * fix.scale
        motors.append(m.model_copy(update=update))
    return cfg.model_copy(update={"motors": motors})


def next_version(path: Path) -> int:
    """The version a new file at ``path`` gets: one more than the file there now."""
    try:
        return int(json.loads(path.read_text()).get("version", 0)) + 1
    except (OSError, ValueError, AttributeError):
        return 1
