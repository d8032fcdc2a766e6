"""Fail-closed audit: when the audit record cannot be written, no change happens (a stop still stops).

The real app, served by uvicorn over loopback in the test's event loop, with its audit
log's SQLite connection wrapped so that INSERTs fail as on a full disk (`FaultyDisk`).
That reaches every change, archive activation and OPC UA included; test_audit_fulldisk.py
does the same against the real process on a filesystem that is really full.
"""

from __future__ import annotations

import asyncio
import sqlite3
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import pytest_asyncio
import uvicorn
from asyncua import Client, ua

from service.app import create_app
from service.runtime import Runtime
from service.settings import Settings
from tests.service.conftest import free_port
from tests.service.test_rest import tar_dir

pytestmark = pytest.mark.asyncio(loop_scope="module")
NS_URI = "urn:apo-morl:sorting-cell"
REFUSED = "audit log unavailable: database or disk is full; the change was not applied"


class FaultyDisk:
    """The audit log's SQLite connection, with INSERTs failing as on a full disk while `full` is set."""

    def __init__(self, db: sqlite3.Connection) -> None:
        self.db = db
        self.full = False

    def execute(self, sql: str, *args: Any) -> sqlite3.Cursor:
        if self.full and sql.lstrip().upper().startswith("INSERT"):
            raise sqlite3.OperationalError("database or disk is full")
        return self.db.execute(sql, *args)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.db, name)


@dataclass
class InProcess:
    runtime: Runtime
    disk: FaultyDisk
    url: str
    opcua: str
    audit_db: Path

    def client(self, role: str) -> httpx.AsyncClient:
        return httpx.AsyncClient(base_url=self.url, headers={"Authorization": f"Bearer dev-{role}"}, timeout=20.0)


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def app(tmp_path_factory: pytest.TempPathFactory, archives: dict[str, Path]) -> AsyncIterator[InProcess]:
    tmp = tmp_path_factory.mktemp("inproc")
    http, opc = free_port(), free_port()
    settings = Settings(
        dev=True,  # the None OPC UA endpoint: the audit path is the same on every channel
        archive=archives["a"],
        data_dir=tmp / "data",
        http_host="127.0.0.1",
        http_port=http,
        opcua_host="127.0.0.1",
        opcua_port=opc,
        autostart=True,
    )
    fastapi_app = create_app(settings)
    server = uvicorn.Server(uvicorn.Config(fastapi_app, host="127.0.0.1", port=http, log_level="warning"))
    task = asyncio.create_task(server.serve())
    for _ in range(1200):
        if server.started or task.done():
            break
        await asyncio.sleep(0.05)
    assert server.started, "the in-process service did not start"
    rt: Runtime = fastapi_app.state.runtime
    disk = FaultyDisk(rt.audit._db)
    rt.audit._db = disk  # type: ignore[assignment]
    try:
        opcua = f"opc.tcp://127.0.0.1:{opc}/apo-morl/"
        yield InProcess(rt, disk, f"http://127.0.0.1:{http}", opcua, settings.data_dir / "audit.db")
    finally:
        disk.full = False
        server.should_exit = True
        await task


def failures(app: InProcess, action: str | None = None) -> float:
    """apo_audit_write_failures_total, for one action or summed over all."""
    total = 0.0
    for metric in app.runtime.metrics.registry.collect():
        for sample in metric.samples:
            if sample.name == "apo_audit_write_failures_total" and action in (None, sample.labels["action"]):
                total += sample.value
    return total


async def state(app: InProcess) -> dict[str, Any]:
    """Everything a change could touch, as REST reports it, and the audit log's length."""
    async with app.client("viewer") as c:
        st = (await c.get("/api/v1/status")).json()
        pri = (await c.get("/api/v1/priorities")).json()
    with sqlite3.connect(app.audit_db) as db:
        rows = db.execute("SELECT count(*) FROM audit").fetchone()[0]
    return {
        "state": st["state"],
        "requested": st["requested_weights"],
        "context": st["context"],
        "pinned": st["pinned"],
        "archive": (st["archive"]["id"], st["archive"]["version"]),
        "priorities": pri,
        "pending": app.runtime.pending is not None,
        "rows": rows,
    }


