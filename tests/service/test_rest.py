"""REST against the real process: switching, roles, bad input, uploads, control, audit, metrics."""

from __future__ import annotations

import io
import json
import re
import tarfile
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.deploy.contract import COUNTERS, GAUGES, HISTOGRAMS
from tests.service.conftest import Service, make_archive

OBJ = ("throughput", "cycle_time", "energy", "precision", "wear", "safety")


def wait_active(svc: Service, entry: str, timeout: float = 5.0) -> dict:
    with svc.client() as c:
        deadline = time.monotonic() + timeout
        while True:
            st = c.get("/api/v1/status").json()
            if st["active"]["entry"] == entry:
                return st
            if time.monotonic() > deadline:
                raise AssertionError(f"active entry {st['active']['entry']!r}, expected {entry!r}")
            time.sleep(0.02)


def tar_dir(directory: Path, mutate: dict[str, bytes] | None = None) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        for p in sorted(f for f in directory.rglob("*") if f.is_file()):
            rel = p.relative_to(directory).as_posix()
            data = (mutate or {}).get(rel, p.read_bytes())
            info = tarfile.TarInfo(f"archive/{rel}")
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def test_health_status_and_metrics(service: Service) -> None:
    assert httpx.get(f"{service.url}/healthz").json()["status"] == "ok"
    with service.client("viewer") as c:
        st = c.get("/api/v1/status").json()
    assert st["state"] == "running"
    assert set(st["active"]["weights"]) == set(OBJ)
    assert st["archive"]["entries"] == 12
    assert st["loop"]["period_ms"] == 50.0
    before = service.metric("apo_ticks_total")
    service.wait_ticks(10)
    assert service.metric("apo_ticks_total") >= before + 10
    with service.client("viewer") as c:
        text = c.get("/metrics").text
    # Histogram buckets reach down to 10 us.
    assert 'apo_inference_seconds_bucket{le="1e-05"}' in text
    assert "apo_http_request_seconds_count" in text


def test_metrics_endpoint_exports_exactly_the_deploy_contract(service: Service) -> None:
    """deploy/ (alerts, dashboard) may rely on the contract's names; a renamed or new metric must update it."""
    with service.client("viewer") as c:
        text = c.get("/metrics").text
    # prometheus_client also writes each counter's and histogram's *_created as a gauge family of its own.
    types = {
        name: kind
        for name, kind in re.findall(r"^# TYPE (apo_\w+) (\w+)$", text, re.M)
        if not name.endswith("_created")
    }
    exported = {kind: {n for n, k in types.items() if k == kind} for kind in ("histogram", "counter", "gauge")}
    assert set(types.values()) <= {"histogram", "counter", "gauge"}, types
    assert exported["histogram"] == HISTOGRAMS
    assert exported["counter"] == COUNTERS
    assert exported["gauge"] == GAUGES


def test_counters_are_integers_and_empty_fields_are_left_out(service: Service) -> None:
    service.wait_ticks(5)
    with service.client("viewer") as c:
        raw = c.get("/api/v1/status").text
    st = json.loads(raw)
    for key in ("ticks", "late", "missed", "fallbacks", "switches", "rejected"):
        assert type(st["loop"][key]) is int, (key, st["loop"][key])
    assert re.search(r'"ticks":\d+[,}]', raw)  # 95, not 95.0
    for key in ("placed_ok", "misrouted", "dropped", "missed", "collisions", "episodes"):
        assert type(st["totals"][key]) is int, (key, st["totals"][key])
    assert type(st["kpis"]["placed_ok"]) is int
    with service.client("operator") as c:
        put = c.put("/api/v1/priorities", json={"weights": [1, 1, 1, 1, 1, 1]}).json()
        ctx = c.post("/api/v1/context", json={}).json()
    # Only the archive operations fill in archive and entries; elsewhere they are left out, not null.
    for body in (put, ctx):
        assert set(body) == {"requested", "entry", "mode", "switch_pending", "version", "source"}, body


