"""The benches' CPU figures count a process's children: the simulator renders its camera in
a child process of its own, and its CPU is the simulator's."""

from __future__ import annotations

import subprocess
import sys
import time

from needled.bench.simrun import process_cpu_s, process_tree_cpu_s

# A parent that only waits, while its child spins for a second of CPU.
PARENT = (
    "import subprocess, sys; "
    "subprocess.run([sys.executable, '-c', "
    "'import time\\nt = time.process_time()\\nwhile time.process_time() - t < 1.0: pass'])"
)


def test_a_child_process_cpu_counts_for_its_parent_tree() -> None:
    parent = subprocess.Popen([sys.executable, "-c", PARENT])
    try:
        time.sleep(0.3)  # the child started and spins
        own0, tree0 = process_cpu_s(parent.pid), process_tree_cpu_s(parent.pid)
        time.sleep(0.5)
        own1, tree1 = process_cpu_s(parent.pid), process_tree_cpu_s(parent.pid)
    finally:
        parent.wait(timeout=30)
    assert own0 is not None and own1 is not None and tree0 is not None and tree1 is not None
    # Over that half second the parent itself used next to nothing; its tree, the child's
    # spinning (at least a fifth of a core, however busy this machine is).
    assert own1 - own0 < 0.05
    assert tree1 - tree0 > 0.1
    assert process_tree_cpu_s(parent.pid) is None  # gone