async def settle(app: InProcess) -> None:
    """Wait until no switch is pending, so the active entry is not about to change by itself."""
    for _ in range(100):
        if app.runtime.pending is None and not app.runtime._tasks:
            return
        await asyncio.sleep(0.05)
    raise AssertionError("a switch stayed pending")


async def other_entry(c: httpx.AsyncClient) -> str:
    active = (await c.get("/api/v1/status")).json()["active"]["entry"]
    entries = (await c.get("/api/v1/policies")).json()["entries"]
    return str(next(e["id"] for e in entries if e["id"] != active))


Call = Callable[[InProcess, dict[str, Path]], Awaitable[httpx.Response]]


async def put_priorities(app: InProcess, _: dict[str, Path]) -> httpx.Response:
    async with app.client("operator") as c:
        return await c.put("/api/v1/priorities", json={"weights": [0.05, 0.05, 0.05, 0.05, 0.05, 0.75]})


async def post_context(app: InProcess, _: dict[str, Path]) -> httpx.Response:
    async with app.client("operator") as c:
        return await c.post("/api/v1/context", json={"energy_price": "peak", "people_present": True})


async def pin(app: InProcess, _: dict[str, Path]) -> httpx.Response:
    async with app.client("operator") as c:
        return await c.post(f"/api/v1/policies/{await other_entry(c)}/pin")


async def unpin(app: InProcess, _: dict[str, Path]) -> httpx.Response:
    async with app.client("operator") as c:
        return await c.delete("/api/v1/policies/pin")


async def upload(app: InProcess, archives: dict[str, Path]) -> httpx.Response:
    async with app.client("admin") as c:
        files = {"archive": ("b.tar.gz", tar_dir(archives["b"]), "application/gzip")}
        return await c.post("/api/v1/archive", files=files)


async def rollback(app: InProcess, _: dict[str, Path]) -> httpx.Response:
    async with app.client("admin") as c:
        return await c.post("/api/v1/archive/rollback")


def command(name: str) -> Call:
    async def call(app: InProcess, _: dict[str, Path]) -> httpx.Response:
        async with app.client("operator") as c:
            return await c.post(f"/api/v1/control/{name}")

    return call


#: change -> (what to do first, with the disk working, so the change is possible; the change)
CHANGES: dict[str, tuple[list[Call], Call]] = {
    "priorities": ([], put_priorities),
    "context": ([], post_context),
    "pin": ([], pin),
    "unpin": ([pin], unpin),
    "archive upload": ([], upload),
    "archive rollback": ([upload], rollback),
    "start": ([command("stop")], command("start")),
    "reset": ([command("estop")], command("reset")),
}


@pytest.mark.parametrize("change", list(CHANGES))
async def test_a_change_is_refused_and_nothing_changes_when_the_audit_cannot_be_written(
    app: InProcess, archives: dict[str, Path], change: str
) -> None:
    setup, call = CHANGES[change]
    for step in [command("reset"), command("start"), *setup]:  # a running cell, then the precondition
        r = await step(app, archives)
        assert r.status_code == 200, r.text
    await settle(app)
    before = await state(app)
    failed = failures(app)
    app.disk.full = True
    try:
        r = await call(app, archives)
    finally:
        app.disk.full = False
    assert r.status_code == 503, r.text
    assert r.json()["detail"] == REFUSED
    assert await state(app) == before
    assert failures(app) == failed + 1
    # With the disk back, the same change goes through and is audited.
    r = await call(app, archives)
    assert r.status_code == 200, r.text
    assert (await state(app))["rows"] > before["rows"]


@pytest.mark.parametrize(("name", "after"), [("estop", "estop"), ("stop", "stopped")])
async def test_a_stop_acts_even_when_the_audit_cannot_be_written(app: InProcess, name: str, after: str) -> None:
    """Safety first: the arm stops, and the response, the log and a metric say the stop is not audited."""
    async with app.client("operator") as c:
        for step in ("reset", "start"):
            assert (await c.post(f"/api/v1/control/{step}")).status_code == 200
        rows = (await state(app))["rows"]
        failed = failures(app, name)
        app.disk.full = True
        try:
            r = await c.post(f"/api/v1/control/{name}")
        finally:
            app.disk.full = False
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["state"] == after
        assert "audit log unavailable: database or disk is full" in body["audit_error"]
        assert "took effect but is not in the audit log" in body["audit_error"]
        assert (await c.get("/api/v1/status")).json()["state"] == after
        assert failures(app, name) == failed + 1
        assert (await state(app))["rows"] == rows
        # Audited normally once the disk works: no audit_error in the answer.
        r = await c.post(f"/api/v1/control/{name}")
        assert r.json()["state"] == after and "audit_error" not in r.json()


