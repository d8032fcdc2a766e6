"""Fail-closed audit on a real full filesystem: the real process, its data directory on a tmpfs filled to the last byte.

Needs root for `mount -t tmpfs`; skipped where that is not allowed (test_audit_failclosed.py
injects the same fault without it).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.service.conftest import Service, start_service

REFUSED = "audit log unavailable: database or disk is full; the change was not applied"


@contextlib.contextmanager
def small_tmpfs(where: Path, size: str = "4m") -> Iterator[Path]:
    where.mkdir(parents=True)
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True, check=False
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {r.stderr.decode().strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def fill(directory: Path) -> Path:
    """Write until the filesystem is full; the filler file (delete it to free the space)."""
    path = directory / "filler"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT)
    try:
        for block in (1 << 16, 4096, 512, 1):
            with contextlib.suppress(OSError):
                while True:
                    os.write(fd, b"\0" * block)
    finally:
        os.close(fd)
    return path


@pytest.fixture
def full_disk_service(tmp_path: Path, archives: dict[str, Path]) -> Iterator[Service]:
    with small_tmpfs(tmp_path / "data"):
        svc = start_service(tmp_path, archives["a"])
        try:
            yield svc
        finally:
            svc.stop()


def rest_state(svc: Service) -> dict[str, Any]:
    with svc.client("viewer") as c:
        st = c.get("/api/v1/status").json()
        rows = c.get("/api/v1/audit", params={"limit": 1}).json()["records"][0]["id"]
    return {k: st[k] for k in ("state", "requested_weights", "context", "pinned")} | {
        "archive": st["archive"]["id"],
        "last_row": rows,
    }


def test_on_a_full_data_disk_changes_are_refused_and_an_estop_still_stops(full_disk_service: Service) -> None:
    svc = full_disk_service
    with svc.client("viewer") as c:
        entries = c.get("/api/v1/policies").json()["entries"]
    before = rest_state(svc)
    filler = fill(svc.data_dir)
    with svc.client("operator") as c:
        refused = {
            "priorities": c.put("/api/v1/priorities", json={"weights": [0.7, 0.1, 0.05, 0.05, 0.05, 0.05]}),
            "context": c.post("/api/v1/context", json={"demand_ratio": 1.5}),
            "pin": c.post(f"/api/v1/policies/{entries[-1]['id']}/pin"),
            "unpin": c.delete("/api/v1/policies/pin"),
        }
        for name, r in refused.items():
            assert r.status_code == 503, (name, r.text)
            assert r.json()["detail"] == REFUSED, name
        assert rest_state(svc) == before
        estop = c.post("/api/v1/control/estop")
        assert estop.status_code == 200 and estop.json()["state"] == "estop", estop.text
        assert "took effect but is not in the audit log" in estop.json()["audit_error"]
        reset = c.post("/api/v1/control/reset")
        assert reset.status_code == 503 and reset.json()["detail"] == REFUSED, reset.text
        assert c.get("/api/v1/status").json()["state"] == "estop"  # stays stopped until it can be audited
        assert svc.metric("apo_audit_write_failures_total") >= 6
        filler.unlink()
        assert c.post("/api/v1/control/reset").json()["state"] == "stopped"
        assert c.post("/api/v1/control/start").json()["state"] == "running"
        last = c.get("/api/v1/audit", params={"limit": 2}).json()["records"]
    assert [r["action"] for r in last] == ["start", "reset"]
    svc.stop()
    verify = subprocess.run(
        [sys.executable, "-m", "apo_morl", "audit", "verify", "--data-dir", str(svc.data_dir)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert verify.returncode == 0 and verify.stdout.startswith("OK: "), verify.stdout + verify.stderr
