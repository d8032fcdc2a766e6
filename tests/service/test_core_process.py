"""The control core is a process of its own: its scheduler, and what happens when either side dies."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import httpx

from tests.service.conftest import STALL_S, start_service


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped) counts as gone.
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def _wait(pred, timeout: float) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return bool(pred())


def test_the_loop_runs_in_a_process_of_its_own_with_the_scheduler_it_reports(tmp_path: Path) -> None:
    svc = start_service(tmp_path, None, dev=True)
    try:
        with svc.client("viewer") as c:
            core = c.get("/api/v1/status").json()["core"]
        pid = core["pid"]
        assert pid != svc.proc.pid and _alive(pid)
        with open(f"/proc/{pid}/stat") as f:
            assert int(f.read().rsplit(")", 1)[1].split()[1]) == svc.proc.pid  # its parent is the service
        fifo = os.sched_getscheduler(pid) == os.SCHED_FIFO
        assert core["scheduler"].startswith("SCHED_FIFO" if fifo else "SCHED_OTHER"), core
        # The stall count that the hostile-input tests hold at zero does see a held-up loop.
        svc.wait_ticks(5)
        stalls = svc.stalled_ticks()
        os.kill(pid, signal.SIGSTOP)
        time.sleep(2 * STALL_S)
        os.kill(pid, signal.SIGCONT)
        svc.wait_ticks(5)
        assert svc.stalled_ticks() >= stalls + 1
    finally:
        svc.stop()
    assert _wait(lambda: not _alive(pid), 5.0), "the core outlived a clean stop"


def test_when_the_interface_process_dies_the_core_brakes_and_exits(tmp_path: Path) -> None:
    svc = start_service(tmp_path, None, dev=True)
    with svc.client("viewer") as c:
        pid = c.get("/api/v1/status").json()["core"]["pid"]
    svc.stop(signal.SIGKILL)
    # No interface: the core sees its command pipe close, brakes to rest (or 40 ticks) and exits.
    assert _wait(lambda: not _alive(pid), 5.0), "the core kept running without its interface process"
    assert "interface process is gone" in svc.log()


def test_a_lost_core_fails_readiness_and_is_audited(tmp_path: Path) -> None:
    svc = start_service(tmp_path, None, dev=True)
    try:
        with svc.client("viewer") as c:
            pid = c.get("/api/v1/status").json()["core"]["pid"]
        os.kill(pid, signal.SIGKILL)
        assert _wait(lambda: httpx.get(f"{svc.url}/readyz", timeout=5).status_code == 503, 5.0)
        assert httpx.get(f"{svc.url}/healthz", timeout=5).status_code == 200  # the interface stays up, and says so
        with svc.client("admin") as c:
            rows = c.get("/api/v1/audit", params={"action": "core_lost"}).json()["records"]
        assert len(rows) == 1 and rows[0]["new"] == -signal.SIGKILL
        assert "control core exited unexpectedly" in svc.log()
    finally:
        svc.stop()


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def _libraries(pid: int) -> set[str]:
    with open(f"/proc/{pid}/maps") as f:
        return {Path(line.split()[5]).name for line in f if len(line.split()) > 5 and ".so" in line}


def test_the_interface_process_maps_neither_mujoco_nor_onnxruntime_and_has_no_resource_tracker(
    tmp_path: Path,
) -> None:
    svc = start_service(tmp_path, None, dev=True)
    try:
        with svc.client("operator") as c:  # after some traffic: still neither library
            assert c.put("/api/v1/priorities", json={"weights": [5, 1, 1, 1, 1, 1]}).status_code == 200
            core = c.get("/api/v1/status").json()["core"]["pid"]
        interface = _libraries(svc.proc.pid)
        assert not {lib for lib in interface if "mujoco" in lib or "onnxruntime" in lib}, sorted(interface)
        in_core = _libraries(core)
        assert any("mujoco" in lib for lib in in_core) and any("onnxruntime" in lib for lib in in_core)
        # Its children: the core alone (no renderer while nobody watches), and no multiprocessing
        # resource tracker (nor any other multiprocessing child).
        kids = _children(svc.proc.pid)
        assert kids == [core], [Path(f"/proc/{k}/cmdline").read_bytes() for k in kids]
        cmdline = Path(f"/proc/{core}/cmdline").read_bytes().split(b"\0")
        assert cmdline[1:3] == [b"-m", b"service.core"], cmdline
    finally:
        svc.stop()
