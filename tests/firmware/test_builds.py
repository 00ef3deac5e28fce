"""The AVR build (flash/RAM reported by avr-size) and the host build's C tests."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from needled.sim.targets import FIRMWARE_DIR


@pytest.mark.firmware
def test_avr_build_fits_the_mega() -> None:
    if shutil.which("avr-g++") is None or shutil.which("make") is None:
        pytest.skip("AVR toolchain not installed (Debian gcc-avr, avr-libc, binutils-avr)")
    r = subprocess.run(["make", "-C", str(FIRMWARE_DIR)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (FIRMWARE_DIR / "build" / "needled.hex").stat().st_size > 0
    flash = int(re.search(r"Program:\s+(\d+) bytes", r.stdout).group(1))  # type: ignore[union-attr]
    ram = int(re.search(r"Data:\s+(\d+) bytes", r.stdout).group(1))  # type: ignore[union-attr]
    assert flash < 256 * 1024 - 8 * 1024  # leave the 8 KiB bootloader section
    assert ram < 8 * 1024 - 2048  # leave 2 KiB for the stack


def test_host_core_randomized() -> None:
    if shutil.which("g++") is None or shutil.which("make") is None:
        pytest.skip("host C++ compiler not installed")
    r = subprocess.run(["make", "-C", str(FIRMWARE_DIR), "host"], capture_output=True, text=True)
    if r.returncode != 0 and "sanitize" in r.stderr:
        pytest.skip("compiler lacks ASan/UBSan")
    assert r.returncode == 0, r.stderr
    t = subprocess.run(
        [str(FIRMWARE_DIR / "build" / "host" / "core_test"), "20000"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert t.returncode == 0 and t.stdout.strip().endswith("PASS"), t.stdout + t.stderr
