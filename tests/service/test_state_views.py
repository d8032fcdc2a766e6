"""One owner of the cell's state: REST and OPC UA are views of the same versioned record.

Against the real, secured process (SignAndEncrypt, a trusted client certificate): a REST PUT
shows on the OPC UA Priorities and Weights nodes, an OPC UA write shows on GET /priorities with
its source, SetContext and POST /context show on the Context nodes, single-node writes set
their share and count under concurrency, and interleaved PUTs each get their own version.
"""

from __future__ import annotations

import asyncio
import itertools
import re
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from asyncua import Client, ua
from asyncua.crypto import cert_gen
from cryptography.x509.oid import ExtendedKeyUsageOID

from policy_store import ProductionContext
from policy_store.context import ContextRules, apply_floor, context_weights
from tests.service.conftest import Service
from tests.service.test_opcua import CLIENT_URI, NS_URI, connect, node

OBJ = ("throughput", "cycle_time", "energy", "precision", "wear", "safety")
NODES = ("Throughput", "CycleTime", "Energy", "Precision", "Wear", "Safety")
CONTEXT_NODES = {
    "DemandRatio": "demand_ratio",
    "EnergyPrice": "energy_price",
    "QualityAudit": "quality_audit",
    "MaintenanceDue": "maintenance_due",
    "PeoplePresent": "people_present",
    "Hour": "hour",
}


