"""The audit log: every change of priorities, context, pin, policy, archive and every e-stop.

SQLite in WAL mode with synchronous=FULL: a record is on disk when `record`
returns, so the log survives SIGKILL. Writes go through a single worker thread
so the event loop never waits on the disk.
"""

from __future__ import annotations

import asyncio
import json
import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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
    detail TEXT
);
CREATE INDEX IF NOT EXISTS audit_ts ON audit(ts);
"""


@dataclass(frozen=True)
class AuditRecord:
    id: int
    ts: float
    actor: str
    role: str
    interface: str
    action: str
    old: Any
    new: Any
    detail: str | None


class AuditLog:
    """Append-only audit records in SQLite."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(SCHEMA)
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
        with self._lock:
            cur = self._db.execute(
                "INSERT INTO audit (ts, actor, role, interface, action, old, new, detail) VALUES (?,?,?,?,?,?,?,?)",
                (time.time(), actor, role, interface, action, _dump(old), _dump(new), detail),
            )
            return int(cur.lastrowid or 0)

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
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(
            self._pool, self.record_sync, actor, role, interface, action, old, new, detail
        )

    def query(self, limit: int = 100, since_id: int = 0, action: str | None = None) -> list[AuditRecord]:
        sql = "SELECT id, ts, actor, role, interface, action, old, new, detail FROM audit WHERE id > ?"
        args: list[Any] = [since_id]
        if action:
            sql += " AND action = ?"
            args.append(action)
        sql += " ORDER BY id DESC LIMIT ?"
        args.append(limit)
        with self._lock:
            rows = self._db.execute(sql, args).fetchall()
        return [AuditRecord(r[0], r[1], r[2], r[3], r[4], r[5], _load(r[6]), _load(r[7]), r[8]) for r in rows]

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        with self._lock:
            self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            self._db.close()


def _dump(v: Any) -> str | None:
    return None if v is None else json.dumps(v, default=str)


def _load(v: str | None) -> Any:
    return None if v is None else json.loads(v)
