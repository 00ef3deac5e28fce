"""systemd service notification (READY, STOPPING, WATCHDOG) without a dependency.

With ``Type=notify`` and ``WatchdogSec=`` in the unit, systemd restarts needled if the watchdog
pings stop. The pings are sent from the event loop itself, so a stuck loop stops them.
"""

from __future__ import annotations

import asyncio
import os
import socket


class SystemdNotifier:
    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self.address = env.get("NOTIFY_SOCKET", "")
        usec = env.get("WATCHDOG_USEC", "")
        self.watchdog_s = int(usec) / 1e6 if usec.isdigit() and int(usec) > 0 else None

    @property
    def enabled(self) -> bool:
        return bool(self.address)

    def notify(self, state: str) -> bool:
        if not self.address:
            return False
        addr = self.address
        if addr.startswith("@"):  # abstract namespace socket
            addr = "\0" + addr[1:]
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            try:
                sock.connect(addr)
                sock.sendall(state.encode())
            except OSError:
                return False
        return True

    async def watchdog_loop(self) -> None:
        """Ping at half the watchdog period, as sd_watchdog_enabled(3) recommends."""
        if self.watchdog_s is None:
            await asyncio.Event().wait()  # nothing to do, but stay supervised
            return
        while True:
            self.notify("WATCHDOG=1")
            await asyncio.sleep(self.watchdog_s / 2)