@pytest.fixture(scope="module")
def cert(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A client certificate for `connect`, which puts it in the service's trust list."""
    d = tmp_path_factory.mktemp("client-pki")
    key, crt = d / "key.pem", d / "cert.der"
    asyncio.run(
        cert_gen.setup_self_signed_certificate(
            key, crt, CLIENT_URI, "localhost", [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": "apo-morl tests"}
        )
    )
    return crt, key


def get(svc: Service, path: str, **params: str | int) -> dict:
    with svc.client("viewer") as c:
        r = c.get(path, params=params)
        assert r.status_code == 200, r.text
        return r.json()


def put(svc: Service, weights: list[float], role: str = "operator") -> dict:
    with svc.client(role) as c:
        r = c.put("/api/v1/priorities", json={"weights": weights})
    assert r.status_code == 200, r.text
    return r.json()


def priorities(svc: Service) -> dict:
    return get(svc, "/api/v1/priorities")


def weights_of(p: dict) -> list[float]:
    return [p["weights"][o] for o in OBJ]


def rows(svc: Service, action: str, limit: int = 1) -> list[dict]:
    return get(svc, "/api/v1/audit", action=action, limit=limit)["records"]


async def opcua_priorities(c: Client) -> tuple[list[float], list[float]]:
    """The six per-objective nodes and the Weights array."""
    shares = [await (await node(c, "Optimiser", "Priorities", n)).read_value() for n in NODES]
    array = await (await node(c, "Optimiser", "Priorities", "Weights")).read_value()
    return shares, list(array)


async def opcua_context(c: Client) -> dict:
    out = {}
    for name, attr in CONTEXT_NODES.items():
        out[attr] = await (await node(c, "Optimiser", "Context", name)).read_value()
    return out


def double_array(values: list[float]) -> ua.DataValue:
    return ua.DataValue(ua.Variant([float(v) for v in values], ua.VariantType.Double))


def version_in(detail: str) -> int:
    """The record version a priorities audit row names ("... -> 7, ...")."""
    m = re.search(r"-> (\d+),", detail)
    assert m is not None, detail
    return int(m.group(1))


def double(value: float) -> ua.DataValue:
    return ua.DataValue(ua.Variant(float(value), ua.VariantType.Double))


# Runs first in the module (pytest keeps file order), so this is the process's first switch.
def test_the_first_switch_is_audited_with_the_entry_that_was_running(service: Service) -> None:
    running = get(service, "/api/v1/status")["active"]["entry"]
    entries = get(service, "/api/v1/policies")["entries"]
    target = next(e for e in entries if e["id"] != running)
    put(service, [target["weights"][o] for o in OBJ])
    deadline = time.monotonic() + 10
    while not rows(service, "switch"):
        assert time.monotonic() < deadline, "no switch record"
        time.sleep(0.05)
    first = rows(service, "switch", 5)[-1]
    assert first["old"] == running and first["new"] == target["id"], first


async def test_a_rest_put_shows_on_the_opcua_priorities_and_weights_nodes(
    service: Service, cert: tuple[Path, Path]
) -> None:
    w = [0.1, 0.3, 0.05, 0.25, 0.2, 0.1]
    async with connect(service, cert, "viewer") as c:
        answer = put(service, w)
        service.wait_ticks(3)  # the next snapshot, and then some for the publishing task
        shares, array = await opcua_priorities(c)
    assert shares == pytest.approx(w) and array == pytest.approx(w)
    p = priorities(service)
    assert p["source"] == "rest" and p["weights_source"] == "rest"  # not "context": the record says who set it
    assert p["version"] == answer["version"] and answer["source"] == "rest"
    assert get(service, "/api/v1/status")["state_version"] >= answer["version"]


async def test_an_opcua_weights_write_shows_in_rest_with_source_opcua(
    service: Service, cert: tuple[Path, Path]
) -> None:
    before = priorities(service)["version"]
    w = [2.0, 1.0, 1.0, 0.5, 0.5, 1.0]  # any non-negative shares; stored normalised, like REST
    w = [x / 6.0 for x in w]
    async with connect(service, cert, "operator") as c:
        await (await node(c, "Optimiser", "Priorities", "Weights")).write_value(double_array(w))
        p = priorities(service)  # at once: the write's answer came after the record changed
        assert weights_of(p) == pytest.approx(np.array(w) / sum(w))
        assert p["source"] == "opcua" and p["version"] == before + 1
        service.wait_ticks(3)
        shares, array = await opcua_priorities(c)
    assert shares == pytest.approx(weights_of(p)) and array == pytest.approx(weights_of(p))
    rec = rows(service, "priorities")[0]
    assert rec["interface"] == "opcua" and rec["actor"] == "operator"
    assert rec["new"] == pytest.approx(weights_of(p)) and f"-> {p['version']}," in rec["detail"]


@pytest.mark.parametrize(
    ("value", "error"),
    [
        (ua.Variant([0.5] * 5, ua.VariantType.Double), ua.uaerrors.BadInvalidArgument),  # five values
        (ua.Variant([0.5] * 7, ua.VariantType.Double), ua.uaerrors.BadInvalidArgument),
        (ua.Variant([float("nan")] + [0.1] * 5, ua.VariantType.Double), ua.uaerrors.BadOutOfRange),
        (ua.Variant([2e6] + [0.1] * 5, ua.VariantType.Double), ua.uaerrors.BadOutOfRange),
        (ua.Variant([0.0] * 6, ua.VariantType.Double), ua.uaerrors.BadOutOfRange),
        (ua.Variant(["a"] * 6, ua.VariantType.String), ua.uaerrors.BadTypeMismatch),
    ],
)
async def test_a_bad_weights_write_is_refused_by_the_rest_validator_and_changes_nothing(
    service: Service, cert: tuple[Path, Path], value: ua.Variant, error: type[Exception]
) -> None:
    before = priorities(service)
    refused = service.metric("apo_rejected_inputs_total", 'interface="opcua"')
    async with connect(service, cert, "operator") as c:
        with pytest.raises(error):
            await (await node(c, "Optimiser", "Priorities", "Weights")).write_value(ua.DataValue(value))
    assert priorities(service) == before
    assert service.metric("apo_rejected_inputs_total", 'interface="opcua"') == refused + 1


async def test_a_single_node_write_sets_that_share_and_rescales_the_others(
    service: Service, cert: tuple[Path, Path]
) -> None:
    w0 = np.array([0.1, 0.2, 0.3, 0.2, 0.1, 0.1])
    put(service, w0.tolist())
    async with connect(service, cert, "operator") as c:
        await (await node(c, "Optimiser", "Priorities", "Throughput")).write_value(double(0.5))
        got = weights_of(priorities(service))
        expected = np.concatenate([[0.5], w0[1:] * 0.5 / w0[1:].sum()])  # the others keep their ratios
        assert got == pytest.approx(expected)
        assert priorities(service)["source"] == "opcua"
        service.wait_ticks(3)
        shares, array = await opcua_priorities(c)
    assert shares == pytest.approx(expected) and array == pytest.approx(expected)


def _rescaled(w: np.ndarray, i: int, v: float) -> np.ndarray:
    out = w.copy()
    rest = np.arange(6) != i
    out[rest] *= (1.0 - v) / w[rest].sum()
    out[i] = v
    return out


async def test_concurrent_single_node_writes_both_take_effect(service: Service, cert: tuple[Path, Path]) -> None:
    """Two clients write different shares at once: the result is both writes in some order, never one lost."""
    w0 = np.array([0.1, 0.2, 0.3, 0.2, 0.1, 0.1])
    async with connect(service, cert, "operator") as a, connect(service, cert, "admin") as b:
        thr = await node(a, "Optimiser", "Priorities", "Throughput")
        safety = await node(b, "Optimiser", "Priorities", "Safety")
        for _ in range(5):
            put(service, w0.tolist())
            await asyncio.gather(thr.write_value(double(0.4)), safety.write_value(double(0.3)))
            got = np.array(weights_of(priorities(service)))
            a_then_b = _rescaled(_rescaled(w0, 0, 0.4), 5, 0.3)
            b_then_a = _rescaled(_rescaled(w0, 5, 0.3), 0, 0.4)
            assert np.allclose(got, a_then_b) or np.allclose(got, b_then_a), got


async def test_set_context_and_post_context_update_the_context_nodes(service: Service, cert: tuple[Path, Path]) -> None:
    async with connect(service, cert, "operator") as c:
        ns = await c.get_namespace_index(NS_URI)
        ctx_obj = await node(c, "Optimiser", "Context")
        await ctx_obj.call_method(f"{ns}:SetContext", 1.4, "peak", True, False, False, 9.5)
        service.wait_ticks(3)
        assert await opcua_context(c) == {
            "demand_ratio": 1.4,
            "energy_price": "peak",
            "quality_audit": True,
            "maintenance_due": False,
            "people_present": False,
            "hour": 9.5,
        }
        p = priorities(service)
        assert p["source"] == "context" and p["context"]["energy_price"] == "peak"
        with service.client("operator") as h:
            r = h.post("/api/v1/context", json={"demand_ratio": 0.6, "people_present": True})
            assert r.status_code == 200, r.text
        service.wait_ticks(3)
        shown = await opcua_context(c)
        shares, _ = await opcua_priorities(c)
    assert shown == {
        "demand_ratio": 0.6,
        "energy_price": "normal",
        "quality_audit": False,
        "maintenance_due": False,
        "people_present": True,
        "hour": -1.0,  # no shift clock
    }
    assert shares == pytest.approx(r.json()["requested"])


async def test_an_explicit_put_resets_the_context_smoothing(service: Service) -> None:
    """The context after a PUT smooths from the PUT's weights, not from the context's earlier weights."""
    with service.client("operator") as c:
        assert c.post("/api/v1/context", json={"energy_price": "peak"}).status_code == 200
    explicit = np.array([0.4, 0.1, 0.1, 0.1, 0.1, 0.2])
    put(service, explicit.tolist())
    ctx = {"people_present": True}
    with service.client("operator") as c:
        r = c.post("/api/v1/context", json=ctx)
    assert r.status_code == 200, r.text
    rules = ContextRules()
    target = context_weights(ProductionContext.model_validate(ctx), rules)
    expected = apply_floor(rules.alpha * explicit + (1 - rules.alpha) * target, rules.floor)
    assert r.json()["requested"] == pytest.approx(expected.tolist())


async def test_interleaved_puts_each_get_their_own_result_version_and_audit_row(service: Service) -> None:
    """Twelve PUTs from two clients at once: twelve versions, each answer its own weights, one audit row each."""
    candidates = [[(i * 7 + k * 3) % 10 / 10 + 0.05 for i in range(6)] for k in range(12)]
    before = priorities(service)["version"]
    start_row = rows(service, "priorities")[0]["id"]

    async def send(client: httpx.AsyncClient, w: list[float]) -> dict:
        r = await client.put("/api/v1/priorities", json={"weights": w})
        assert r.status_code == 200, r.text
        return r.json() | {"sent": w}

    h = {"operator": service.key("operator"), "admin": service.key("admin")}
    async with (
        httpx.AsyncClient(base_url=service.url, headers={"Authorization": f"Bearer {h['operator']}"}) as a,
        httpx.AsyncClient(base_url=service.url, headers={"Authorization": f"Bearer {h['admin']}"}) as b,
    ):
        answers = await asyncio.gather(*(send(a if k % 2 else b, w) for k, w in enumerate(candidates)))
    versions = sorted(x["version"] for x in answers)
    assert versions == list(range(before + 1, before + 13))  # one version each, none shared, none skipped
    for x in answers:
        assert x["requested"] == pytest.approx(np.array(x["sent"]) / sum(x["sent"]))
    records = [r for r in rows(service, "priorities", 50) if r["id"] > start_row]
    assert len(records) == 12
    by_version = {version_in(r["detail"]): r for r in records}
    for x in answers:
        rec = by_version[x["version"]]
        assert rec["new"] == pytest.approx(x["requested"])
    chain = [by_version[v] for v in versions]
    for older, newer in itertools.pairwise(chain):
        assert newer["old"] == pytest.approx(older["new"])  # each applied on top of the one before
    assert {r["actor"] for r in records} == {"operator-key", "admin-key"}
    assert priorities(service)["version"] == versions[-1]


async def test_a_pin_over_opcua_shows_as_source_pin_and_the_weights_return_on_unpin(
    service: Service, cert: tuple[Path, Path]
) -> None:
    w = [0.3, 0.1, 0.1, 0.2, 0.1, 0.2]
    put(service, w)
    entry = get(service, "/api/v1/policies")["entries"][0]["id"]
    async with connect(service, cert, "operator") as c:
        ns = await c.get_namespace_index(NS_URI)
        assert await (await node(c, "Optimiser")).call_method(f"{ns}:SelectPolicy", entry) == entry
    p = priorities(service)
    assert p["source"] == "pin" and p["pinned"] == entry and p["weights_source"] == "rest"
    assert weights_of(p) == pytest.approx(w)  # a pin leaves the weights as they were
    assert rows(service, "pin")[0]["interface"] == "opcua"
    with service.client("operator") as h:
        r = h.delete("/api/v1/policies/pin")
    assert r.status_code == 200 and r.json()["source"] == "rest"
    p = priorities(service)
    assert p["source"] == "rest" and p["pinned"] is None and weights_of(p) == pytest.approx(w)


async def test_a_share_write_over_a_corner_gives_the_others_equal_shares(
    service: Service, cert: tuple[Path, Path]
) -> None:
    put(service, [1.0, 0, 0, 0, 0, 0])
    async with connect(service, cert, "operator") as c:
        throughput = await node(c, "Optimiser", "Priorities", "Throughput")
        await throughput.write_value(double(0.4))
        assert weights_of(priorities(service)) == pytest.approx([0.4] + [0.12] * 5)
        put(service, [1.0, 0, 0, 0, 0, 0])
        await throughput.write_value(double(0.0))  # not "all zero": the other five share the whole
        assert weights_of(priorities(service)) == pytest.approx([0.0] + [0.2] * 5)
