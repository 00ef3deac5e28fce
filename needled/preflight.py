"""What ``needled run`` would refuse, found before anything starts (and by ``check-config``).

The config's models check each value alone; these checks need the world around it: files
that must exist, folders that must be writable, ports that must be distinct and free, extras
that must be installed, and tokens that must not be the published development ones on a
network. Each problem names the dotted key, the value and why, so a service engineer can
fix the file without reading code.
"""

from __future__ import annotations

import errno
import hashlib
import importlib.util
import ipaddress
import os
import socket
import tempfile
from dataclasses import dataclass
from pathlib import Path

from needled.config import Config
from needled.kinematics.model import resolve_urdf
from needled.vision.calibration import CalibrationFileError, CameraCalibration

# The tokens config.toml ships with (its comment names them): known to anyone who has read
# the repository, so they are refused on any address but loopback unless allowed.
DEVELOPMENT_TOKENS = ("planner-dev", "clinician-dev", "service-dev")
DEVELOPMENT_HASHES = frozenset(hashlib.sha256(t.encode()).hexdigest() for t in DEVELOPMENT_TOKENS)


@dataclass(frozen=True)
class Problem:
    key: str
    message: str

    def __str__(self) -> str:
        return f"{self.key}: {self.message}"


def check(cfg: Config, config_path: Path | None, probe_ports: bool = True) -> list[Problem]:
    """Every problem that would stop (or silently cripple) a daemon run with ``cfg``;
    ``probe_ports``: also bind each listening port once to see that it is free."""
    base = config_path.parent if config_path is not None else Path.cwd()
    out: list[Problem] = []
    out += _files(cfg, base)
    out += _listeners(cfg, probe_ports)
    out += _hardware(cfg)
    out += _tokens(cfg)
    return out


def _files(cfg: Config, base: Path) -> list[Problem]:
    out: list[Problem] = []
    urdf = resolve_urdf(cfg.kinematics, base)
    if not urdf.is_file():
        out.append(Problem("kinematics.urdf_path", f"{urdf}: no such file"))
    elif not os.access(urdf, os.R_OK):
        out.append(Problem("kinematics.urdf_path", f"{urdf}: not readable"))
    why = _unwritable(cfg.journal.path)
    if why:
        out.append(Problem("journal.path", f"{cfg.journal.path}: {why}"))
    cal = cfg.vision.camera.calibration_path
    if cal:
        try:
            CameraCalibration.load(Path(cal))
        except CalibrationFileError as exc:
            out.append(Problem("vision.camera.calibration_path", str(exc)))
    if cfg.vision.camera.type == "replay" and not cfg.sim.enabled:
        replay = cfg.vision.camera.replay_path
        if not replay or not Path(replay).exists():
            out.append(Problem("vision.camera.replay_path", f"{replay!r}: no such recording"))
    return out


def _unwritable(path: Path) -> str:
    """Why a file at ``path`` could not be created or written ('' when it could). Tried,
    not judged from permission bits: root passes every access() check, and /proc or a
    read-only mount refuse what the bits allow."""
    if path.exists():
        if not path.is_file():
            return "not a file"
        try:
            with path.open("r+b"):
                return ""
        except OSError as exc:
            return f"cannot be written: {exc.strerror}"
    parent = path.parent
    while not parent.exists():  # the journal creates missing folders: the first that exists
        parent = parent.parent
    if not parent.is_dir():
        return f"{parent} is not a folder"
    try:
        # A folder made and removed again: what the journal's mkdir or create would do.
        os.rmdir(tempfile.mkdtemp(prefix=".needled-check-", dir=parent))
    except OSError as exc:
        return f"nothing can be created in {parent}: {exc.strerror}"
    return ""


def _listeners(cfg: Config, probe: bool) -> list[Problem]:
    out: list[Problem] = []
    listeners = [("api.port", cfg.api.host, cfg.api.port)]
    if cfg.view.enabled:
        listeners.append(("view.port", cfg.view.host, cfg.view.port))
    if cfg.igtl.enabled:
        listeners.append(("igtl.port", cfg.igtl.host, cfg.igtl.port))
    seen: dict[int, str] = {}
    for key, _host, port in listeners:
        if port == 0:  # any free port, chosen at bind
            continue
        if port in seen:
            out.append(Problem(key, f"{port} is also {seen[port]}: each listener needs its own"))
        seen.setdefault(port, key)
    if probe:
        for key, host, port in listeners:
            why = _bind_fails(host, port) if port else ""
            if why:
                out.append(Problem(key, f"{host}:{port} {why}"))
    return out


def _bind_fails(host: str, port: int) -> str:
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        return f"cannot be resolved: {exc.strerror}"
    family, kind, proto, _name, addr = infos[0]
    with socket.socket(family, kind, proto) as s:
        # As the servers bind: a port in TIME_WAIT from a restart is free to them.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return "is in use by another program"
            return f"cannot be bound: {exc.strerror}"
    return ""


def _hardware(cfg: Config) -> list[Problem]:
    """What a hardware run needs that a simulated one does not (the simulator stands in
    for the MCU and the camera)."""
    if cfg.sim.enabled:
        return []
    out: list[Problem] = []
    cam = cfg.vision.camera
    if cam.type == "realsense" and importlib.util.find_spec("pyrealsense2") is None:
        out.append(
            Problem(
                "vision.camera.type",
                "'realsense' needs pyrealsense2, not installed (pip install needled[realsense])",
            )
        )
    if cam.type == "replay" and cam.replay_path:
        from needled.vision.rsfile import is_realsense_file

        replay = Path(cam.replay_path)
        if not replay.exists():
            out.append(Problem("vision.camera.replay_path", f"{replay}: no such recording"))
        elif is_realsense_file(replay) and importlib.util.find_spec("pyrealsense2") is None:
            out.append(
                Problem(
                    "vision.camera.replay_path",
                    "a librealsense recording needs pyrealsense2, not installed"
                    " (pip install needled[realsense])",
                )
            )
    port = cfg.motion.port
    if "://" not in port and not Path(port).exists():
        out.append(Problem("motion.port", f"{port}: no such device (is the MCU plugged in?)"))
    return out


def _tokens(cfg: Config) -> list[Problem]:
    tokens = cfg.auth.tokens
    if not tokens:
        return [
            Problem("auth.tokens", "none configured: no client could send a command, not even STOP")
        ]
    if _loopback(cfg.api.host) or cfg.auth.allow_development_tokens:
        return []
    dev = sorted({t.role for t in tokens if t.sha256 in DEVELOPMENT_HASHES})
    if not dev:
        return []
    return [
        Problem(
            "auth.tokens",
            f"the published development token(s) of role {', '.join(dev)} on api.host"
            f" {cfg.api.host!r} (not loopback): anyone on the network could use them;"
            " replace them, or set auth.allow_development_tokens = true",
        )
    ]


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
