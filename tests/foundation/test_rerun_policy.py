"""The rerun policy (tests/conftest.py) matches the words the watchdogs really use: reworded,
a watchdog's fault would fail the suite at once again; and it matches nothing else."""

from __future__ import annotations

import re
from types import SimpleNamespace
from typing import Any

from conftest import FRESHNESS_FAULTS, rerun_cause  # tests/ is on sys.path: its conftest.py

from needled.procedure.safety import FreshnessMonitor, LoopLagMonitor


def _rerun(message: str) -> bool:
    return any(re.search(p, message) for p in FRESHNESS_FAULTS)


def test_every_freshness_watchdogs_message_is_rerun_and_nothing_else() -> None:
    probe: Any = SimpleNamespace(last_ms=231.5)
    produced = [
        FreshnessMonitor("mcu", lambda: 0.0, 400.0, "MCU state report").check(0.411),
        FreshnessMonitor("camera", lambda: 0.0, 500.0, "camera frame").check(0.514),
        LoopLagMonitor(probe, 150.0).check(0.0),
    ]
    assert all(m is not None for m in produced)
    # Messages from CI logs and the code's format strings (link.py, watch.py, observe.py,
    # service.py), as the daemon words them.
    seen = [
        "motion: link lost during motion: no STATE report for 250 ms",
        "mcu: MCU fault: WATCHDOG",
        "MCU fault during move: ESTOP, WATCHDOG",
        "positioning: camera did not measure Joint_0 in 15.0 s (missing in 88 frames)",
        "the camera's last frame is 612 ms old",
    ]
    for message in [*produced, *seen]:
        assert message is not None and _rerun(message), message
    for other in [
        "POSITIONING/command/igtl: 0 valve steps after the stop was acknowledged",
        "mcu: MCU fault: ESTOP",
        "following error 4.011 steps exceeds 4.000 steps",
        "calibration ended in FAULT: Joint_0 out of range",
        "AssertionError: 3.2 < 5.0",
    ]:
        assert not _rerun(other), other


def test_a_rerun_is_summarised_by_the_error_line_that_matched() -> None:
    report = (
        "    async def test_x() -> None:\n"
        '>       raise AssertionError("FAULT: camera: camera frame is 612 ms old")\n'
        "E       AssertionError: FAULT: camera: camera frame is 612 ms old (lateness)\n"
        "E       assert 'FAULT' == 'READY'\n"
        "tests/x.py:3: AssertionError\n"
    )
    assert (
        rerun_cause(report)
        == "AssertionError: FAULT: camera: camera frame is 612 ms old (lateness)"
    )
    assert rerun_cause("E   something else\nE   assert 1 == 2\n") == "assert 1 == 2"
    assert rerun_cause("") == "no message"


def test_a_bench_s_failures_reach_the_message_whole() -> None:
    """A bench test's message lists the bench's failures in full: given the JSON itself,
    pytest cut it to 240 characters, the fault's words went, and the freshness fault
    (CI: 'camera frame is 551 ms old' in a planning bench's calibration) was not rerun."""
    from integration.bench_output import what_went_wrong

    cause = (
        "RuntimeError: calibration ended in FAULT: calibration ended by camera: camera frame "
        "is 551 ms old (limit 500 ms) (daemon loop lag max 74 ms; " + "x" * 300 + ")"
    )
    out = {"rows": {"nominal": {"model": "m" * 200, "failures": [cause], "faults": []}}}
    text = what_went_wrong(out)
    assert text == f"rows.nominal.failures: {cause}"
    assert _rerun(text)
    both = {"positioning_failures": ["a"], "faults": ["b"], "phases": [{"stop_errors": ["c"]}]}
    assert what_went_wrong(both).splitlines() == [
        "positioning_failures: a",
        "faults: b",
        "phases[0].stop_errors: c",
    ]
    assert what_went_wrong({"rc": 1}) == '{"rc": 1}'  # nothing listed: the JSON
