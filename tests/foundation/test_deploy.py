"""`make install` staged into a folder (DESTDIR): the unit passes systemd-analyze verify, the
user and state folder are made by systemd's own tools, the udev rules name the MCU the
installed config uses, and the installed config is a hardware config preflight accepts but
for the hardware this machine lacks."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from needled import config, preflight

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def prefix(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An installed prefix as far as the staged files look: its needled (this Python's,
    so systemd-analyze finds an executable), its URDF and its panel."""
    where = tmp_path_factory.mktemp("opt") / "needled"
    (where / ".venv/bin").mkdir(parents=True)
    script = where / ".venv/bin/needled"
    script.write_text(f'#!/bin/sh\nexec {sys.executable} -m needled "$@"\n')
    script.chmod(0o755)
    for name in ("urdf", "static"):
        (where / name).symlink_to(REPO / name)
    return where


@pytest.fixture(scope="module")
def staged(tmp_path_factory: pytest.TempPathFactory, prefix: Path) -> Path:
    root = tmp_path_factory.mktemp("root")
    run = subprocess.run(
        ["make", "-s", "install", f"DESTDIR={root}", f"PREFIX={prefix}"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    return root


def test_the_unit_passes_systemd_analyze_verify(staged: Path, prefix: Path) -> None:
    units = staged / "etc/systemd/system"
    unit = (units / "needled.service").read_text()
    assert "@PREFIX@" not in unit and f"ExecStart={prefix}/.venv/bin/needled run" in unit
    for key in ("LimitNOFILE=", "OnFailure=needled-failed.service", "ProtectHome=true"):
        assert key in unit, key
    for key in ("PrivateTmp=true", "DevicePolicy=closed", "RestrictAddressFamilies="):
        assert key in unit, key
    verify = subprocess.run(
        ["systemd-analyze", "verify", units / "needled.service", units / "needled-failed.service"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert verify.returncode == 0, verify.stderr
    assert "needled" not in verify.stderr, verify.stderr  # no warning about our units


def test_the_user_and_its_state_folder_are_made(staged: Path) -> None:
    for tool in (
        ["systemd-sysusers", f"--root={staged}", "needled.conf"],
        ["systemd-tmpfiles", f"--root={staged}", "--create", "needled.conf"],
    ):
        res = subprocess.run(tool, capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, (tool, res.stderr)
    passwd = (staged / "etc/passwd").read_text()
    assert re.search(r"^needled:x:\d+:\d+:[^:]*:/var/lib/needled:", passwd, re.M), passwd
    groups = (staged / "etc/group").read_text()
    for group in ("dialout", "video"):  # the serial port's and the camera's
        assert re.search(rf"^{group}:x:\d+:.*\bneedled\b", groups, re.M), groups
    state = staged / "var/lib/needled"
    assert state.is_dir() and oct(state.stat().st_mode & 0o777) == "0o750"


def _rules(path: Path) -> list[dict[str, str]]:
    """Each rule as {key: value}: every token must be KEY op "value" with a known op."""
    rules = []
    for line in path.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        rule = {}
        for token in (t.strip() for t in line.split(",")):
            m = re.fullmatch(r'([A-Z_]+(?:\{[A-Za-z_]+\})?)(==|!=|\+=|=|:=)"([^"]*)"', token)
            assert m, f"not a udev key: {token!r} in {line!r}"
            rule[m.group(1) + ("" if m.group(2) in ("==", "!=") else "=")] = m.group(3)
        rules.append(rule)
    return rules


def test_udev_gives_the_mcu_the_name_the_config_uses(staged: Path) -> None:
    rules = _rules(staged / "etc/udev/rules.d/99-needled.rules")
    mcu = [r for r in rules if r.get("SUBSYSTEM") == "tty"]
    assert mcu and all(r["ENV{ID_MM_DEVICE_IGNORE}="] == "1" for r in mcu)
    cfg, _ = config.load(staged / "etc/needled/config.toml")
    assert {f"/dev/{r['SYMLINK=']}" for r in mcu} == {cfg.motion.port}
    assert any(r.get("ATTRS{idVendor}") == "8086" for r in rules)  # the RealSense


def test_the_installed_config_is_for_the_hardware(staged: Path, prefix: Path) -> None:
    path = staged / "etc/needled/config.toml"
    cfg, _ = config.load(path)
    assert not cfg.sim.enabled
    assert cfg.journal.path == Path("/var/lib/needled/journal.sqlite3")
    assert tomllib.loads(path.read_text())["kinematics"]["urdf_path"].startswith(str(prefix))
    problems = {p.key for p in preflight.check(cfg, path, probe_ports=False)}
    # Only what this machine lacks: the MCU (and pyrealsense2 unless installed).
    assert "motion.port" in problems
    assert problems <= {"motion.port", "vision.camera.type", "journal.path"}, problems
    res = subprocess.run(
        [sys.executable, "-m", "needled", "check-config", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and "/dev/needled-mcu" in res.stderr, shlex.quote(res.stderr)