def test_priorities_switch_the_active_entry(service: Service) -> None:
    with service.client("viewer") as c:
        entries = c.get("/api/v1/policies").json()["entries"]
        active = c.get("/api/v1/status").json()["active"]["entry"]
    target = next(e for e in entries if e["id"] != active)
    weights = [target["weights"][o] for o in OBJ]
    with service.client("operator") as c:
        r = c.put("/api/v1/priorities", json={"weights": weights})
    assert r.status_code == 200, r.text
    assert r.json()["entry"] == target["id"]
    st = wait_active(service, target["id"])
    assert st["last_switch"]["interface"] == "rest"
    assert 0.0 <= st["last_switch"]["latency_s"] < 1.0
    np.testing.assert_allclose([st["requested_weights"][o] for o in OBJ], np.array(weights) / sum(weights))
    with service.client("viewer") as c:
        got = c.get("/api/v1/priorities").json()
        audit = c.get("/api/v1/audit", params={"action": "switch", "limit": 5}).json()["records"]
    assert got["source"] == "rest"
    assert audit[0]["new"] == target["id"] and audit[0]["interface"] == "rest"
    assert service.metric("apo_switches_total", 'interface="rest"') >= 1


def test_context_moves_the_weights_towards_its_objective(service: Service) -> None:
    with service.client("operator") as c:
        # The context smooths from the weights in force (docs/service.md#state): start from uniform ones.
        assert c.put("/api/v1/priorities", json={"weights": [1, 1, 1, 1, 1, 1]}).status_code == 200
        r = c.post("/api/v1/context", json={"energy_price": "peak"})
        assert r.status_code == 200, r.text
        st = c.get("/api/v1/status").json()
        assert st["context"]["energy_price"] == "peak"
        w = st["requested_weights"]
        assert w["energy"] == max(w.values())
        c.post("/api/v1/context", json={})


@pytest.mark.parametrize(
    ("role", "method", "path", "body", "expected"),
    [
        (None, "GET", "/api/v1/status", None, 401),
        ("bogus", "GET", "/api/v1/status", None, 401),
        ("viewer", "GET", "/api/v1/status", None, 200),
        ("viewer", "PUT", "/api/v1/priorities", {"weights": [1, 1, 1, 1, 1, 1]}, 403),
        ("operator", "PUT", "/api/v1/priorities", {"weights": [1, 1, 1, 1, 1, 1]}, 200),
        ("viewer", "POST", "/api/v1/control/stop", None, 403),
        ("operator", "POST", "/api/v1/archive/rollback", None, 403),
        ("admin", "GET", "/api/v1/audit", None, 200),
    ],
)
def test_roles(service: Service, role: str | None, method: str, path: str, body: dict | None, expected: int) -> None:
    headers = {"Authorization": "Bearer not-a-key"} if role == "bogus" else {}
    with service.client(None if role == "bogus" else role) as c:
        r = c.request(method, path, json=body, headers=headers)
    assert r.status_code == expected, r.text
    if expected == 401:
        assert "key" in r.json()["detail"]
    if expected == 403:
        assert "requires" in r.json()["detail"]


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ({"weights": [0.5, 0.5, 0, 0, 0]}, "6"),
        ({"weights": [0.5, -0.1, 0.2, 0.2, 0.1, 0.1]}, "non-negative"),
        ({"weights": [0, 0, 0, 0, 0, 0]}, "all be zero"),
        ({"weights": ["a", 0, 0, 0, 0, 1]}, "weights"),
        ({"weights": [1e400, 0, 0, 0, 0, 1]}, "finite"),
        ({}, "weights"),
    ],
)
def test_bad_priorities_are_refused_and_change_nothing(service: Service, body: dict, needle: str) -> None:
    with service.client("viewer") as c:
        before = c.get("/api/v1/status").json()
    rejected = service.metric("apo_rejected_inputs_total")
    with service.client("operator") as c:
        r = c.put(
            "/api/v1/priorities",
            content=json.dumps(body).replace("Infinity", "1e400"),
            headers={"content-type": "application/json"},
        )
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert any("weights" in d["loc"] for d in detail), detail
    assert needle in json.dumps(detail)
    with service.client("viewer") as c:
        after = c.get("/api/v1/status").json()
    assert after["requested_weights"] == before["requested_weights"]
    assert after["active"]["entry"] == before["active"]["entry"]
    if needle in ("non-negative", "all be zero", "finite"):  # refused by the runtime, so counted
        assert service.metric("apo_rejected_inputs_total") > rejected


