"""The simulator's world file is written off its MCU clock's loop, newest text first."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from needled.sim import paths
from needled.sim.paths import BackgroundWriter


def test_the_writer_keeps_the_newest_text_and_close_writes_what_is_pending(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "world.json"
    # A disk that holds each write until let go (an fsync on a busy disk): submissions
    # meanwhile return at once, and only the newest of them is written next.
    release = threading.Event()
    written: list[str] = []
    real = paths.write_atomic

    def slow_write(path: Path, text: str) -> None:
        release.wait(5.0)
        real(path, text)
        written.append(text)

    monkeypatch.setattr(paths, "write_atomic", slow_write)
    writer = BackgroundWriter(target)
    writer.start()
    writer.submit("first")
    for text in ("second", "third", "fourth"):
        writer.submit(text)  # never waits for the disk
    assert written == []
    release.set()
    writer.close()
    assert written[-1] == "fourth" and "second" not in written and "third" not in written
    assert target.read_text() == "fourth" and writer.failure is None


def test_a_writer_never_started_writes_on_close_and_a_failure_is_kept(tmp_path: Path) -> None:
    target = tmp_path / "world.json"
    writer = BackgroundWriter(target)
    writer.submit("only")
    writer.close()
    assert target.read_text() == "only"
    broken = BackgroundWriter(tmp_path / "missing" / "world.json")
    broken.start()
    broken.submit("x")
    broken.close()
    assert broken.failure is not None and "missing" in broken.failure
