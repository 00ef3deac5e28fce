from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from needled.journal import DEFAULT_QUERY_LIMIT, Journal, JournalError, JournalStore

CHILD = r"""
import sys
from needled.journal import JournalStore
store = JournalStore(sys.argv[1]); store.open()
n = 0
while True:  # append forever; each printed id is an acknowledgement to the parent
    rid = store.append("command.test", {"n": n, "pad": "x" * 200}, source="child")
    print(rid, flush=True)
    n += 1
"""


def test_the_json_page_is_the_page_of_records(tmp_path: Path) -> None:
    """The REST page built from the stored payload text says what the decoded records say:
    nested payloads, text beyond ASCII and needing escapes, floats, a full page's cursor."""
    import json

    from needled.api.routes.journal import JournalPage, JournalRecord

    store = JournalStore(tmp_path / "j.sqlite3")
    store.open()
    payloads = [
        {"to": "READY", "nested": {"a": [1, 2.5, None, True], "b": {"c": "d"}}},
        {"reason": 'quote " backslash \\ tab \t newline \n', "µ": "Ω 日本"},
        {"x": 1e-300, "y": -0.0, "z": 12345678901234567890},
        {},
    ]
    for k, p in enumerate(payloads):
        store.append(f"kind.k{k}", p, source='sö"urce')
    for kwargs in ({}, {"limit": 2}, {"after_id": 2, "limit": 2}, {"kind": "kind.k1"}):
        rows = store.query(**kwargs)
        limit = kwargs.get("limit", DEFAULT_QUERY_LIMIT)
        expected = JournalPage(
            records=[JournalRecord(**r.as_dict()) for r in rows],
            next_after_id=rows[-1].id if len(rows) == limit else None,
        )
        got = json.loads(store.query_page_json(**kwargs))
        assert got == expected.model_dump(mode="json"), kwargs
        JournalPage.model_validate(got)
    assert json.loads(store.query_page_json(limit=2))["next_after_id"] == 2
    assert json.loads(store.query_page_json(after_id=4))["records"] == []


def test_append_query_by_kind_prefix_and_time(tmp_path: Path) -> None:
    store = JournalStore(tmp_path / "j.sqlite3")
    store.open()
    t0 = time.time()
    a = store.append("procedure.transition", {"to": "READY"})
    store.append("procedure_other", {"x": 1})  # not under the "procedure." prefix
    b = store.append("fault", {"reason": "x"}, durable=False)
    assert [r.id for r in store.query(kind="procedure")] == [a]
    assert [r.id for r in store.query(kind="fault")] == [b]
    assert store.query(kind="procedure.transition")[0].payload == {"to": "READY"}
    assert len(store.query(since_unix_s=t0 - 1, until_unix_s=time.time() + 1)) == 3
    assert store.query(since_unix_s=time.time() + 100) == []
    assert [r.id for r in store.query(after_id=a, limit=1)] == [a + 1]
    assert [r.id for r in store.iter_all(batch=2)] == [1, 2, 3]
    store.close()


def test_journal_is_append_only_at_database_level(tmp_path: Path) -> None:
    store = JournalStore(tmp_path / "j.sqlite3")
    store.open()
    store.append("command.x", {})
    with pytest.raises(sqlite3.IntegrityError, match="append-only"):
        store.conn.execute("UPDATE records SET kind='y'")
    with pytest.raises(sqlite3.IntegrityError, match="append-only"):
        store.conn.execute("DELETE FROM records")
    assert store.count() == 1


def test_bad_kind_and_nan_payload_refused_and_nothing_written(tmp_path: Path) -> None:
    store = JournalStore(tmp_path / "j.sqlite3")
    store.open()
    with pytest.raises(ValueError, match="dotted lower-case"):
        store.append("Bad Kind", {})
    with pytest.raises(ValueError):
        store.append("command.x", {"depth_mm": float("nan")})
    assert store.count() == 0


