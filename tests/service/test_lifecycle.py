"""Process lifecycle: fallback on a NaN policy, SIGTERM, SIGKILL and refusing to start."""

from __future__ import annotations

import math
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from sim_client.safety import PROTECTIVE_STOP_TIME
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


def test_sigterm_with_a_request_open_brakes_at_once_and_exits_cleanly(tmp_path: Path) -> None:
    # uvicorn waits up to 5 s for open requests before the lifespan shuts down; the arm
    # used to keep moving all that time (4.8 s, 93 ticks). It must brake at the next tick.
    svc = start_service(tmp_path, make_archive(tmp_path / "a", 4), dev=True)
    with svc.client("viewer") as c:
        deadline = time.monotonic() + 60
        while c.get("/api/v1/status").json()["phase"] not in ("approach", "transport"):
            assert time.monotonic() < deadline, "the arm never moved"
            time.sleep(0.05)
    # A request in flight: headers sent, the body promised and never finished.
    sock = socket.create_connection(("127.0.0.1", svc.http_port))
    try:
        sock.sendall(
            b"PUT /api/v1/priorities HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer dev-operator\r\n"
            b"Content-Type: application/json\r\nContent-Length: 60\r\n\r\n{"
        )
        time.sleep(0.1)
        t0 = time.monotonic()
        assert svc.stop(signal.SIGTERM) == 0
        took = time.monotonic() - t0
    finally:
        sock.close()
    log = svc.log()
    assert "SIGTERM: braking from tick" in log and "service stopped cleanly" in log
    db = sqlite3.connect(svc.data_dir / "audit.db")
    action, detail = db.execute("SELECT action, detail FROM audit ORDER BY id DESC LIMIT 1").fetchone()
    assert action == "shutdown"
    found = re.search(r"SIGTERM: braking from tick (\d+) at ([\d.]+) rad/s, at rest at tick (\d+)", detail)
    assert found, detail
    first, speed, rest = int(found[1]), float(found[2]), int(found[3])
    assert speed > 0.05, detail  # it was moving
    # At rest within the protective stop time, counted in 50 ms ticks from the first braking tick.
    assert rest - first + 1 <= math.ceil(PROTECTIVE_STOP_TIME / 0.05), detail
    assert took > 1.0  # the request really was open: the graceful shutdown waited for it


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
