"""The browser of the UI tests: Debian's chromium, run so it cannot starve the robot."""

from __future__ import annotations

import os
import shutil
import stat
from pathlib import Path

import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"

pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed (make debian-deps)"
)

ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def niced_chromium(directory: Path) -> str:
    """Chromium at nice 19, unable to raise it: its software WebGL renders every frame and,
    run as root, it lifts its browser and GPU processes to nice -8 (seen in ps), which
    starved the daemon and the simulator on two cores (loop lag 300-500 ms as the page
    loaded; an MCU watchdog and a 513 ms old camera frame faulted this test in CI). The
    browser observes; the robot must not wait for it. Without CAP_SYS_NICE in its bounding
    set no chromium process can go below the niceness it inherits."""
    wrapper = directory / "chromium-niced"
    setpriv = shutil.which("setpriv") or "/usr/bin/setpriv"
    wrapper.write_text(
        f'#!/bin/sh\nexec nice -n 19 "{setpriv}" --bounding-set -sys_nice "{CHROMIUM}" "$@"\n'
    )
    wrapper.chmod(wrapper.stat().st_mode | stat.S_IXUSR)
    return str(wrapper)


def nice_playwright_driver() -> None:
    """Playwright's node driver (our child) to nice 19 too: it relays the browser's traffic
    and took 40% of a core while the page loaded."""
    for proc in Path("/proc").iterdir():
        try:
            stat_fields = (proc / "stat").read_text().rsplit(")", 1)[1].split()
            cmdline = (proc / "cmdline").read_bytes()
        except (OSError, IndexError):
            continue  # not a process, or gone meanwhile
        if int(stat_fields[1]) == os.getpid() and b"playwright/driver/node" in cmdline:
            os.setpriority(os.PRIO_PROCESS, int(proc.name), 19)