async def test_a_start_recorded_while_an_estop_arrives_is_not_applied(app: InProcess) -> None:
    """The e-stop does not wait for the start's audit record, and the start does not undo it."""
    async with app.client("operator") as c:
        assert (await c.post("/api/v1/control/reset")).status_code == 200
        assert (await c.post("/api/v1/control/stop")).status_code == 200
    original = app.disk.execute
    loop, started, first = asyncio.get_running_loop(), asyncio.Event(), [True]

    def slow(sql: str, *args: Any) -> sqlite3.Cursor:
        if sql.startswith("INSERT") and first[0]:  # on the audit thread
            first[0] = False
            loop.call_soon_threadsafe(started.set)
            time.sleep(0.5)  # the start's record takes a while to reach the disk
        return original(sql, *args)

    app.disk.execute = slow  # type: ignore[method-assign]
    try:
        async with app.client("operator") as c, app.client("operator") as e:
            start = asyncio.create_task(c.post("/api/v1/control/start"))
            await asyncio.wait_for(started.wait(), 10)
            estop = await e.post("/api/v1/control/estop")
            r = await start
    finally:
        app.disk.execute = original  # type: ignore[method-assign]
    assert estop.json()["state"] == "estop"
    assert r.status_code == 409 and "was not applied" in r.json()["detail"], r.text
    assert app.runtime.state == "estop"


async def test_an_estop_during_a_priority_change_s_audit_stays_latched(app: InProcess) -> None:
    """The change built its record before its audit await; applying it must not put back the old run state."""
    async with app.client("operator") as c:
        for step in ("reset", "start"):
            assert (await c.post(f"/api/v1/control/{step}")).status_code == 200
    original = app.disk.execute
    loop, started, first = asyncio.get_running_loop(), asyncio.Event(), [True]

    def slow(sql: str, *args: Any) -> sqlite3.Cursor:
        if sql.startswith("INSERT") and first[0]:  # the PUT's record, on the audit thread
            first[0] = False
            loop.call_soon_threadsafe(started.set)
            time.sleep(0.5)
        return original(sql, *args)

    app.disk.execute = slow  # type: ignore[method-assign]
    try:
        async with app.client("operator") as c, app.client("operator") as e:
            put = asyncio.create_task(c.put("/api/v1/priorities", json={"weights": [5, 1, 1, 1, 1, 1]}))
            await asyncio.wait_for(started.wait(), 10)
            estop = await e.post("/api/v1/control/estop")
            r = await put
    finally:
        app.disk.execute = original  # type: ignore[method-assign]
    assert estop.json()["state"] == "estop"
    assert r.status_code == 200, r.text
    assert r.json()["version"] > estop.json()["version"]  # the change is the newer record
    assert app.runtime.state == "estop" and app.runtime.record.run == "estop"
    async with app.client("viewer") as c:
        st = (await c.get("/api/v1/status")).json()
        pri = (await c.get("/api/v1/priorities")).json()
    assert st["state"] == "estop"
    assert pri["version"] == r.json()["version"] and pri["weights"]["throughput"] == pytest.approx(0.5)


async def test_opcua_writes_and_methods_get_a_bad_status_and_change_nothing(app: InProcess) -> None:
    async with app.client("operator") as c:
        for step in ("reset", "start"):
            assert (await c.post(f"/api/v1/control/{step}")).status_code == 200
    await settle(app)
    client = Client(app.opcua, timeout=10)
    async with client:
        ns = await client.get_namespace_index(NS_URI)
        pri = await client.nodes.objects.get_child([f"{ns}:Optimiser", f"{ns}:Priorities"])
        energy = await pri.get_child(f"{ns}:Energy")
        opt = await client.nodes.objects.get_child([f"{ns}:Optimiser"])
        before = await state(app)
        app.disk.full = True
        try:
            with pytest.raises(ua.UaStatusCodeError) as write:
                await energy.write_value(ua.DataValue(ua.Variant(0.9, ua.VariantType.Double)))
            with pytest.raises(ua.UaStatusCodeError) as call:
                await pri.call_method(f"{ns}:SetPriorities", [0.5, 0.1, 0.1, 0.1, 0.1, 0.1])
            after = await state(app)
            # The e-stop method still stops the cell.
            stopped = await opt.call_method(f"{ns}:EmergencyStop")
        finally:
            app.disk.full = False
    assert ua.StatusCode(write.value.code).is_bad() and ua.StatusCode(call.value.code).is_bad()
    assert after == before
    assert stopped == "estop" and app.runtime.state == "estop"


