"""Append-only SQLite journal of everything that matters clinically.

Commands, plans, approvals, state transitions, calibration and registration results, faults and
final needle positions are appended here. The file is in WAL mode; a record that acknowledges a
command is committed with ``synchronous=FULL`` (the WAL is fsynced) *before* the caller is told it
is stored, so a crash or a power loss never loses an acknowledged record. Triggers make the table
append-only at the database level, not just by convention.

``JournalStore`` is the synchronous core (one connection, one thread). ``Journal`` is the daemon's
async face: every call runs on one dedicated writer thread so the event loop never waits on disk.
"""

from __future__ import annotations

import asyncio
import json
import re
import sqlite3
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SCHEMA_VERSION = 1
_KIND_RE = re.compile(r"^[a-z][a-z0-9_]*(\.[a-z0-9_]+)*$")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS records (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time_unix_s REAL NOT NULL,
    kind TEXT NOT NULL,
    source TEXT NOT NULL,
    payload TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS records_time ON records (time_unix_s);
CREATE INDEX IF NOT EXISTS records_kind_time ON records (kind, time_unix_s);
CREATE TRIGGER IF NOT EXISTS records_no_update BEFORE UPDATE ON records
BEGIN SELECT RAISE(ABORT, 'journal is append-only'); END;
CREATE TRIGGER IF NOT EXISTS records_no_delete BEFORE DELETE ON records
BEGIN SELECT RAISE(ABORT, 'journal is append-only'); END;
"""


class JournalError(Exception):
    """The journal cannot be opened or written; the daemon treats this as a fault."""


@dataclass(frozen=True)
class Record:
    id: int
    time_unix_s: float
    kind: str
    source: str
    payload: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "time_unix_s": self.time_unix_s,
            "kind": self.kind,
            "source": self.source,
            "payload": self.payload,
        }


class JournalStore:
    """One SQLite connection; not thread-safe by itself (``Journal`` serialises access)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._conn: sqlite3.Connection | None = None
        self._sync_full = True

    def open_reader(self) -> None:
        """A read-only connection to a journal the writer has opened (WAL: it reads every
        committed record without ever waiting for, or holding up, the writer)."""
        try:
            conn = sqlite3.connect(
                f"file:{self.path}?mode=ro", uri=True, isolation_level=None, check_same_thread=False
            )
            conn.execute("SELECT 1 FROM records LIMIT 1").fetchall()
        except sqlite3.Error as exc:
            raise JournalError(f"{self.path}: cannot open journal for reading: {exc}") from exc
        self._conn = conn

    def open(self) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise JournalError(f"{self.path}: cannot create its folder: {exc.strerror}") from exc
        try:
            # check_same_thread=False: the connection is created on the caller's thread but
            # then used only by the single writer thread of ``Journal``.
            conn = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise JournalError(f"{self.path}: WAL mode refused (got {mode!r})")
            conn.execute("PRAGMA synchronous=FULL")
            conn.executescript(_SCHEMA)
            row = conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if row is None:
                conn.execute(
                    "INSERT INTO meta (key, value) VALUES ('schema_version', ?)",
                    (str(SCHEMA_VERSION),),
                )
            elif int(row[0]) != SCHEMA_VERSION:
                raise JournalError(
                    f"{self.path}: schema version {row[0]}, this needled reads {SCHEMA_VERSION}"
                )
        except sqlite3.Error as exc:
            raise JournalError(f"{self.path}: cannot open journal: {exc}") from exc
        self._conn = conn

    @property
    def is_open(self) -> bool:
        return self._conn is not None

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    @property
    def conn(self) -> sqlite3.Connection:
        if self._conn is None:
            raise JournalError("journal is not open")
        return self._conn

    def append(
        self, kind: str, payload: dict[str, Any], source: str = "daemon", durable: bool = True
    ) -> int:
        """Append one record and return its id once committed (fsynced when ``durable``)."""
        if not _KIND_RE.match(kind):
            raise ValueError(f"journal kind {kind!r} must be dotted lower-case words")
        body = json.dumps(payload, separators=(",", ":"), allow_nan=False, default=str)
        if durable != self._sync_full:
            # NORMAL in WAL mode survives a process crash but not a power cut: good enough
            # for high-rate telemetry, never for a record that acknowledges a command.
            self.conn.execute(f"PRAGMA synchronous={'FULL' if durable else 'NORMAL'}")
            self._sync_full = durable
        try:
            cur = self.conn.execute(
                "INSERT INTO records (time_unix_s, kind, source, payload) VALUES (?, ?, ?, ?)",
                (time.time(), kind, source, body),
            )
        except sqlite3.Error as exc:
            raise JournalError(f"{self.path}: append failed: {exc}") from exc
        assert cur.lastrowid is not None
        return int(cur.lastrowid)

    def query(
        self,
        since_unix_s: float | None = None,
        until_unix_s: float | None = None,
        kind: str | None = None,
        after_id: int = 0,
        limit: int = 1000,
    ) -> list[Record]:
        """Records in id order. ``kind`` matches exactly or as a dotted prefix (``procedure``)."""
        clauses = ["id > ?"]
        args: list[Any] = [after_id]
        if since_unix_s is not None:
            clauses.append("time_unix_s >= ?")
            args.append(since_unix_s)
        if until_unix_s is not None:
            clauses.append("time_unix_s <= ?")
            args.append(until_unix_s)
        if kind is not None:
            clauses.append("(kind = ? OR kind LIKE ? ESCAPE '\\')")
            escaped = kind.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
            args += [kind, escaped + ".%"]
        args.append(limit)
        rows = self.conn.execute(
            f"SELECT id, time_unix_s, kind, source, payload FROM records "
            f"WHERE {' AND '.join(clauses)} ORDER BY id LIMIT ?",
            args,
        ).fetchall()
        return [Record(r[0], r[1], r[2], r[3], json.loads(r[4])) for r in rows]

    def last(self, kinds: tuple[str, ...]) -> Record | None:
        """The newest record of one of ``kinds`` (exact kinds), or None."""
        marks = ",".join("?" for _ in kinds)
        row = self.conn.execute(
            f"SELECT id, time_unix_s, kind, source, payload FROM records "
            f"WHERE kind IN ({marks}) ORDER BY id DESC LIMIT 1",
            kinds,
        ).fetchone()
        return None if row is None else Record(row[0], row[1], row[2], row[3], json.loads(row[4]))

    def iter_all(self, batch: int = 1000) -> Iterator[Record]:
        after = 0
        while True:
            rows = self.query(after_id=after, limit=batch)
            if not rows:
                return
            yield from rows
            after = rows[-1].id

    def count(self) -> int:
        return int(self.conn.execute("SELECT COUNT(*) FROM records").fetchone()[0])

    def integrity_ok(self) -> bool:
        return self.conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


class Journal:
    """Async journal: appends on one dedicated writer thread, in submission order; reads on a
    thread and connection of their own, so a crowd of readers (panels, planning clients
    paging the journal) never queues in front of an append that acknowledges a command
    (on one thread, an append sent behind 40 page reads finished after all of them)."""

    def __init__(
        self,
        path: Path,
        on_failure: Callable[[str], None] | None = None,
        writer_thread_init: Callable[[], None] | None = None,
    ) -> None:
        """``writer_thread_init``: run first on the writer's thread (the daemon's joins its
        control loop's real-time priority: see needled.realtime)."""
        self.path = Path(path)
        self._writer_thread_init = writer_thread_init
        self._store = JournalStore(self.path)
        self._reader = JournalStore(self.path)
        self._executor: ThreadPoolExecutor | None = None
        self._read_executor: ThreadPoolExecutor | None = None
        self.appended = 0
        # Told (on the loop) when an append fails after one that succeeded: the daemon
        # latches FAULT. Edge-triggered, so the fault's own record failing does not loop.
        self.on_failure = on_failure
        self._failing = False

    async def start(self) -> None:
        # The writer is on the STOP path (its record is acknowledged once durable): a control
        # thread. The reader serves queries, at normal priority.
        self._executor = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="journal", initializer=self._writer_thread_init
        )
        self._read_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="journal-read")
        try:
            await self._run(self._store.open)
            await self._read(self._reader.open_reader)
        except BaseException:
            for ex in (self._executor, self._read_executor):
                ex.shutdown(wait=False)
            self._executor = self._read_executor = None
            raise

    @property
    def is_open(self) -> bool:
        """Started and open: appends can succeed."""
        return self._executor is not None and self._store.is_open

    async def stop(self) -> None:
        if self._executor is None:
            return
        if self._read_executor is not None:
            await self._read(self._reader.close)
            self._read_executor.shutdown(wait=True)
            self._read_executor = None
        await self._run(self._store.close)
        self._executor.shutdown(wait=True)
        self._executor = None

    async def _run(self, fn: Any, *args: Any) -> Any:
        return await _on(self._executor, fn, *args)

    async def _read(self, fn: Any, *args: Any) -> Any:
        return await _on(self._read_executor, fn, *args)

    async def append(
        self, kind: str, payload: dict[str, Any], source: str = "daemon", durable: bool = True
    ) -> int:
        try:
            record_id = await self._run(self._store.append, kind, payload, source, durable)
        except (JournalError, OSError, sqlite3.Error) as exc:
            if not self._failing and self.on_failure is not None:
                self.on_failure(f"journal append of {kind!r} failed: {exc}")
            self._failing = True
            raise
        self._failing = False
        self.appended += 1
        return int(record_id)

    # Reads see every append that has returned (each commits before it returns).
    async def last(self, *kinds: str) -> Record | None:
        record: Record | None = await self._read(self._reader.last, kinds)
        return record

    async def query(self, **kwargs: Any) -> list[Record]:
        return list(await self._read(lambda: self._reader.query(**kwargs)))

    async def count(self) -> int:
        return int(await self._read(self._reader.count))


async def _on(executor: ThreadPoolExecutor | None, fn: Any, *args: Any) -> Any:
    """``fn(*args)`` on the journal's ``executor`` (its writer's or its reader's thread)."""
    if executor is None:
        raise JournalError("journal is not started")
    return await asyncio.get_running_loop().run_in_executor(executor, fn, *args)
