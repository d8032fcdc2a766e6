"""State that survives a restart: the real, secured process, SIGKILLed and started again on its data dir.

It comes back on the acknowledged archive, priorities (with their source), context and pin, in
the stopped state, and says so in the audit log; what it cannot restore raises an alarm (audit
row, log line, metric) and it falls back to the configured archive.
"""

from __future__ import annotations

import json
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

from tests.service.conftest import Service, start_service
from tests.service.test_rest import tar_dir

OBJ = ("throughput", "cycle_time", "energy", "precision", "wear", "safety")
W = [0.05, 0.1, 0.15, 0.2, 0.25, 0.25]


def get(svc: Service, path: str, **params: str | int) -> dict:
    with svc.client("viewer") as c:
        r = c.get(path, params=params)
        assert r.status_code == 200, r.text
        return r.json()


def rows(svc: Service, action: str) -> list[dict]:
    return get(svc, "/api/v1/audit", action=action, limit=5)["records"]


def weights(p: dict) -> list[float]:
    return [p["weights"][o] for o in OBJ]


def acknowledged_changes(svc: Service, archive: Path) -> dict:
    """Upload `archive`, set priorities, a context and a pin, start the cell; what the service answered."""
    with svc.client("admin") as c:
        up = c.post("/api/v1/archive", files={"archive": ("b.tar.gz", tar_dir(archive), "application/gzip")})
        assert up.status_code == 200, up.text
        assert c.post("/api/v1/context", json={"demand_ratio": 1.3}).status_code == 200
        put = c.put("/api/v1/priorities", json={"weights": W})
        assert put.status_code == 200, put.text
        entry = c.get("/api/v1/policies").json()["entries"][-1]["id"]
        pin = c.post(f"/api/v1/policies/{entry}/pin")
        assert pin.status_code == 200, pin.text
        assert c.post("/api/v1/control/start").json()["state"] == "running"
    return {"archive": up.json()["archive"], "entry": entry, "version": pin.json()["version"]}


@pytest.fixture
def killed(tmp_path: Path, archives: dict[str, Path]) -> tuple[Path, dict]:
    """A data dir whose service acknowledged the changes and was then SIGKILLed."""
    svc = start_service(tmp_path, archives["a"])
    try:
        done = acknowledged_changes(svc, archives["b"])
    finally:
        svc.stop(signal.SIGKILL)
    assert svc.proc.returncode == -signal.SIGKILL
    return tmp_path, done


def test_after_sigkill_the_service_comes_back_on_the_acknowledged_state_stopped(
    killed: tuple[Path, dict], archives: dict[str, Path]
) -> None:
    tmp, done = killed
    # Started again exactly as before, --archive a included: the saved archive wins (docs/service.md#state).
    svc = start_service(tmp, archives["a"])
    try:
        st = get(svc, "/api/v1/status")
        p = get(svc, "/api/v1/priorities")
        assert st["archive"]["id"] == done["archive"]
        assert Path(st["archive"]["path"]).is_relative_to(svc.data_dir / "archives")
        assert weights(p) == pytest.approx(np.array(W) / sum(W))
        assert p["weights_source"] == "rest" and p["source"] == "pin" and p["pinned"] == done["entry"]
        assert p["context"]["demand_ratio"] == 1.3
        assert p["version"] > done["version"]  # the restore is a change of its own
        assert st["active"]["entry"] == done["entry"]
        svc.wait_ticks(10)
        assert get(svc, "/api/v1/status")["state"] == "stopped"  # autostart is on, yet it waits for an operator
        restored = rows(svc, "restored")
        assert len(restored) == 1, restored
        new = restored[0]["new"]
        assert new["archive"] == done["archive"] and new["pinned"] == done["entry"] and new["source"] == "rest"
        assert new["weights"] == pytest.approx(np.array(W) / sum(W))
        assert "stopped until an operator starts it" in restored[0]["detail"]
        assert rows(svc, "restore_lost") == []
        assert f"--archive {archives['a']} not loaded: restoring the saved archive" in svc.log()
        with svc.client("operator") as c:
            assert c.post("/api/v1/control/start").json()["state"] == "running"
    finally:
        svc.stop()


def test_a_vanished_archive_falls_back_and_raises_an_alarm(
    killed: tuple[Path, dict], archives: dict[str, Path]
) -> None:
    tmp, done = killed
    shutil.rmtree(tmp / "data" / "archives")
    svc = start_service(tmp, archives["a"])
    try:
        st = get(svc, "/api/v1/status")
        assert st["archive"]["path"] == str(archives["a"].resolve())  # the configured archive
        assert st["state"] == "stopped"
        lost = rows(svc, "restore_lost")
        assert len(lost) == 1 and rows(svc, "restored") == []
        detail = lost[0]["detail"]
        assert f"archive {done['archive']}" in detail and "is gone" in detail
        assert f"pin {done['entry']}" in detail  # b's entry is not in a
        p = get(svc, "/api/v1/priorities")
        assert weights(p) == pytest.approx(np.array(W) / sum(W)) and p["pinned"] is None  # priorities are kept
        assert svc.metric("apo_state_restore_lost_total", 'what="archive"') == 1
        assert svc.metric("apo_state_restore_lost_total", 'what="pin"') == 1
        assert "state not fully restored" in svc.log()
    finally:
        svc.stop()


