"""Real-time scheduling: the control loop and the threads that join it run SCHED_RR; nothing
it starts (a child process, any other thread) inherits the policy."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import pytest

from needled import realtime

PRIORITY = 7


def _policy() -> int:
    return os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK


@pytest.fixture
def granted() -> Iterator[None]:
    previous = realtime.enter(PRIORITY, "test thread")
    if previous is None:
        pytest.skip("SCHED_RR not permitted here")
    try:
        yield
    finally:
        realtime.leave(previous)


def _in_thread(fn: object) -> tuple[int, int]:
    out: list[tuple[int, int]] = []

    def run() -> None:
        if callable(fn):
            fn()
        out.append((_policy(), os.sched_getparam(0).sched_priority))

    t = threading.Thread(target=run)
    t.start()
    t.join()
    return out[0]


def test_the_loop_thread_runs_round_robin_at_its_priority(granted: None) -> None:
    assert _policy() == os.SCHED_RR
    assert os.sched_getparam(0).sched_priority == PRIORITY


def test_a_child_process_starts_at_normal_priority(granted: None) -> None:
    code = "import os; print(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == [str(os.SCHED_OTHER), "0"]


def test_a_thread_runs_normal_unless_it_joins_the_control_loop(granted: None) -> None:
    assert _in_thread(None) == (os.SCHED_OTHER, 0)
    assert _in_thread(realtime.control_thread) == (os.SCHED_RR, PRIORITY)


def test_the_api_thread_runs_one_step_below_the_control_loop(granted: None) -> None:
    # It serves STOP, so other processes must not delay it; the control threads preempt it.
    assert _in_thread(realtime.below_control_thread) == (os.SCHED_RR, PRIORITY - 1)


def test_the_api_thread_is_normal_when_the_loop_is() -> None:
    assert realtime._granted is None  # nothing granted in this test
    assert _in_thread(realtime.below_control_thread) == (os.SCHED_OTHER, 0)


def test_a_pool_joins_by_its_initializer(granted: None) -> None:
    with ThreadPoolExecutor(1, initializer=realtime.control_thread) as pool:
        policy = pool.submit(_policy).result()
    assert policy == os.SCHED_RR


def test_after_leave_a_thread_that_joins_stays_normal(granted: None) -> None:
    realtime.leave(realtime.Previous(os.SCHED_OTHER, 0))
    assert _policy() == os.SCHED_OTHER
    assert _in_thread(realtime.control_thread) == (os.SCHED_OTHER, 0)


def test_priority_zero_changes_nothing() -> None:
    before = os.sched_getscheduler(0)
    assert realtime.enter(0) is None
    assert os.sched_getscheduler(0) == before


def test_a_nested_grant_left_restores_the_outer_one(granted: None) -> None:
    inner = realtime.enter(PRIORITY + 1, "inner")
    assert inner is not None
    assert _in_thread(realtime.control_thread) == (os.SCHED_RR, PRIORITY + 1)
    realtime.leave(inner)
    assert os.sched_getparam(0).sched_priority == PRIORITY
    assert _in_thread(realtime.control_thread) == (os.SCHED_RR, PRIORITY)


def test_a_thread_clock_tells_running_from_blocked() -> None:
    clock = realtime.ThreadClock()
    try:
        start = clock.sample()
        time.sleep(0.2)
        slept = clock.between(start, clock.sample())
        assert slept.wall_ms >= 200.0 and slept.blocked_ms >= 150.0 and slept.ran_ms < 50.0
        start, stolen0_ms = clock.sample(), realtime.stolen_ms()
        until = time.monotonic() + 0.2
        while time.monotonic() < until:
            pass
        busy = clock.between(start, clock.sample())
        # Stolen by the hypervisor reads as blocked (see Stall); one tick of rounding.
        stolen_ms = realtime.stolen_ms() - stolen0_ms + 10.0
        assert busy.wall_ms >= 200.0, busy
        assert busy.ran_ms + busy.runnable_ms >= 150.0 - stolen_ms, (busy, stolen_ms)
        assert busy.blocked_ms < 50.0 + stolen_ms, (busy, stolen_ms)
        assert set(busy.to_dict()) == {"wall_ms", "ran_ms", "runnable_ms", "blocked_ms"}
    finally:
        clock.close()
