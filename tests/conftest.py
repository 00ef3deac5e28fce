"""Shared fixtures, staged like the daemon's lifecycle: config → started daemon → HTTP client."""

from __future__ import annotations

import re
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import pytest_asyncio

from needled import config
from needled.daemon import Daemon

REPO = Path(__file__).resolve().parents[1]
ALL_AT_ONCE = [["Joint_0", "Joint_1_1", "Joint_3_1", "Joint_1_2"]]

# The freshness watchdogs' own words: the link's STATE timeout, the procedure's report and
# camera ages, the loop-lag limit, the MCU's host watchdog (the daemon's heartbeat late), and
# a camera measurement out of time (frames processed at 6 fps where 30 are rendered, in a
# suite with a browser open). The simulated MCU and camera are user-space processes on a
# shared 2-core VM whose vCPUs lose time to the hypervisor (steal in /proc/stat: 40 % over
# one 10 s window while a simulated daemon ran, 1 % over another): a process stalled past a
# 250 ms timeout there is the test bed failing to be real-time, and the watchdogs are right
# to fault it (a real MCU is its own chip). A test that fails with one of these messages
# runs once more, and the rerun shows in the summary (-raR). Any other failure, or a second
# one, fails the run.
FRESHNESS_FAULTS = [
    r"no STATE report for \d+ ms",
    r"MCU state report is \d+ ms old",
    r"camera frame is \d+ ms old",
    r"the camera's last frame is \d+ ms old",
    r"event-loop lag [\d.]+ ms exceeds",
    r"MCU fault[^:]*: [A-Z_, ]*WATCHDOG",
    r"camera did not measure [\w, ]+ in [\d.]+ s",
]


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("flaky") is None:
            item.add_marker(pytest.mark.flaky(reruns=1, only_rerun=FRESHNESS_FAULTS))


# Why each rerun ran: the summary's RERUN line names only the test.
_RERUN_CAUSES: list[str] = []


def rerun_cause(text: str) -> str:
    """The failure's line that a freshness pattern matched (the cause, with the lateness
    the test printed beside it), or the last line."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    # pytest's "E   " lines are the error itself; the others quote the source.
    errors = [ln[1:].strip() for ln in lines if ln.startswith("E ")]
    for ln in errors + lines:
        if any(re.search(p, ln) for p in FRESHNESS_FAULTS):
            return ln[:400]
    return (errors or lines or ["no message"])[-1][:400]


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.outcome == "rerun":
        _RERUN_CAUSES.append(f"{report.nodeid}: {rerun_cause(report.longreprtext)}")


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if _RERUN_CAUSES:
        terminalreporter.section("why each rerun ran")
        for line in _RERUN_CAUSES:
            terminalreporter.line(line)


@pytest.fixture
def full_config(tmp_path: Path) -> config.Config:
    """The shipped default config (simulated robot, MCU and camera), with a private
    journal, a free API port and no 3D view."""
    cfg, _ = config.load(REPO / "config.toml")
    return cfg.model_copy(
        update={
            "journal": config.JournalConfig(path=tmp_path / "journal.sqlite3"),
            "api": cfg.api.model_copy(update={"host": "127.0.0.1", "port": 0}),
            "view": config.ViewConfig(enabled=False),
            "igtl": config.IgtlConfig(port=0),
            # Every joint zeroed at once: these tests are of what surrounds calibration, and
            # calibrate again and again (~10 s each that the thesis's order adds, ~4 min a
            # suite). The shipped order, group by group, is what test_calibrate.py checks
            # and what the benches (and their tests) run.
            "procedure": cfg.procedure.model_copy(update={"calibration_order": ALL_AT_ONCE}),
        }
    )


@pytest.fixture
def exact_config(full_config: config.Config) -> config.Config:
    """As ``full_config`` with the simulated robot built exactly to its URDF and camera
    ([sim.build] off): for tests of the procedure's own resolution (a fraction of a step),
    which the as-built robot's model error would hide. The as-built robot is tested in
    tests/sim/test_as_built.py, by camera calibration and identification, and benched."""
    build = full_config.sim.build.model_copy(update={"enabled": False})
    # ... and the daemon knows its model is exact (no placement error to weigh in).
    measure = full_config.vision.measure.model_copy(update={"marker_position_sigma_mm": 0.0})
    # A robot built exactly has no carriage to skew: squaring its coupled pairs in their end
    # stops (10-20 s a calibration) buys nothing. It is tested in test_squaring.py.
    procedure = full_config.procedure.model_copy(
        # ... and no model error at the tip for the guidance's bound to allow for.
        update={"square_overdrive_steps": 0, "model_tip_sigma_mm": 0.0}
    )
    return full_config.model_copy(
        update={
            "sim": full_config.sim.model_copy(update={"build": build}),
            "vision": full_config.vision.model_copy(update={"measure": measure}),
            "procedure": procedure,
        }
    )


@pytest.fixture
def test_config(full_config: config.Config) -> config.Config:
    """As ``full_config`` without the camera: its 30 fps rendering costs a core, and most
    tests do not look."""
    vision = full_config.vision.model_copy(update={"enabled": False})
    return full_config.model_copy(update={"vision": vision})


@pytest_asyncio.fixture
async def daemon(test_config: config.Config) -> AsyncIterator[Daemon]:
    d = Daemon(test_config)
    await d.start()
    try:
        yield d
    finally:
        await d.stop()


@pytest_asyncio.fixture
async def client(daemon: Daemon) -> AsyncIterator[httpx.AsyncClient]:
    base = f"http://127.0.0.1:{daemon.api.port}"
    async with httpx.AsyncClient(base_url=base, timeout=5.0) as c:
        yield c