async def test_interleaved_changes_each_get_their_own_result_and_attribution(app: InProcess) -> None:
    """Two PUTs whose audit writes overlap: each answer is its own weights and entry, and the log's order is the
    order they took effect in."""
    async with app.client("operator") as c:
        assert (await c.delete("/api/v1/policies/pin")).status_code == 200
    candidates = [[1.0 if i == k else 0.02 for i in range(6)] for k in range(6)]
    chosen = {app.runtime.store.select(w).id: w for w in candidates}
    assert len(chosen) >= 2, "the archive picks one entry for every corner"
    (id1, w1), (id2, w2) = list(chosen.items())[:2]
    original = app.disk.execute

    def slow(sql: str, *args: Any) -> sqlite3.Cursor:
        if sql.startswith("INSERT"):
            time.sleep(0.3)
        return original(sql, *args)

    app.disk.execute = slow  # type: ignore[method-assign]
    try:
        async with app.client("operator") as a, app.client("admin") as b:
            r1, r2 = await asyncio.gather(
                a.put("/api/v1/priorities", json={"weights": w1}), b.put("/api/v1/priorities", json={"weights": w2})
            )
    finally:
        app.disk.execute = original  # type: ignore[method-assign]
    for r, w, entry in ((r1, w1, id1), (r2, w2, id2)):
        assert r.status_code == 200, r.text
        assert r.json()["requested"] == pytest.approx([x / sum(w) for x in w])
        assert r.json()["entry"] == entry
    async with app.client("viewer") as c:
        rows = (await c.get("/api/v1/audit", params={"action": "priorities", "limit": 2})).json()["records"]
        now = (await c.get("/api/v1/priorities")).json()["weights"]
    last, first = rows
    assert {last["actor"], first["actor"]} == {"operator-key", "admin-key"}
    assert first["new"] == last["old"]  # one after the other, never both from the same old state
    assert list(now.values()) == pytest.approx(last["new"])  # the state is what the newest record says


async def test_an_estop_does_not_wait_for_a_hung_audit_disk(app: InProcess) -> None:
    """A record that takes longer than HALT_AUDIT_TIMEOUT: the answer comes first and says it is unconfirmed."""
    from service.runtime import HALT_AUDIT_TIMEOUT

    async with app.client("operator") as c:
        for step in ("reset", "start"):
            assert (await c.post(f"/api/v1/control/{step}")).status_code == 200
    original = app.disk.execute

    def hung(sql: str, *args: Any) -> sqlite3.Cursor:
        if sql.startswith("INSERT"):
            time.sleep(HALT_AUDIT_TIMEOUT + 3.0)
        return original(sql, *args)

    app.disk.execute = hung  # type: ignore[method-assign]
    try:
        async with app.client("operator") as c:
            t0 = time.monotonic()
            r = await c.post("/api/v1/control/estop")
            waited = time.monotonic() - t0
            assert app.runtime.state == "estop"  # at once, not after the record
    finally:
        app.disk.execute = original  # type: ignore[method-assign]
    assert r.status_code == 200 and r.json()["state"] == "estop", r.text
    assert r.json()["audit_error"] == (
        f"the audit record was not confirmed within {HALT_AUDIT_TIMEOUT:g} s; "
        "the emergency stop took effect but is not in the audit log"
    )
    assert waited < HALT_AUDIT_TIMEOUT + 3.0  # it did not wait for the disk
    for _ in range(100):  # the record lands once the disk answers
        if not app.runtime._tasks:
            break
        await asyncio.sleep(0.1)
    async with app.client("viewer") as c:
        last = (await c.get("/api/v1/audit", params={"limit": 1})).json()["records"][0]
    assert last["action"] == "estop" and last["new"] == "estop"