def test_wal_mode_and_schema_version_checked(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite3"
    store = JournalStore(path)
    store.open()
    assert store.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    store.conn.execute("DROP TRIGGER records_no_update")  # simulate an old/foreign file
    store.conn.execute("INSERT OR REPLACE INTO meta VALUES ('schema_version', '99')")
    store.close()
    with pytest.raises(JournalError, match="schema version 99"):
        JournalStore(path).open()


@pytest.mark.asyncio
async def test_async_journal_round_trip(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "sub" / "j.sqlite3")  # parent folder is created
    await journal.start()
    ids = [await journal.append("command.move", {"i": i}) for i in range(5)]
    assert ids == [1, 2, 3, 4, 5]
    records = await journal.query(kind="command")
    assert [r.payload["i"] for r in records] == list(range(5))
    assert await journal.count() == 5
    await journal.stop()
    with pytest.raises(JournalError):
        await journal.append("command.move", {})


@pytest.mark.asyncio
async def test_thread_init_runs_on_the_writer_and_on_the_reader(tmp_path: Path) -> None:
    # The daemon joins both to its real-time priority: a reader left at normal priority
    # held the GIL while preempted, and the real-time loop thread waited for it.
    started: list[str] = []
    journal = Journal(
        tmp_path / "j.sqlite3", thread_init=lambda: started.append(threading.current_thread().name)
    )
    await journal.start()
    try:
        await journal.append("command.move", {"i": 1})
        assert [r.payload["i"] for r in await journal.query(kind="command")] == [1]
    finally:
        await journal.stop()
    assert sorted(n.rsplit("_", 1)[0] for n in started) == ["journal", "journal-read"]


def test_acknowledged_records_survive_sigkill(tmp_path: Path) -> None:
    """A writer killed with SIGKILL mid-stream loses nothing it had acknowledged."""
    path = tmp_path / "j.sqlite3"
    repo = Path(__file__).resolve().parents[2]
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=repo,
        env={**os.environ, "PYTHONPATH": str(repo)},
    )
    assert child.stdout is not None
    acked: list[int] = []
    try:
        while len(acked) < 300:
            line = child.stdout.readline()
            assert line, "child died before acknowledging 300 records"
            acked.append(int(line))
    finally:
        os.kill(child.pid, signal.SIGKILL)  # mid-stream: the child is inside a write
        child.wait(10)
    assert child.returncode == -signal.SIGKILL
    store = JournalStore(path)
    store.open()
    assert store.integrity_ok()
    present = {r.id for r in store.iter_all()}
    assert set(acked) <= present
    assert acked == list(range(1, len(acked) + 1))  # acknowledged in order, no gaps
    store.close()


@pytest.mark.asyncio
async def test_an_append_does_not_queue_behind_readers(tmp_path: Path) -> None:
    """Reads have their own thread and connection: an append (a STOP's acknowledgement)
    issued behind 40 page reads completes before most of them, and they all see it."""
    import asyncio

    j = Journal(tmp_path / "j.sqlite3")
    await j.start()
    try:
        for i in range(300):
            await j.append("command.test", {"i": i, "pad": "x" * 300}, durable=False)
        done: list[str] = []

        async def read(k: int) -> None:
            await j.query(limit=1000)
            done.append(f"read{k}")

        async def write() -> None:
            await j.append("stop.request", {"interface": "test"})
            done.append("append")

        reads = [asyncio.create_task(read(k)) for k in range(40)]
        await asyncio.sleep(0)  # the reads are submitted first
        await asyncio.gather(write(), *reads)
        assert done.index("append") < 20, done  # was 40: after every read, on one thread
        assert (await j.last("stop.request")) is not None
    finally:
        await j.stop()


@pytest.mark.asyncio
async def test_appends_that_arrive_together_share_a_commit(tmp_path: Path) -> None:
    """Group commit: a crowd's appends wait for one fsync together, each caller told only
    once its own record is committed, ids in submission order; a bad record is refused
    alone, before it can share (and sink) a transaction."""
    import asyncio
    import math

    j = Journal(tmp_path / "j.sqlite3")
    await j.start()
    try:
        commits0 = j.commits
        jobs = [j.append("command.test", {"i": i}) for i in range(50)]
        bad = j.append("command.test", {"x": math.nan})  # not JSON: refused by itself
        more = [j.append("command.test", {"i": 50 + i}) for i in range(10)]
        results = await asyncio.gather(*jobs, bad, *more, return_exceptions=True)
        ids = [r for r in results if isinstance(r, int)]
        errors = [r for r in results if isinstance(r, Exception)]
        assert len(ids) == 60 and ids == sorted(ids) and len(set(ids)) == 60
        assert len(errors) == 1 and isinstance(errors[0], ValueError), errors
        shared = j.commits - commits0
        assert 1 <= shared < 60, shared  # one per append before
        records = await j.query(kind="command.test", limit=100)
        assert [r.payload["i"] for r in records] == list(range(60))
    finally:
        await j.stop()


@pytest.mark.asyncio
async def test_a_failing_journal_is_told_once_per_outage(tmp_path: Path) -> None:
    """A write that fails reaches the daemon's on_failure (it latches FAULT), once an outage:
    the fault's own record failing too does not loop; a success ends the outage."""
    failures: list[str] = []
    j = Journal(tmp_path / "j.sqlite3", on_failure=failures.append)
    await j.start()
    try:
        await j.append("command.test", {"i": 0})
        await j._run(j._store.close)  # the writer's connection gone, as a failed disk
        for i in (1, 2):
            with pytest.raises(JournalError, match="not open"):
                await j.append("command.test", {"i": i})
        assert len(failures) == 1 and "journal append of 'command.test' failed" in failures[0]
        await j._run(j._store.open)
        await j.append("command.test", {"i": 3})
        await j._run(j._store.close)
        with pytest.raises(JournalError):
            await j.append("fault.test", {})
        assert len(failures) == 2 and "'fault.test'" in failures[1]
        await j._run(j._store.open)
    finally:
        await j.stop()
    stopped: list[str] = []
    j2 = Journal(tmp_path / "j2.sqlite3", on_failure=stopped.append)
    with pytest.raises(JournalError, match="not started"):
        await j2.append("command.test", {})
    assert stopped and "not started" in stopped[0]
