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
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from needled import realtime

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


class BackgroundWriter:
    """Replaces one file whole (:func:`write_atomic`) from a thread of its own, newest text
    first: the simulated MCU's clock runs on the loop that saves its world, and an fsync on
    a busy disk must not hold a tick (a real MCU never waits on the PC's disk). The thread
    runs at normal priority, started by ``start`` (after any fork: a thread does not survive
    one). ``close`` writes what is still pending and waits for it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.failure: str | None = None  # why the last write failed; None once one succeeds
        self._pending: str | None = None
        self._closed = False
        self._wake = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="needled-sim-save", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, text: str) -> None:
        with self._wake:
            self._pending = text
            self._wake.notify()

    def close(self) -> None:
        with self._wake:
            self._closed = True
            self._wake.notify()
        if self._thread.is_alive():
            self._thread.join()
        elif self._pending is not None:  # never started: write here
            write_atomic(self.path, self._pending)
            self._pending = None

    def _run(self) -> None:
        realtime.reset_to_normal()
        while True:
            with self._wake:
                while self._pending is None and not self._closed:
                    self._wake.wait()
                text, self._pending = self._pending, None
                if text is None:
                    return  # closed, nothing left to write
            try:
                write_atomic(self.path, text)
                self.failure = None
            except OSError as exc:
                self.failure = f"{self.path}: {exc}"