def test_a_saved_archive_that_fails_validation_falls_back_and_says_why(
    killed: tuple[Path, dict], archives: dict[str, Path]
) -> None:
    tmp, done = killed
    saved = json.loads((tmp / "data" / "state.json").read_text())
    (Path(saved["archive"]) / "manifest.json").write_text("{not json")
    svc = start_service(tmp, archives["a"])
    try:
        assert get(svc, "/api/v1/status")["archive"]["path"] == str(archives["a"].resolve())
        detail = rows(svc, "restore_lost")[0]["detail"]
        assert f"archive {done['archive']}" in detail and "fails validation" in detail
    finally:
        svc.stop()


def test_a_corrupt_state_file_is_an_alarm_not_a_crash(killed: tuple[Path, dict], archives: dict[str, Path]) -> None:
    tmp, _ = killed
    (tmp / "data" / "state.json").write_text('{"format": 1, "weights": [')
    svc = start_service(tmp, archives["a"])
    try:
        st = get(svc, "/api/v1/status")
        assert st["archive"]["path"] == str(archives["a"].resolve()) and st["state"] == "stopped"
        assert "not a valid state file" in rows(svc, "restore_lost")[0]["detail"]
        assert get(svc, "/api/v1/priorities")["source"] == "default"
        assert svc.metric("apo_state_restore_lost_total", 'what="everything"') == 1
    finally:
        svc.stop()


def test_discard_state_starts_from_the_given_archive_and_is_audited(
    killed: tuple[Path, dict], archives: dict[str, Path]
) -> None:
    tmp, _ = killed
    svc = start_service(tmp, archives["a"], args=["--discard-state"])
    try:
        st = get(svc, "/api/v1/status")
        p = get(svc, "/api/v1/priorities")
        assert st["archive"]["path"] == str(archives["a"].resolve())
        assert p["source"] == "default" and p["pinned"] is None
        assert weights(p) == pytest.approx([1 / 6] * 6)
        assert rows(svc, "restore_discarded")[0]["detail"] == "saved state discarded on request"
        assert st["state"] == "stopped"
    finally:
        svc.stop()


def test_the_state_file_is_written_before_the_answer(tmp_path: Path, archives: dict[str, Path]) -> None:
    """Each acknowledged change is already in DATA_DIR/state.json, with the answer's version, when it is answered."""
    svc = start_service(tmp_path, archives["a"])
    try:
        with svc.client("operator") as c:
            for k in range(5):
                w = [1.0 if i == k else 0.1 for i in range(6)]
                r = c.put("/api/v1/priorities", json={"weights": w})
                saved = json.loads((svc.data_dir / "state.json").read_text())
                assert saved["version"] == r.json()["version"]
                assert saved["weights"] == pytest.approx(r.json()["requested"]) and saved["source"] == "rest"
        assert not list(svc.data_dir.glob(".state.json.tmp"))
    finally:
        svc.stop()


def test_a_change_whose_state_file_cannot_be_written_says_so(tmp_path: Path, archives: dict[str, Path]) -> None:
    """The change is audited and in force; the answer, the log, the audit and a metric say a restart would lose it."""
    svc = start_service(tmp_path, archives["a"])
    try:
        blocker = svc.data_dir / ".state.json.tmp"
        blocker.mkdir()  # the temporary file cannot be created: the write fails as on a broken disk
        with svc.client("operator") as c:
            r = c.put("/api/v1/priorities", json={"weights": W})
            assert r.status_code == 200, r.text
            assert "state file not written" in r.json()["state_error"]
            assert r.json()["state_error"].endswith("the change is in force but a restart would not restore it")
            p = get(svc, "/api/v1/priorities")
            assert weights(p) == pytest.approx(np.array(W) / sum(W)) and p["version"] == r.json()["version"]
            row = rows(svc, "state_unsaved")[0]
            assert row["new"] == r.json()["version"] and "state file not written" in row["detail"]
            assert svc.metric("apo_state_save_failures_total") == 1
            assert "a restart would not restore it" in svc.log()
            blocker.rmdir()
            r = c.put("/api/v1/priorities", json={"weights": W[::-1]})
            assert r.status_code == 200 and "state_error" not in r.json(), r.text
        saved = json.loads((svc.data_dir / "state.json").read_text())
        assert saved["version"] == r.json()["version"]  # the next change writes the whole record
    finally:
        svc.stop()


def test_the_embedded_archive_is_restored_by_name(tmp_path: Path) -> None:
    """No --archive: the state file names the embedded archive `embedded`, and the restart finds it."""
    from service.app import DEFAULT_ARCHIVE

    svc = start_service(tmp_path, None)
    try:
        with svc.client("operator") as c:
            assert c.put("/api/v1/priorities", json={"weights": W}).status_code == 200
    finally:
        svc.stop(signal.SIGKILL)
    assert json.loads((tmp_path / "data" / "state.json").read_text())["archive"] == "embedded"
    svc = start_service(tmp_path, None)
    try:
        assert Path(get(svc, "/api/v1/status")["archive"]["path"]).resolve() == DEFAULT_ARCHIVE.resolve()
        assert weights(get(svc, "/api/v1/priorities")) == pytest.approx(np.array(W) / sum(W))
        assert rows(svc, "restored")[0]["new"]["source"] == "rest"
    finally:
        svc.stop()
