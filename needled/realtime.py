"""Real-time scheduling for the control loop, as the cart's unit grants it.

The daemon's control threads (event loop, vision, kinematics, journal) run under SCHED_RR at
``[daemon] realtime_priority`` so that other work on the PC (a browser, a busy process,
the simulator) cannot delay a STOP, a heartbeat or a safety check by a scheduler slice:
with two busy loops on this machine's 2 cores the loop's lag p99 went from ~12 ms at
normal priority to ~1 ms. The kernel's RT throttling (95 % of each second) still leaves
the rest of the machine alive if the daemon ever spins.

The policy is set with SCHED_RESET_ON_FORK: nothing the loop thread creates inherits it,
neither a child process (a browser, a firmware simulator, a helper) nor a thread. The
daemon's own control threads join explicitly with :func:`control_thread` (a thread's first
call, or a pool's initializer), the API's thread one step below them
(:func:`below_control_thread`); everything else runs at normal priority without having to
remember to drop it. Inherited, a browser a test started beside an in-process daemon ran
at real-time priority, which is why the tests once ran the daemon without it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from dataclasses import dataclass

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Previous:
    policy: int
    priority: int


# The priority the process's control loop was granted (None: normal scheduling): what
# control_thread() joins. Scheduling is per thread, the grant is the process's.
_granted: int | None = None


def enter(
    priority: int, what: str = "control loop", setting: str = "[daemon] realtime_priority"
) -> Previous | None:
    """Switch this thread to SCHED_RR at ``priority`` (0: leave it as it is). Returns what
    to restore, or None when nothing changed (off, unsupported, or not permitted).
    ``what`` and ``setting`` name the thread and its config key in the log."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return None
    global _granted
    before = Previous(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    try:
        _round_robin(priority)
    except PermissionError:
        log.warning(
            f"real-time scheduling not permitted: the {what} runs at normal priority "
            f"(grant CAP_SYS_NICE or LimitRTPRIO, or set {setting} = 0)",
            extra={"priority": priority},
        )
        return None
    log.info(f"{what} scheduled SCHED_RR", extra={"priority": priority})
    _granted = priority
    return before


def control_thread() -> None:
    """Join the control loop's priority from a thread of the daemon's own (vision,
    kinematics, journal): threads do not inherit it (see the module's note). Nothing when
    the loop runs at normal priority."""
    priority = _granted
    if priority is not None:
        with contextlib.suppress(PermissionError):  # granted to the loop, so not expected
            _round_robin(priority)


def below_control_thread() -> None:
    """SCHED_RR one step below the control loop's priority, for the API's own thread: it
    serves STOP, so other work on the PC must not delay it (at normal priority, under 50
    clients, STOP p50 was 18-28 ms against 13-17 on the loop itself), but the control
    threads preempt it. Normal scheduling when the loop has it."""
    priority = _granted
    if priority is not None:
        with contextlib.suppress(PermissionError):
            _round_robin(max(priority - 1, 1))


def _round_robin(priority: int) -> None:
    """This thread to SCHED_RR at ``priority``, not inherited (see the module's note)."""
    os.sched_setscheduler(0, os.SCHED_RR | os.SCHED_RESET_ON_FORK, os.sched_param(priority))


def leave(previous: Previous | None) -> None:
    """Restore the scheduling :func:`enter` replaced."""
    global _granted
    if previous is not None:
        os.sched_setscheduler(0, previous.policy, os.sched_param(previous.priority))
        # Nested (a second daemon in one thread, as some tests run): the outer grant stands.
        was_rr = previous.policy & ~os.SCHED_RESET_ON_FORK == os.SCHED_RR
        _granted = previous.priority if was_rr else None


def reset_to_normal() -> None:
    """For a child process or thread that is not part of the control loop. Since the policy
    resets on fork this changes nothing for those created after :func:`enter`; it stays for
    a process started some other way at real-time priority (by hand, with chrt)."""
    if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def stolen_ms() -> float:
    """CPU time the hypervisor has stolen from this machine's vCPUs since boot (ms, all of
    them together; 0 where the kernel does not count it): the part of a stall that no thread
    clock sees. Resolution one clock tick (10 ms at USER_HZ 100)."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return 0.0
    # "cpu user nice system idle iowait irq softirq steal ...": steal is the 8th count.
    if len(fields) < 9 or fields[0] != "cpu":
        return 0.0
    return int(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class Sample:
    """One reading of a thread's clocks (ns): wall (monotonic), on a CPU, and runnable but
    waiting on a run queue."""

    wall_ns: int
    ran_ns: int
    runnable_ns: int


@dataclass(frozen=True)
class Stall:
    """Where a thread's wall time went between two samples (ms). What tells the causes of a
    late tick apart: it ran (its own work, a garbage collection), it was runnable and got no
    CPU (other threads of higher or equal priority, RT throttling), or it was blocked
    (sleeping, an fsync, waiting for the GIL). Time a hypervisor stole from the vCPU while
    the thread ran is in neither of the kernel's counts, so it reads as blocked (a busy loop
    on this VM: 341 of 450 ms ran, 0.1 waited, the rest stolen): ``/proc/stat``'s steal
    column tells it apart."""

    wall_ms: float
    ran_ms: float
    runnable_ms: float

    @property
    def blocked_ms(self) -> float:
        return max(0.0, self.wall_ms - self.ran_ms - self.runnable_ms)

    def describe(self) -> str:
        return (
            f"{self.wall_ms:.0f} ms: ran {self.ran_ms:.0f}, waited for a CPU "
            f"{self.runnable_ms:.0f}, blocked (or stolen by a hypervisor) {self.blocked_ms:.0f}"
        )

    def to_dict(self) -> dict[str, float]:
        return {
            "wall_ms": self.wall_ms,
            "ran_ms": self.ran_ms,
            "runnable_ms": self.runnable_ms,
            "blocked_ms": self.blocked_ms,
        }


class ThreadClock:
    """The calling thread's clocks, from the kernel's per-thread schedstat (on a CPU, and
    waiting on a run queue; ~3 us a reading). Make it in the thread it measures. Where
    /proc has no schedstat, the CPU time comes from the thread's own clock and the wait
    reads 0 (it is then counted as blocked)."""

    def __init__(self) -> None:
        try:
            path = f"/proc/self/task/{threading.get_native_id()}/schedstat"
            self._fd: int | None = os.open(path, os.O_RDONLY)
        except OSError:
            self._fd = None

    def sample(self) -> Sample:
        wall_ns = time.monotonic_ns()
        if self._fd is not None:
            try:
                ran, runnable = os.pread(self._fd, 96, 0).split()[:2]
                return Sample(wall_ns, int(ran), int(runnable))
            except (OSError, ValueError):
                pass
        return Sample(wall_ns, time.thread_time_ns(), 0)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    @staticmethod
    def between(before: Sample, after: Sample) -> Stall:
        return Stall(
            wall_ms=(after.wall_ns - before.wall_ns) / 1e6,
            ran_ms=(after.ran_ns - before.ran_ns) / 1e6,
            runnable_ms=(after.runnable_ns - before.runnable_ns) / 1e6,
        )
