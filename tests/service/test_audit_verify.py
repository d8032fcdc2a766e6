"""The audit hash chain and `apo-morl audit verify`: a real service writes the log, sqlite3 tampers with a copy."""

from __future__ import annotations

import shutil
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest

from service.audit import AuditLog, verify
from tests.service.conftest import Service, start_service

LEGACY_SCHEMA = """
CREATE TABLE audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT, ts REAL NOT NULL, actor TEXT NOT NULL, role TEXT NOT NULL,
    interface TEXT NOT NULL, action TEXT NOT NULL, old TEXT, new TEXT, detail TEXT
);
"""


def run_verify(data_dir: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "apo_morl", "audit", "verify", "--data-dir", str(data_dir)],
        capture_output=True,
        text=True,
        check=False,
        timeout=60,
    )


@dataclass
class Written:
    svc: Service
    db: Path
    records: list[dict[str, Any]]  # GET /api/v1/audit while it ran


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory, archives: dict[str, Path]) -> Iterator[Written]:
    """A log the real service wrote: start-up, changes over REST, shutdown."""
    tmp = tmp_path_factory.mktemp("verify")
    svc = start_service(tmp, archives["a"])
    try:
        with svc.client("operator") as c:
            for w in ([0.5, 0.1, 0.1, 0.1, 0.1, 0.1], [0.1, 0.1, 0.1, 0.1, 0.1, 0.5]):
                assert c.put("/api/v1/priorities", json={"weights": w}).status_code == 200
            assert c.post("/api/v1/context", json={"energy_price": "peak"}).status_code == 200
            for cmd in ("estop", "reset", "start"):
                assert c.post(f"/api/v1/control/{cmd}").status_code == 200
            records = c.get("/api/v1/audit", params={"limit": 1000}).json()["records"]
    finally:
        assert svc.stop() == 0
    yield Written(svc, svc.data_dir / "audit.db", records)


@pytest.fixture
def copy(written: Written, tmp_path: Path) -> Path:
    """A copy of the service's data directory's log to tamper with."""
    (tmp_path / "data").mkdir()
    shutil.copy(written.db, tmp_path / "data" / "audit.db")
    return tmp_path / "data"


def rows(db_path: Path) -> int:
    with sqlite3.connect(db_path) as db:
        return int(db.execute("SELECT count(*) FROM audit").fetchone()[0])


def test_a_fresh_log_verifies(written: Written) -> None:
    r = run_verify(written.svc.data_dir)
    assert r.returncode == 0, r.stdout + r.stderr
    n = rows(written.db)
    assert n >= 8  # startup, 2 priorities, context, estop, reset, start, shutdown (+ switches)
    assert r.stdout.startswith(f"OK: {n} rows, chain intact; head ")


def test_an_edited_row_is_found_by_id(copy: Path) -> None:
    with sqlite3.connect(copy / "audit.db") as db:
        (rid,) = db.execute("SELECT id FROM audit WHERE action = 'estop'").fetchone()
        db.execute("UPDATE audit SET actor = 'someone-else' WHERE id = ?", (rid,))
    r = run_verify(copy)
    assert r.returncode == 1
    assert r.stdout.startswith(f"FAILED at row {rid}: content does not match its hash"), r.stdout
    assert f"the {rid - 1} rows before it chain correctly" in r.stdout


def test_an_edited_timestamp_is_found(copy: Path) -> None:
    with sqlite3.connect(copy / "audit.db") as db:
        db.execute("UPDATE audit SET ts = ts - 3600 WHERE id = 2")
    r = run_verify(copy)
    assert r.returncode == 1 and r.stdout.startswith("FAILED at row 2:"), r.stdout


def test_an_edited_last_row_is_found(copy: Path) -> None:
    """Each row carries its own hash, so the newest row is covered too."""
    with sqlite3.connect(copy / "audit.db") as db:
        (rid,) = db.execute("SELECT max(id) FROM audit").fetchone()
        db.execute("UPDATE audit SET detail = 'nothing happened' WHERE id = ?", (rid,))
    r = run_verify(copy)
    assert r.returncode == 1 and r.stdout.startswith(f"FAILED at row {rid}:"), r.stdout