def test_bad_context_is_refused(service: Service) -> None:
    with service.client("operator") as c:
        before = c.get("/api/v1/priorities").json()
        r = c.post("/api/v1/context", json={"demand_ratio": -2})
        assert r.status_code == 422
        assert r.json()["detail"][0]["loc"][-1] == "demand_ratio"
        r = c.post("/api/v1/context", json={"energy_price": "free"})
        assert r.status_code == 422
        assert c.get("/api/v1/priorities").json() == before


def test_pin_and_unpin(service: Service) -> None:
    with service.client("viewer") as c:
        entries = c.get("/api/v1/policies").json()["entries"]
        active = c.get("/api/v1/status").json()["active"]["entry"]
        assert c.get("/api/v1/policies/nope").status_code == 404
        one = c.get(f"/api/v1/policies/{entries[0]['id']}").json()
        assert one["id"] == entries[0]["id"] and set(one["objectives"]) == set(OBJ)
    target = next(e["id"] for e in entries if e["id"] != active)
    with service.client("operator") as c:
        assert c.post("/api/v1/policies/nope/pin").status_code == 404
        assert c.post(f"/api/v1/policies/{target}/pin").json()["entry"] == target
        wait_active(service, target)
        assert c.get("/api/v1/policies").json()["pinned"] == target
        assert c.delete("/api/v1/policies/pin").status_code == 200
        assert c.get("/api/v1/policies").json()["pinned"] is None


def test_corrupt_upload_keeps_the_active_archive(service: Service, archives: dict[str, Path]) -> None:
    with service.client("viewer") as c:
        before = c.get("/api/v1/archive").json()
    manifest = json.loads((archives["b"] / "manifest.json").read_text())
    onnx_name = manifest["entries"][0]["file"]
    cases = [
        (b"this is not an archive", 400),
        (tar_dir(archives["b"], {onnx_name: b"garbage onnx bytes"}), 422),  # sha256 mismatch
        (tar_dir(archives["b"], {"manifest.json": b"{not json"}), 422),
    ]
    with service.client("admin") as c:
        for data, code in cases:
            r = c.post("/api/v1/archive", files={"archive": ("a.tar.gz", data, "application/gzip")})
            assert r.status_code == code, r.text
            assert c.get("/api/v1/archive").json() == before
    with service.client("viewer") as c:
        refused = c.get("/api/v1/audit", params={"action": "archive_refused"}).json()["records"]
    assert len(refused) >= 2 and all(r["interface"] == "rest" for r in refused)


