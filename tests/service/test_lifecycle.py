"""Process lifecycle: fallback on a NaN policy, SIGTERM, SIGKILL and refusing to start."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

from tests.service.conftest import make_archive, make_trap_archive, start_service


def test_nan_policy_falls_back_keeps_ticking_and_sigkill_keeps_the_audit(tmp_path: Path) -> None:
    archive = make_trap_archive(tmp_path / "nan", 4)
    svc = start_service(tmp_path, archive, dev=True)
    try:
        svc.wait_ticks(40)
        fallbacks = svc.metric("apo_fallbacks_total", 'reason="non_finite"')
        assert fallbacks >= 40
        assert svc.metric("apo_fallback_active") == 1.0
        with svc.client("viewer") as c:
            st = c.get("/api/v1/status").json()
        assert st["safety"]["fallback_active"] is True
        assert st["loop"]["fallbacks"] >= 40
        assert st["state"] == "running"
        # The scripted fallback really drives the arm: it moves.
        assert st["phase"] != "stopped"
        with svc.client("operator") as c:
            for w in ([1, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0], [0, 0, 0, 0, 0, 1]):
                assert c.put("/api/v1/priorities", json={"weights": w}).status_code == 200
            assert c.post("/api/v1/control/estop").status_code == 200
        svc.stop(signal.SIGKILL)
    finally:
        svc.stop(signal.SIGKILL)
    db = sqlite3.connect(svc.data_dir / "audit.db")
    assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    actions = [r[0] for r in db.execute("SELECT action FROM audit ORDER BY id")]
    assert actions[0] == "startup"
    assert actions.count("priorities") == 3 and actions[-1] in ("estop", "switch")
    assert "estop" in actions
    assert "shutdown" not in actions  # it was killed, not stopped


def test_sigterm_stops_cleanly(tmp_path: Path) -> None:
    svc = start_service(tmp_path, make_archive(tmp_path / "a", 4), dev=True)
    svc.wait_ticks(10)
    assert svc.stop(signal.SIGTERM) == 0
    log = svc.log()
    assert "arm at rest: True" in log
    assert "service stopped cleanly" in log
    db = sqlite3.connect(svc.data_dir / "audit.db")
    last = db.execute("SELECT action, detail FROM audit ORDER BY id DESC LIMIT 1").fetchone()
    assert last[0] == "shutdown" and "ticks" in last[1]
    # WAL checkpointed on close: nothing left in the log file.
    wal = svc.data_dir / "audit.db-wal"
    assert not wal.exists() or wal.stat().st_size == 0


def _serve(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    base = {k: v for k, v in os.environ.items() if not k.startswith("APO_")}
    return subprocess.run(
        [sys.executable, "-m", "apo_morl", "serve", *args],
        check=False,
        env={**base, **env},
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_refuses_to_start_with_placeholder_secrets(tmp_path: Path) -> None:
    r = _serve(["--data-dir", str(tmp_path)], {"APO_API_KEY_ADMIN": "changeme"})
    assert r.returncode == 2
    assert "refusing to start outside --dev" in r.stderr
    assert "APO_API_KEY_VIEWER is missing" in r.stderr
    assert "APO_API_KEY_ADMIN is a placeholder" in r.stderr


def test_refuses_an_archive_for_another_cell(tmp_path: Path) -> None:
    from policy_store.synthetic import build_archive
    from sim_client.layout import layouts_dict

    build_archive(tmp_path / "other", 2, layouts_dict(), env_config_hash="another-cell")
    r = _serve(
        [
            "--dev",
            "--archive",
            str(tmp_path / "other"),
            "--data-dir",
            str(tmp_path / "d"),
            "--http-port",
            "0",
            "--opcua-port",
            "0",
        ],
        {},
    )
    assert r.returncode == 3  # start-up failed
    assert "env_config_hash 'another-cell' differs" in r.stderr + r.stdout
