from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from needled import config

REPO = Path(__file__).resolve().parents[2]


def _cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "needled", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=60,
    )


def test_default_config_loads_in_simulation() -> None:
    cfg, path = config.load(REPO / "config.toml")
    assert cfg.sim.enabled
    assert cfg.api.host == "127.0.0.1"
    assert path == (REPO / "config.toml").resolve()
    # relative journal path is anchored to the config file's folder, not the cwd
    assert cfg.journal.path == (REPO / "var/journal.sqlite3").resolve()


def test_unknown_key_is_refused_with_its_name() -> None:
    with pytest.raises(config.ConfigError, match=r"api\.colour: unknown key"):
        config.parse({"api": {"colour": "red"}})


def test_out_of_range_value_names_key_and_value() -> None:
    with pytest.raises(config.ConfigError) as info:
        config.parse({"api": {"port": 70000}})
    assert "api.port = 70000" in str(info.value)


def test_true_or_false_for_a_number_is_refused_at_any_depth() -> None:
    # TOML's true read as 1: a move rate of one step a second, a camera at (1, 0, 450).
    with pytest.raises(config.ConfigError) as info:
        config.parse(
            {
                "procedure": {"move_rate_hz": True},
                "sim": {"camera": {"position_mm": [True, False, 450.0]}},
            }
        )
    text = str(info.value)
    assert "procedure.move_rate_hz = True: Value error, a number, not true or false" in text
    assert "sim.camera.position_mm" in text and "2 invalid" in text
    # A switch is still a switch.
    assert config.parse({"view": {"enabled": False}}).view.enabled is False


def test_bad_token_hash_refused() -> None:
    with pytest.raises(config.ConfigError, match=r"auth\.tokens\.0\.sha256"):
        config.parse({"auth": {"tokens": [{"role": "clinician", "sha256": "abc"}]}})


def test_unknown_role_refused() -> None:
    with pytest.raises(config.ConfigError, match=r"auth\.tokens\.0\.role"):
        config.parse({"auth": {"tokens": [{"role": "janitor", "sha256": "a" * 64}]}})


def test_config_is_immutable() -> None:
    cfg = config.parse({})
    with pytest.raises(ValueError):
        cfg.api.port = 1  # type: ignore[misc]


def test_check_config_cli_ok() -> None:
    res = _cli("check-config", "config.toml")
    assert res.returncode == 0, res.stderr
    assert "config OK" in res.stdout and "simulation" in res.stdout


def test_check_config_cli_exit_2_names_key_value_and_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[api]\nport = 99999\n[vision]\nfoo = 1\n")
    res = _cli("check-config", str(bad))
    assert res.returncode == 2
    assert str(bad) in res.stderr
    assert "api.port = 99999" in res.stderr
    assert "vision.foo: unknown key" in res.stderr


def test_check_config_cli_not_toml(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[api\n")
    res = _cli("check-config", str(bad))
    assert res.returncode == 2 and "not valid TOML" in res.stderr


def test_env_var_selects_file(tmp_path: Path) -> None:
    bad = tmp_path / "env.toml"
    bad.write_text("[daemon]\nlog_level = 'CHATTY'\n")
    import os

    env = {**os.environ, config.ENV_VAR: str(bad)}
    res = _cli("check-config", env=env)
    assert res.returncode == 2 and "daemon.log_level" in res.stderr


def test_version_flag() -> None:
    res = _cli("--version")
    assert res.returncode == 0 and res.stdout.startswith("needled ")
