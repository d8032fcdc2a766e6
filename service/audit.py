"""The audit log: every change of priorities, context, pin, policy, archive and every e-stop.

SQLite in WAL mode with synchronous=FULL: a record is on disk when `record`
returns, so the log survives SIGKILL. Writes go through a single worker thread
so the event loop never waits on the disk.

Fail closed: a write that does not reach the disk raises `AuditUnavailableError`,
and the caller refuses the change it was about to make (service/runtime.py).

Tamper-evident: each row carries `hash`, the SHA-256 of the previous row's hash
and this row's canonical content (`canonical`), so editing or deleting a row
breaks the chain from that row on. `verify` walks it; `apo-morl audit verify`
runs it from the command line. The chain detects changes made with the file
alone; someone who can rewrite the whole file can also recompute the chain, so
compare the head hash with a copy kept elsewhere (docs/service.md#audit-log).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import logging
import sqlite3
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

SCHEMA = """
CREATE TABLE IF NOT EXISTS audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    ts REAL NOT NULL,
    actor TEXT NOT NULL,
    role TEXT NOT NULL,
    interface TEXT NOT NULL,
    action TEXT NOT NULL,
    old TEXT,
    new TEXT,
    detail TEXT,
    hash TEXT
);
CREATE INDEX IF NOT EXISTS audit_ts ON audit(ts);
"""
COLUMNS = "id, ts, actor, role, interface, action, old, new, detail"
#: The chain's value before the first row.
GENESIS = "0" * 64


class AuditUnavailableError(RuntimeError):
    """The audit record could not be written; the change it describes must not happen."""

    def __init__(self, reason: str) -> None:
        super().__init__(f"audit log unavailable: {reason}")
        self.reason = reason


@dataclass(frozen=True)
class AuditRecord:
    id: int
    ts: str  # ISO 8601, UTC, milliseconds
    actor: str
    role: str
    interface: str
    action: str
    old: Any
    new: Any
    detail: str | None


@dataclass(frozen=True)
class Verification:
    """What `verify` found: `bad_id` is None when the whole chain holds."""

    rows: int
    head: str
    bad_id: int | None = None
    problem: str | None = None

    @property
    def ok(self) -> bool:
        return self.bad_id is None


def iso_utc(ts: float) -> str:
    """Unix seconds as ISO 8601 UTC in milliseconds, e.g. 2026-12-17T11:28:27.123Z (JavaScript's own form)."""
    return datetime.fromtimestamp(ts, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def canonical(row: tuple[Any, ...]) -> bytes:
    """The hashed form of a row (id, ts, actor, role, interface, action, old, new, detail), as stored.

    `old` and `new` are hashed as their stored JSON text, `ts` as the stored float
    (JSON writes its shortest round-trip form), so the hash needs no re-encoding.
    """
    return json.dumps(list(row), ensure_ascii=True, separators=(",", ":")).encode()


def chain(prev: str, row: tuple[Any, ...]) -> str:
    return hashlib.sha256(prev.encode() + canonical(row)).hexdigest()


class AuditLog:
    """Append-only, hash-chained audit records in SQLite."""

    def __init__(self, path: Path, on_failure: Callable[[str, AuditUnavailableError], None] | None = None) -> None:
        """`on_failure(action, error)` is called for every write that fails (the service counts them)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.on_failure = on_failure
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(SCHEMA)
        _migrate(self._db)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="audit")

    def record_sync(
        self,
        actor: str,
        role: str,
        interface: str,
        action: str,
        old: Any = None,
        new: Any = None,
        detail: str | None = None,
    ) -> int:
        """Append one record; its id. Raises AuditUnavailableError if it is not on disk."""
        with self._lock:
            try:
                return self._append(time.time(), actor, role, interface, action, _dump(old), _dump(new), detail)
            except (sqlite3.Error, OSError) as exc:
                err = AuditUnavailableError(str(exc) or type(exc).__name__)
        log.error("audit write of %r by %s failed: %s", action, actor, err.reason)
        if self.on_failure is not None:
            self.on_failure(action, err)
        raise err

    def _append(self, ts: float, *fields: str | None) -> int:
        db = self._db
        # One transaction: read the head and append after it, so the chain has no fork
        # even if another process writes the same file.
        db.execute("BEGIN IMMEDIATE")
        try:
            last = db.execute("SELECT hash FROM audit ORDER BY id DESC LIMIT 1").fetchone()
            prev = (last[0] or GENESIS) if last else GENESIS
            # The next id after the highest ever used, as AUTOINCREMENT would: rows deleted
            # from the end leave a gap that `verify` reports even after new rows.
            seq = db.execute("SELECT seq FROM sqlite_sequence WHERE name = 'audit'").fetchone()
            top = db.execute("SELECT max(id) FROM audit").fetchone()[0] or 0
            rid = max(int(seq[0]) if seq else 0, int(top)) + 1
            row = (rid, ts, *fields)
            db.execute(
                f"INSERT INTO audit ({COLUMNS}, hash) VALUES (?,?,?,?,?,?,?,?,?,?)",
                (*row, chain(prev, row)),
            )
            db.execute("COMMIT")
        except BaseException:
            if db.in_transaction:
                with contextlib.suppress(sqlite3.Error):
                    db.execute("ROLLBACK")
            raise
        return rid

    async def record(
        self,
        actor: str,
        role: str,
        interface: str,
        action: str,
        old: Any = None,
        new: Any = None,
        detail: str | None = None,
    ) -> int:
        """`record_sync` on the audit thread; raises AuditUnavailableError if the record is not on disk."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(
            self._pool, self.record_sync, actor, role, interface, action, old, new, detail
        )

    def query(self, limit: int = 100, since_id: int = 0, action: str | None = None) -> list[AuditRecord]:
        sql = f"SELECT {COLUMNS} FROM audit WHERE id > ?"
        args: list[Any] = [since_id]
        if action:
            sql += " AND action = ?"
            args.append(action)
        sql += " ORDER BY id DESC LIMIT ?"
        args.append(limit)
        with self._lock:
            rows = self._db.execute(sql, args).fetchall()
        return [AuditRecord(r[0], iso_utc(r[1]), r[2], r[3], r[4], r[5], _load(r[6]), _load(r[7]), r[8]) for r in rows]

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        with self._lock:
            self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            self._db.close()


def _migrate(db: sqlite3.Connection) -> None:
    """A log from before the chain: add the `hash` column and chain the existing rows.

    Rows written before this ran are chained as they are now: the chain proves they
    have not changed since the upgrade, not that they were never changed before it.
    Only when the column is missing: a row whose hash was removed later is a broken
    link for `verify`, never re-chained.
    """
    cols = {r[1] for r in db.execute("PRAGMA table_info(audit)")}
    if "hash" in cols:
        return
    db.execute("BEGIN IMMEDIATE")
    try:
        db.execute("ALTER TABLE audit ADD COLUMN hash TEXT")
        prev, unchained = GENESIS, 0
        for row in db.execute(f"SELECT {COLUMNS} FROM audit ORDER BY id").fetchall():
            prev = chain(prev, row)
            db.execute("UPDATE audit SET hash = ? WHERE id = ?", (prev, row[0]))
            unchained += 1
        db.execute("COMMIT")
    except BaseException:
        db.execute("ROLLBACK")
        raise
    if unchained:
        log.warning("audit log: chained %d rows written before the hash chain existed", unchained)


def verify(path: Path) -> Verification:
    """Walk the chain of the log at `path` (read-only); the first row that breaks it, if any.

    Finds an edited row (its hash no longer matches), a deleted row (a gap in the ids,
    which AUTOINCREMENT never leaves), and rows deleted from the end (SQLite's
    sequence is ahead of the last id).
    """
    uri = f"{Path(path).resolve().as_uri()}?mode=ro"
    with sqlite3.connect(uri, uri=True) as db:
        cols = {r[1] for r in db.execute("PRAGMA table_info(audit)")}
        if not cols:
            return Verification(0, GENESIS, 0, "no audit table in this file")
        if "hash" not in cols:
            return Verification(0, GENESIS, 0, "this log predates the hash chain: start the service once to chain it")
        prev, prev_id, n = GENESIS, 0, 0
        for row in db.execute(f"SELECT {COLUMNS}, hash FROM audit ORDER BY id"):
            rid = int(row[0])
            if rid != prev_id + 1:
                missing = f"row {prev_id + 1}" if rid == prev_id + 2 else f"rows {prev_id + 1}-{rid - 1}"
                return Verification(n, prev, prev_id + 1, f"{missing} deleted (row {rid} follows row {prev_id})")
            want = chain(prev, row[:-1])
            if row[-1] != want:
                return Verification(n, prev, rid, "content does not match its hash: edited, or the chain rewritten")
            prev, prev_id, n = want, rid, n + 1
        seq = db.execute("SELECT seq FROM sqlite_sequence WHERE name = 'audit'").fetchone()
        if seq is not None and int(seq[0]) > prev_id:
            return Verification(n, prev, prev_id + 1, f"rows {prev_id + 1}-{seq[0]} deleted from the end")
    return Verification(n, prev)


def _dump(v: Any) -> str | None:
    return None if v is None else json.dumps(v, default=str)


def _load(v: str | None) -> Any:
    return None if v is None else json.loads(v)
