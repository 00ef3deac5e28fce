"""The daemon's configuration: one TOML file validated by strict pydantic models.

Every section forbids unknown keys and bounds every number, so a typo or an out-of-range value
stops the daemon before anything moves. Errors name the file, the dotted key and the bad value.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError

from needled.api.settings import ApiConfig, AuthConfig
from needled.igtl.settings import IgtlConfig
from needled.kinematics.settings import KinematicsConfig
from needled.motion.settings import MotionConfig
from needled.procedure.settings import ProcedureConfig
from needled.settings_base import Section
from needled.sim.settings import SimConfig
from needled.vision.settings import VisionConfig

ENV_VAR = "NEEDLED_CONFIG"
DEFAULT_PATH = Path("config.toml")

LogLevel = Literal["DEBUG", "INFO", "WARNING", "ERROR"]


class DaemonConfig(Section):
    name: str = Field(default="needled", min_length=1, max_length=64)
    loop_lag_probe_interval_ms: float = Field(default=50.0, ge=5.0, le=1000.0)
    shutdown_timeout_s: float = Field(default=4.0, gt=0.0, le=30.0)
    # How long systemd's READY waits for the MCU and the camera (then it is sent anyway,
    # with the missing part in STATUS=, so the API stays up for STOP and diagnosis).
    ready_timeout_s: float = Field(default=30.0, gt=0.0, le=300.0)
    log_level: LogLevel = "INFO"
    # SCHED_RR priority of the control loop's threads (needled/realtime.py); 0 = normal.
    realtime_priority: int = Field(default=10, ge=0, le=99)
    # How long a thread may hold the GIL while another waits for it (ms; 0 = Python's 5).
    gil_switch_interval_ms: float = Field(default=1.0, ge=0.0, le=100.0)


class ViewConfig(Section):
    enabled: bool = True
    host: str = Field(default="127.0.0.1", min_length=1)
    port: int = Field(default=8471, ge=0, le=65535)


class JournalConfig(Section):
    path: Path = Path("var/journal.sqlite3")


class Config(Section):
    daemon: DaemonConfig = DaemonConfig()
    api: ApiConfig = ApiConfig()
    view: ViewConfig = ViewConfig()
    igtl: IgtlConfig = IgtlConfig()
    journal: JournalConfig = JournalConfig()
    auth: AuthConfig = AuthConfig()
    kinematics: KinematicsConfig = KinematicsConfig()
    motion: MotionConfig = MotionConfig()
    vision: VisionConfig = VisionConfig()
    procedure: ProcedureConfig = ProcedureConfig()
    sim: SimConfig = SimConfig()


class ConfigError(Exception):
    """A configuration file that cannot be used; the message names file, key and value."""


def _format_errors(path: Path, exc: ValidationError) -> str:
    lines = [f"{path}: {exc.error_count()} invalid setting(s)"]
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"]) or "(root)"
        if err["type"] == "extra_forbidden":
            lines.append(f"  {key}: unknown key (value {err['input']!r})")
        else:
            lines.append(f"  {key} = {err['input']!r}: {err['msg']}")
    return "\n".join(lines)


def resolve_path(explicit: str | os.PathLike[str] | None = None) -> Path:
    """The config file to use: --config, else $NEEDLED_CONFIG, else ./config.toml."""
    if explicit is not None:
        return Path(explicit)
    env = os.environ.get(ENV_VAR)
    return Path(env) if env else DEFAULT_PATH


def parse(data: dict[str, Any], path: Path = Path("<memory>")) -> Config:
    """Validate already-parsed TOML data; relative paths are made relative to ``path``'s folder."""
    try:
        cfg = Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_errors(path, exc)) from None
    base = path.parent if path.name != "<memory>" else Path.cwd()
    journal = cfg.journal.path
    if not journal.is_absolute():
        cfg = cfg.model_copy(update={"journal": JournalConfig(path=(base / journal).resolve())})
    static = cfg.api.static_dir
    if not static.is_absolute():
        cfg = cfg.model_copy(
            update={"api": cfg.api.model_copy(update={"static_dir": (base / static).resolve()})}
        )
    cal = cfg.vision.camera.calibration_path
    if cal and not Path(cal).is_absolute():
        camera = cfg.vision.camera.model_copy(
            update={"calibration_path": str((base / cal).resolve())}
        )
        cfg = cfg.model_copy(update={"vision": cfg.vision.model_copy(update={"camera": camera})})
    return cfg


def load(path: str | os.PathLike[str] | None = None) -> tuple[Config, Path]:
    """Read and validate the config file; returns the config and the file it came from."""
    file = resolve_path(path)
    try:
        raw = file.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{file}: cannot read configuration: {exc.strerror}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{file}: not valid TOML: {exc}") from None
    return parse(data, file.resolve()), file.resolve()


def summary(cfg: Config, path: Path) -> str:
    """A short human summary for `needled check-config`."""
    roles = sorted({t.role for t in cfg.auth.tokens})
    mode = "simulation" if cfg.sim.enabled else "hardware"
    view = f"{cfg.view.host}:{cfg.view.port}" if cfg.view.enabled else "off"
    return "\n".join(
        [
            f"config OK: {path}",
            f"  mode: {mode} (seed {cfg.sim.seed})",
            f"  api: http://{cfg.api.host}:{cfg.api.port}/api/v1",
            f"  view: {view}",
            f"  journal: {cfg.journal.path}",
            f"  auth: {len(cfg.auth.tokens)} token(s), roles {', '.join(roles) or 'none'}",
        ]
    )
