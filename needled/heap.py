"""The C heap keeps the large blocks the hot paths free, instead of page-faulting them in anew.

glibc serves an allocation over its mmap threshold with a fresh mapping and gives the heap's
free top back to the kernel past its trim threshold. Both start small (128 KiB, 256 KiB) and
slide with the sizes freed, so which of a loop's arrays come back as fresh, faulted-in pages
depends on the order of its allocations. Seen in the step planner: computing a preference
for 1-7 tied candidates instead of all ~20 000 (less work, same plans) made a target-only
plan slower, 3.1 -> 4.2-4.7 ms, its grid's arrays (160 KB each) now fresh pages; with
fixed thresholds it took 2.7 ms. numpy and OpenCV allocate there too (each frame's copies:
4.6 MB); on the camera path ``needled bench cpu`` showed no difference either way (daemon
10.4-11.3 % of a core with glibc's thresholds, 10.5-10.7 % with these). What is kept is
bounded by the trim threshold, per allocator arena (the vision thread has its own).

glibc has no call to read these settings back or to return to its sliding thresholds, so
they are not restored when a daemon stops; a process that ran one keeps them.
"""

from __future__ import annotations

import ctypes
import logging

log = logging.getLogger(__name__)

# mallopt(3) parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# The largest mmap threshold glibc accepts on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX: 32 MiB).
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024


def keep_freed_blocks(trim_threshold_mib: int) -> bool:
    """Allocations under 32 MiB come from the heap, and up to ``trim_threshold_mib`` of free
    heap top is kept per arena (0: leave glibc's sliding thresholds). Returns whether the C
    library took the settings (False off glibc, with a warning)."""
    if trim_threshold_mib <= 0:
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        log.warning("no mallopt in this C library: the heap keeps its own thresholds")
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    trim_bytes = trim_threshold_mib * 1024 * 1024
    took = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
    took = mallopt(_M_TRIM_THRESHOLD, trim_bytes) == 1 and took
    if not took:
        log.warning("mallopt refused the heap thresholds", extra={"trim_mib": trim_threshold_mib})
    return took