def test_a_deleted_row_is_found_by_id(copy: Path) -> None:
    with sqlite3.connect(copy / "audit.db") as db:
        (rid,) = db.execute("SELECT id FROM audit WHERE action = 'context'").fetchone()
        db.execute("DELETE FROM audit WHERE id = ?", (rid,))
    r = run_verify(copy)
    assert r.returncode == 1
    assert r.stdout.startswith(f"FAILED at row {rid}: row {rid} deleted (row {rid + 1} follows row {rid - 1})"), (
        r.stdout
    )


def test_rows_deleted_from_the_end_are_found_even_after_new_rows(copy: Path) -> None:
    db_path = copy / "audit.db"
    n = rows(db_path)
    with sqlite3.connect(db_path) as db:
        db.execute("DELETE FROM audit WHERE id > ?", (n - 2,))
    r = run_verify(copy)
    assert r.returncode == 1 and r.stdout.startswith(f"FAILED at row {n - 1}: rows {n - 1}-{n} deleted from the end")
    log = AuditLog(db_path)  # the service writes on: the gap stays
    log.record_sync("system", "admin", "system", "startup")
    log.close()
    r = run_verify(copy)
    assert r.returncode == 1 and r.stdout.startswith(f"FAILED at row {n - 1}: rows {n - 1}-{n} deleted"), r.stdout


def test_a_rewritten_hash_alone_does_not_pass(copy: Path) -> None:
    """Setting a row's hash to match its edit breaks the next row's link."""
    from service.audit import COLUMNS, GENESIS, chain

    with sqlite3.connect(copy / "audit.db") as db:
        db.execute("UPDATE audit SET new = '\"running\"' WHERE id = 3")
        prev = db.execute("SELECT hash FROM audit WHERE id = 2").fetchone()[0] or GENESIS
        row = db.execute(f"SELECT {COLUMNS} FROM audit WHERE id = 3").fetchone()
        db.execute("UPDATE audit SET hash = ? WHERE id = 3", (chain(prev, row),))
    r = run_verify(copy)
    assert r.returncode == 1 and r.stdout.startswith("FAILED at row 4:"), r.stdout


def test_a_log_from_before_the_chain_is_migrated_and_verifies(tmp_path: Path) -> None:
    db_path = tmp_path / "audit.db"
    with sqlite3.connect(db_path) as db:
        db.executescript(LEGACY_SCHEMA)
        for i in range(3):
            db.execute(
                "INSERT INTO audit (ts, actor, role, interface, action, new) VALUES (?, 'op', 'operator', 'rest', "
                "'priorities', '[1]')",
                (1_700_000_000.0 + i,),
            )
    assert not verify(db_path).ok  # no hash column yet
    log = AuditLog(db_path)
    log.record_sync("system", "admin", "system", "startup")
    records = log.query(10)
    log.close()
    result = verify(db_path)
    assert result.ok and result.rows == 4
    assert [r.id for r in records] == [4, 3, 2, 1]
    assert records[-1].ts == "2023-11-14T22:13:20.000Z"  # ISO 8601 UTC


def test_the_api_gives_iso_8601_utc_timestamps(written: Written) -> None:
    assert len(written.records) >= 7
    for r in written.records:
        assert r["ts"].endswith("Z"), r
        t = datetime.fromisoformat(r["ts"])
        assert t.utcoffset() == timedelta(0) and abs((datetime.now(UTC) - t).total_seconds()) < 3600


def test_verify_names_a_missing_log(tmp_path: Path) -> None:
    r = run_verify(tmp_path)
    assert r.returncode == 2
    assert r.stderr.splitlines() == [
        f"error: no audit log at {tmp_path / 'audit.db'}",
        "hint: pass the service's --data-dir (APO_DATA_DIR)",
    ]


def test_verify_reads_a_log_the_service_has_open(tmp_path: Path) -> None:
    log = AuditLog(tmp_path / "audit.db")
    try:
        for i in range(3):
            log.record_sync("operator-key", "operator", "rest", "priorities", [i], [i + 1])
        r = run_verify(tmp_path)
    finally:
        log.close()
    assert r.returncode == 0 and r.stdout.startswith("OK: 3 rows, chain intact"), r.stdout + r.stderr