def test_an_upload_whose_graphs_the_core_refuses_answers_the_loaders_reason(
    service: Service, archives: dict[str, Path], tmp_path: Path
) -> None:
    """The interface checks manifest and checksums; the graphs are the core's Load: its error is the answer."""
    from policy_store.manifest import read_manifest, sha256_file, write_manifest

    broken = tmp_path / "broken"
    make_archive(broken, 4, id_prefix="x")
    policy = next(broken.rglob("*.onnx"))
    policy.write_bytes(policy.read_bytes()[:100])  # no graph, with the checksum the manifest says
    m = read_manifest(broken)
    entries = [e.model_copy(update={"sha256": sha256_file(broken / e.file)}) for e in m.entries]
    write_manifest(m.model_copy(update={"entries": entries}), broken)
    nan = make_archive(tmp_path / "nan", 4, nan_output=True, id_prefix="n")
    with service.client("viewer") as c:
        before = c.get("/api/v1/archive").json()
    with service.client("admin") as c:
        for archive, kind, reason in (
            (broken, "GraphLoadError", "ONNX Runtime cannot load the graph"),
            (nan, "NonFiniteOutputError", "warm-up action is not finite"),
        ):
            r = c.post("/api/v1/archive", files={"archive": ("a.tar.gz", tar_dir(archive), "application/gzip")})
            assert r.status_code == 422, r.text
            (detail,) = r.json()["detail"]
            assert detail["type"] == kind and reason in detail["msg"] and ".onnx" in detail["msg"], detail
            assert "control core" not in detail["msg"], detail  # the loader's message, not a wrapper's
            assert c.get("/api/v1/archive").json() == before
            refused = c.get("/api/v1/audit", params={"action": "archive_refused"}).json()["records"]
            assert any(reason in rec["detail"] for rec in refused), refused


def test_upload_hot_swaps_and_rollback_restores(service: Service, archives: dict[str, Path]) -> None:
    with service.client("viewer") as c:
        before = c.get("/api/v1/archive").json()
    with service.client("operator") as c:  # an operator may not upload
        r = c.post("/api/v1/archive", files={"archive": ("b.tar.gz", tar_dir(archives["b"]), "application/gzip")})
        assert r.status_code == 403
    with service.client("admin") as c:
        r = c.post("/api/v1/archive", files={"archive": ("b.tar.gz", tar_dir(archives["b"]), "application/gzip")})
        assert r.status_code == 200, r.text
        assert r.json()["entries"] == 8
        wait_active(service, r.json()["entry"])
        info = c.get("/api/v1/archive").json()
        assert info["version"] == before["version"] + 1 and info["entries"] == 8
        r = c.post("/api/v1/archive/rollback")
        assert r.status_code == 200, r.text
        assert c.get("/api/v1/archive").json()["id"] == before["id"]
        assert c.get("/api/v1/status").json()["state"] == "running"


def test_control_estop_latches_until_reset(service: Service) -> None:
    with service.client("operator") as c:
        assert c.post("/api/v1/control/estop").json()["state"] == "estop"
        r = c.post("/api/v1/control/start")
        assert r.status_code == 409 and "reset" in r.json()["detail"]
        assert c.get("/api/v1/status").json()["state"] == "estop"
        assert service.metric("apo_estop") == 1.0
        assert c.post("/api/v1/control/bogus").status_code == 422
        assert c.post("/api/v1/control/reset").json()["state"] == "stopped"
        assert c.post("/api/v1/control/start").json()["state"] == "running"
        records = c.get("/api/v1/audit", params={"limit": 10}).json()["records"]
    actions = [r["action"] for r in records]
    assert {"estop", "reset", "start"} <= set(actions)
    estop = next(r for r in records if r["action"] == "estop")
    assert estop["old"] == "running" and estop["new"] == "estop" and estop["role"] == "operator"


def test_openapi_lists_every_route_with_a_response_model(service: Service) -> None:
    spec = httpx.get(f"{service.url}/openapi.json").json()
    paths = spec["paths"]
    for p in (
        "/api/v1/status",
        "/api/v1/priorities",
        "/api/v1/context",
        "/api/v1/policies",
        "/api/v1/policies/{entry_id}",
        "/api/v1/policies/{entry_id}/pin",
        "/api/v1/policies/pin",
        "/api/v1/archive",
        "/api/v1/archive/rollback",
        "/api/v1/control/{command}",
        "/api/v1/audit",
        "/healthz",
        "/readyz",
        "/metrics",
    ):
        assert p in paths, p
    for p, ops in paths.items():
        for method, op in ops.items():
            assert "200" in op["responses"], (method, p)
            assert op["responses"]["200"].get("content"), (method, p)
