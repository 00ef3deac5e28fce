"""What `needled run` refuses before it starts, and `check-config` with it (issue 14): each
case is a config that used to pass check-config and then failed, or crippled, the run."""

from __future__ import annotations

import importlib.util
import json
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from needled import config, preflight

REPO = Path(__file__).resolve().parents[2]


def _cfg(tmp_path: Path, **sections: dict[str, Any]) -> tuple[config.Config, Path]:
    """config.toml as shipped, with a private journal, plus ``sections`` merged in."""
    import tomllib

    data = tomllib.loads((REPO / "config.toml").read_text())
    data["journal"] = {"path": str(tmp_path / "journal.sqlite3")}
    data["kinematics"]["urdf_path"] = str(REPO / "urdf/needle_robot.urdf")
    for name, values in sections.items():
        data.setdefault(name, {}).update(values)
    path = tmp_path / "needled.toml"
    return config.parse(data, path), path


def _keys(cfg: config.Config, path: Path, probe: bool = False) -> dict[str, str]:
    return {p.key: p.message for p in preflight.check(cfg, path, probe_ports=probe)}


def test_the_shipped_config_has_no_problem(tmp_path: Path) -> None:
    assert _keys(*_cfg(tmp_path)) == {}


def test_a_missing_urdf_is_refused(tmp_path: Path) -> None:
    problems = _keys(*_cfg(tmp_path, kinematics={"urdf_path": "nowhere/robot.urdf"}))
    assert "no such file" in problems["kinematics.urdf_path"]


@pytest.mark.parametrize(
    "where,why",
    [
        ("/proc/needled/journal.sqlite3", "nothing can be created in /proc"),  # root too
        ("{tmp}", "not a file"),  # a folder where the file should be
    ],
)
def test_an_unusable_journal_path_is_refused(tmp_path: Path, where: str, why: str) -> None:
    problems = _keys(*_cfg(tmp_path, journal={"path": where.format(tmp=tmp_path)}))
    assert why in problems["journal.path"], problems


def test_listeners_on_one_port_are_refused(tmp_path: Path) -> None:
    problems = _keys(*_cfg(tmp_path, igtl={"port": 8470}))
    assert "also api.port" in problems["igtl.port"]


def test_a_port_in_use_is_refused(tmp_path: Path) -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        problems = _keys(*_cfg(tmp_path, view={"port": port}), probe=True)
    # viser would have moved to the next port without a word, /status naming this one.
    assert "in use" in problems["view.port"], problems


def test_hardware_needs_its_device_and_extras(tmp_path: Path) -> None:
    cfg, path = _cfg(tmp_path, sim={"enabled": False}, motion={"port": str(tmp_path / "ttyACM9")})
    problems = _keys(cfg, path)
    assert "no such device" in problems["motion.port"]
    if importlib.util.find_spec("pyrealsense2") is None:
        assert "pyrealsense2" in problems["vision.camera.type"]
    # In simulation the simulator is the MCU and the camera: neither is asked for.
    assert "motion.port" not in _keys(*_cfg(tmp_path, motion={"port": "/dev/nothing"}))


def test_no_tokens_is_refused(tmp_path: Path) -> None:
    cfg, path = _cfg(tmp_path)
    bare = cfg.model_copy(update={"auth": config.AuthConfig()})
    assert "not even STOP" in _keys(bare, path)["auth.tokens"]


def test_development_tokens_beyond_loopback_only_when_allowed(tmp_path: Path) -> None:
    problems = _keys(*_cfg(tmp_path, api={"host": "0.0.0.0"}))
    assert "development token" in problems["auth.tokens"], problems
    allowed = _cfg(tmp_path, api={"host": "0.0.0.0"}, auth={"allow_development_tokens": True})
    assert "auth.tokens" not in _keys(*allowed)
    assert "auth.tokens" not in _keys(*_cfg(tmp_path, api={"host": "::1"}))


def test_a_broken_camera_calibration_file_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "camera.json"
    bad.write_text(json.dumps({"version": 1}))
    problems = _keys(*_cfg(tmp_path, vision={"camera": {"calibration_path": str(bad)}}))
    assert str(bad) in problems["vision.camera.calibration_path"]


def test_static_dir_is_relative_to_the_config_file(tmp_path: Path) -> None:
    cfg, _ = _cfg(tmp_path)
    assert cfg.api.static_dir == (tmp_path / "static").resolve()


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "needled", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )


def test_run_refuses_before_starting_and_takes_config_after_the_command(
    tmp_path: Path,
) -> None:
    text = (REPO / "config.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(
        text.replace('urdf_path = "urdf/needle_robot.urdf"', 'urdf_path = "missing.urdf"')
    )
    for args in (("run", "--config", str(bad)), ("--config", str(bad), "run")):
        res = _cli(*args)
        assert res.returncode == 2, (args, res.stderr[-800:])
        assert "kinematics.urdf_path" in res.stderr and "missing.urdf" in res.stderr
        assert "needled ready" not in res.stderr  # refused before anything started
    res = _cli("check-config", "--config", str(bad))
    assert res.returncode == 2 and "kinematics.urdf_path" in res.stderr


def test_nan_in_a_config_number_is_refused(tmp_path: Path) -> None:
    text = (REPO / "config.toml").read_text()
    assert "position_mm = [40.0," in text
    bad = tmp_path / "nan.toml"
    bad.write_text(text.replace("position_mm = [40.0,", "position_mm = [nan,", 1))
    res = _cli("check-config", str(bad))
    assert res.returncode == 2 and "finite number" in res.stderr, res.stderr


@pytest.mark.asyncio
async def test_a_journal_that_cannot_open_is_the_error_reported(tmp_path: Path) -> None:
    """It was buried: the stop path's "journal is not open" replaced it."""
    from needled.daemon import Daemon
    from needled.journal import JournalError

    cfg, path = _cfg(tmp_path, journal={"path": "/proc/needled/journal.sqlite3"})
    with pytest.raises(JournalError, match="cannot create its folder"):
        await Daemon(cfg, config_path=path).run_until_stopped()


def test_a_replay_camera_needs_its_recording(tmp_path: Path) -> None:
    def replay(path: Path) -> dict[str, object]:
        cfg, conf = _cfg(
            tmp_path, sim={"enabled": False}, motion={"port": str(tmp_path / "ttyACM9")}
        )
        cam = cfg.vision.camera.model_copy(update={"type": "replay", "replay_path": str(path)})
        return _keys(
            cfg.model_copy(update={"vision": cfg.vision.model_copy(update={"camera": cam})}), conf
        )

    assert "no such recording" in replay(tmp_path / "gone.db3")["vision.camera.replay_path"]
    (tmp_path / "here.db3").write_bytes(b"")
    here = replay(tmp_path / "here.db3")
    if importlib.util.find_spec("pyrealsense2") is None:
        assert "pyrealsense2" in here["vision.camera.replay_path"]
    else:
        assert "vision.camera.replay_path" not in here
