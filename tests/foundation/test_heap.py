"""The C heap keeps freed blocks for reuse: a block freed and asked for again is not
page-faulted in anew (needled/heap.py). Each case runs in a fresh process: glibc's
thresholds are process-wide and cannot be set back."""

from __future__ import annotations

import subprocess
import sys

import pytest

from needled import heap

# Allocates, fills and frees each size in turn (MiB), printing the minor page faults each took.
SCRIPT = """
import ctypes, resource, sys
from needled import heap
keep = int(sys.argv[1])
if keep:
    assert heap.keep_freed_blocks(keep)
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
faults = []
for mib in sys.argv[2:]:
    size = int(mib) * 1024 * 1024
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    p = libc.malloc(size)
    ctypes.memset(p, 1, size)
    libc.free(p)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(*faults)
"""

PAGES_20_MIB = 20 * 1024 * 1024 // 4096


def _faults(keep_mib: int, *sizes_mib: int) -> list[int]:
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(keep_mib), *map(str, sizes_mib)],
        capture_output=True,
        text=True,
        check=True,
        timeout=30,
    )
    return [int(x) for x in out.stdout.split()]


def _glibc() -> bool:
    import platform

    return platform.libc_ver()[0] == "glibc"


@pytest.mark.skipif(not _glibc(), reason="mallopt thresholds are glibc's")
def test_a_block_freed_is_reused_without_faulting_its_pages_in_again() -> None:
    # glibc's own sliding thresholds: the first 20 MiB is a fresh mapping, unmapped when
    # freed; the second comes from a heap grown for it, also faulted in page by page.
    sliding = _faults(0, 20, 20, 20)
    assert sliding[1] > PAGES_20_MIB // 2, sliding
    kept = _faults(64, 20, 20, 20)
    assert kept[0] > PAGES_20_MIB // 2, kept  # the first one is faulted in once
    assert kept[1] < 64 and kept[2] < 64, kept


def test_zero_leaves_glibcs_thresholds() -> None:
    assert heap.keep_freed_blocks(0) is False
