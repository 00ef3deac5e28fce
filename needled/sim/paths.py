"""Where a simulator lives on disk: one folder per simulated robot.

- ``sim.json``: how to reach it (pid, control port), written once it serves;
- ``world.json``: the world that survives a restart (true motor positions, the needle);
- ``mcu.tty``: a link to its MCU's pseudo-terminal (open it as /dev/ttyACM0);
- its camera's frame ring, under /dev/shm (frames must never touch a disk), named after
  the folder so two simulators never share one.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SHM_DIR = Path("/dev/shm") if Path("/dev/shm").is_dir() else Path("/tmp")


@dataclass(frozen=True)
class SimPaths:
    folder: Path

    @property
    def endpoint(self) -> Path:
        return self.folder / "sim.json"

    @property
    def world(self) -> Path:
        return self.folder / "world.json"

    @property
    def tty(self) -> Path:
        return self.folder / "mcu.tty"

    @property
    def log(self) -> Path:
        return self.folder / "sim.log"

    @property
    def frames(self) -> Path:
        tag = hashlib.sha1(str(self.folder.resolve()).encode()).hexdigest()[:16]
        return SHM_DIR / f"needled-sim-{tag}.frames"

    def read_endpoint(self) -> dict[str, Any] | None:
        """The running simulator's endpoint, or None when there is none (no file, or its
        process is gone)."""
        try:
            data = json.loads(self.endpoint.read_text())
            pid = int(data["pid"])
            int(data["control_port"])
        except (OSError, ValueError, KeyError, TypeError):
            return None
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return None
        except PermissionError:
            pass  # alive, someone else's
        return dict(data)


def write_atomic(path: Path, text: str) -> None:
    """Replace ``path`` whole: a reader (or a power cut) sees the old file or the new."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
