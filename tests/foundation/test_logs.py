"""Log lines as journald reads them: priorities, and what is logged at which level."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import httpx
import pytest

from needled.logs import LogfmtFormatter, stderr_is_journal


def _record(level: int) -> logging.LogRecord:
    return logging.LogRecord("needled.x", level, __file__, 1, "motion lost", None, None)


def test_journald_gets_the_priority_prefix_and_a_terminal_does_not() -> None:
    fmt = LogfmtFormatter(priority_prefix=True)
    assert fmt.format(_record(logging.ERROR)).startswith("<3>ts=")
    assert fmt.format(_record(logging.WARNING)).startswith("<4>")
    assert fmt.format(_record(logging.INFO)).startswith("<6>")
    assert fmt.format(_record(logging.DEBUG)).startswith("<7>")
    assert LogfmtFormatter().format(_record(logging.ERROR)).startswith("ts=")


def test_journal_stream_must_name_this_stream(tmp_path: Path) -> None:
    with (tmp_path / "out").open("w") as f:
        st = os.fstat(f.fileno())
        env = {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        assert stderr_is_journal(env, f.fileno())
        # Inherited by a process whose stderr went elsewhere: no prefix there.
        with (tmp_path / "other").open("w") as g:
            assert not stderr_is_journal(env, g.fileno())
        assert not stderr_is_journal({}, f.fileno())
        assert not stderr_is_journal({"JOURNAL_STREAM": "garbage"}, f.fileno())


@pytest.mark.asyncio
async def test_served_requests_log_at_debug_refused_ones_at_info(
    client: httpx.AsyncClient, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.DEBUG, logger="needled.api"):
        await client.get("/api/v1/health")
        await client.get("/api/v1/procedure")  # no token: 401
    lines = {r.__dict__["status"]: r.levelno for r in caplog.records if r.msg == "request"}
    assert lines == {200: logging.DEBUG, 401: logging.INFO}, lines
