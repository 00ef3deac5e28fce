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
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict, Unpack

SCHEMA_VERSION = 1


class QueryFilters(TypedDict, total=False):
    """Which records a query returns, in id order (every one by default, up to ``limit``).
    ``kind`` matches exactly or as a dotted prefix (``procedure``)."""

    since_unix_s: float | None
    until_unix_s: float | None
    kind: str | None
    after_id: int
    limit: int


DEFAULT_QUERY_LIMIT = 1000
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


def encode(kind: str, payload: dict[str, Any]) -> str:
    """A record's payload as stored, after checking its kind (ValueError for either)."""
    if not _KIND_RE.match(kind):
        raise ValueError(f"journal kind {kind!r} must be dotted lower-case words")
    return json.dumps(payload, separators=(",", ":"), allow_nan=False, default=str)


@dataclass
class _Pending:
    """An append waiting for the writer: its row and the future its caller awaits."""

    row: tuple[str, str, str]
    durable: bool
    done: asyncio.Future[int]


class JournalStore:
    """One SQLite connection; not thread-safe by itself (``Journal`` serialises access)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._conn: sqlite3.Connection | None = None
        self._sync_full = True
        self.commits = 0  # transactions committed by append_many (each one fsync if durable)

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
        """Append one record and return its id once committed (fsynced when ``durable``).
        NORMAL in WAL mode survives a process crash but not a power cut: good enough for
        high-rate telemetry, never for a record that acknowledges a command."""
        return self.append_many([(kind, source, encode(kind, payload))], durable)[0]

    def append_many(self, rows: list[tuple[str, str, str]], durable: bool) -> list[int]:
        """Append (kind, source, JSON payload) rows in one transaction: one commit (one WAL
        fsync when ``durable``) for all of them. All or none."""
        now = time.time()
        ids: list[int] = []
        try:
            if durable != self._sync_full:
                self.conn.execute(f"PRAGMA synchronous={'FULL' if durable else 'NORMAL'}")
                self._sync_full = durable
            self.conn.execute("BEGIN IMMEDIATE")
            try:
                for kind, source, body in rows:
                    cur = self.conn.execute(
                        "INSERT INTO records (time_unix_s, kind, source, payload) "
                        "VALUES (?, ?, ?, ?)",
                        (now, kind, source, body),
                    )
                    assert cur.lastrowid is not None
                    ids.append(int(cur.lastrowid))
                self.conn.execute("COMMIT")
            except BaseException:
                if self.conn.in_transaction:
                    self.conn.execute("ROLLBACK")
                raise
        except sqlite3.Error as exc:
            raise JournalError(f"{self.path}: append failed: {exc}") from exc
        self.commits += 1
        return ids

    def query(self, **filters: Unpack[QueryFilters]) -> list[Record]:
        """Records in id order (:class:`QueryFilters`)."""
        return [Record(r[0], r[1], r[2], r[3], json.loads(r[4])) for r in self._rows(**filters)]

    def query_page_json(self, **filters: Unpack[QueryFilters]) -> bytes:
        """The records :meth:`query` returns for the same filters, as the REST API's page,
        in JSON: ``{"records": [{id, time_unix_s, kind, source, payload}, ...],
        "next_after_id"}`` (the last id when the page is full, else null). Each payload goes
        out as the JSON text it was stored as (written by ``_encode``: valid JSON, no NaN),
        not decoded here and encoded again on the event loop, where 50 clients polling a
        page cost the loop its rounds (``needled bench abuse``)."""
        rows = self._rows(**filters)
        records = ",".join(
            f'{{"id":{r[0]},"time_unix_s":{json.dumps(float(r[1]))},"kind":{json.dumps(r[2])},'
            f'"source":{json.dumps(r[3])},"payload":{r[4]}}}'
            for r in rows
        )
        full = len(rows) == filters.get("limit", DEFAULT_QUERY_LIMIT)
        after = str(rows[-1][0]) if full else "null"
        return f'{{"records":[{records}],"next_after_id":{after}}}'.encode()

    def _rows(
        self,
        *,
        since_unix_s: float | None = None,
        until_unix_s: float | None = None,
        kind: str | None = None,
        after_id: int = 0,
        limit: int = DEFAULT_QUERY_LIMIT,
    ) -> list[tuple[Any, ...]]:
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
        rows: list[tuple[Any, ...]] = self.conn.execute(
            f"SELECT id, time_unix_s, kind, source, payload FROM records "
            f"WHERE {' AND '.join(clauses)} ORDER BY id LIMIT ?",
            args,
        ).fetchall()
        return rows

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
        thread_init: Callable[[], None] | None = None,
    ) -> None:
        """``thread_init``: run first on the writer's thread and on the reader's (the
        daemon's join its control loop's real-time priority: see needled.realtime)."""
        self.path = Path(path)
        self._thread_init = thread_init
        self._store = JournalStore(self.path)
        self._reader = JournalStore(self.path)
        self._executor: ThreadPoolExecutor | None = None
        self._read_executor: ThreadPoolExecutor | None = None
        self.appended = 0
        # Told (on the loop) when an append fails after one that succeeded: the daemon
        # latches FAULT. Edge-triggered, so the fault's own record failing does not loop.
        self.on_failure = on_failure
        self._failing = False
        # Appends waiting for the writer's next commit (see append); the flag says a drain
        # is already on the writer's queue to take them.
        self._queue: list[_Pending] = []
        self._queue_lock = threading.Lock()
        self._drain_queued = False

    async def start(self) -> None:
        # The writer is on the STOP path (its record is acknowledged once durable): a control
        # thread. So is the reader, though it only serves queries: it builds their pages in
        # Python, holding the GIL, and at normal priority the kernel could preempt it there
        # for any other process, while the real-time loop thread waited for the GIL it held
        # (priority inversion). Measured under `needled bench abuse`'s crowd (diag, loop
        # iterations with over 4 ms of callbacks, 15 s): 3.4-5.6 s of such callbacks, the
        # loop thread on the CPU for 2.4-2.8 s of them; with the reader here, 3.3-3.8 s and
        # 2.9-3.2 s.
        self._executor = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="journal", initializer=self._thread_init
        )
        self._read_executor = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="journal-read", initializer=self._thread_init
        )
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
        """Append one record; return its id once committed (fsynced when ``durable``).

        Group commit: appends that arrive while the writer is committing wait for the next
        commit together, one fsync for all of them. A STOP's records (the latched
        transition, the request, the shutdown) were three fsyncs one after another (up to
        48 ms each on this VM's disk); a crowd's commands each waited for every fsync before
        theirs. Each caller still hears only once its own record is durable, in submission
        order. A bad kind or payload is refused here, before it can share a transaction."""
        body = encode(kind, payload)
        try:
            record_id = await asyncio.shield(self._queued((kind, source, body), durable))
        except (JournalError, OSError, sqlite3.Error) as exc:
            if not self._failing and self.on_failure is not None:
                self.on_failure(f"journal append of {kind!r} failed: {exc}")
            self._failing = True
            raise
        self._failing = False
        self.appended += 1
        return int(record_id)

    def _queued(self, row: tuple[str, str, str], durable: bool) -> asyncio.Future[int]:
        """The row queued for the writer's next commit; the future says how it went."""
        if self._executor is None:
            raise JournalError("journal is not started")
        loop = asyncio.get_running_loop()
        item = _Pending(row, durable, loop.create_future())
        with self._queue_lock:
            self._queue.append(item)
            submit, self._drain_queued = not self._drain_queued, True
        if submit:
            # Its errors reach the callers through their futures, never through this one.
            loop.run_in_executor(self._executor, self._drain, loop)
        return item.done

    def _drain(self, loop: asyncio.AbstractEventLoop) -> None:
        """On the writer's thread: commit every append queued so far in one transaction
        (durable if any of them asks), then tell each caller."""
        with self._queue_lock:
            batch, self._queue = self._queue, []
            self._drain_queued = False
        if not batch:
            return
        try:
            ids = self._store.append_many(
                [p.row for p in batch], durable=any(p.durable for p in batch)
            )
        except Exception as exc:  # every record of the transaction is refused with it
            for p in batch:
                loop.call_soon_threadsafe(_settle, p.done, None, exc)
            return
        for p, record_id in zip(batch, ids, strict=True):
            loop.call_soon_threadsafe(_settle, p.done, record_id, None)

    @property
    def commits(self) -> int:
        """Transactions the writer has committed: fewer than appends where they shared."""
        return self._store.commits

    # Reads see every append that has returned (each commits before it returns).
    async def last(self, *kinds: str) -> Record | None:
        record: Record | None = await self._read(self._reader.last, kinds)
        return record

    async def query(self, **filters: Unpack[QueryFilters]) -> list[Record]:
        return list(await self._read(lambda: self._reader.query(**filters)))

    async def query_page_json(self, **filters: Unpack[QueryFilters]) -> bytes:
        """:meth:`JournalStore.query_page_json`, on the reader's thread."""
        return bytes(await self._read(lambda: self._reader.query_page_json(**filters)))

    async def count(self) -> int:
        return int(await self._read(self._reader.count))


def _settle(fut: asyncio.Future[int], record_id: int | None, exc: BaseException | None) -> None:
    if fut.done():  # its loop is shutting down; the record's fate is the commit's
        return
    if exc is not None:
        fut.set_exception(exc)
    else:
        assert record_id is not None
        fut.set_result(record_id)


async def _on(executor: ThreadPoolExecutor | None, fn: Any, *args: Any) -> Any:
    """``fn(*args)`` on the journal's ``executor`` (its writer's or its reader's thread)."""
    if executor is None:
        raise JournalError("journal is not started")
    return await asyncio.get_running_loop().run_in_executor(executor, fn, *args)
