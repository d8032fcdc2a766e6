"""OPC UA against the real process: security, roles, writes, methods and subscriptions (asyncua client)."""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, Node, ua
from asyncua.common.subscription import DataChangeNotif
from asyncua.crypto import cert_gen
from cryptography.x509.oid import ExtendedKeyUsageOID

from tests.service.conftest import Service

NS_URI = "urn:apo-morl:sorting-cell"
CLIENT_URI = "urn:apo-morl:test-client"
OBJ = ("throughput", "cycle_time", "energy", "precision", "wear", "safety")


@pytest.fixture(scope="module")
def client_cert(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("client-pki")
    key, cert = d / "key.pem", d / "cert.der"
    asyncio.run(
        cert_gen.setup_self_signed_certificate(
            key, cert, CLIENT_URI, "localhost", [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": "apo-morl tests"}
        )
    )
    return cert, key


@asynccontextmanager
async def connect(
    svc: Service,
    cert: tuple[Path, Path] | None,
    role: str | None,
    mode: str = "SignAndEncrypt",
    password: str | None = None,
) -> AsyncIterator[Client]:
    client = Client(svc.endpoint, timeout=10)
    if cert is not None:
        svc.trust(cert[0])
        client.application_uri = CLIENT_URI
        await client.set_security_string(f"Basic256Sha256,{mode},{cert[0]},{cert[1]}")
    if role is not None:
        client.set_user(role)
        client.set_password(password if password is not None else svc.password(role))
    async with client:
        yield client


async def node(client: Client, *path: str) -> Node:
    ns = await client.get_namespace_index(NS_URI)
    return await client.nodes.objects.get_child([f"{ns}:{p}" for p in path])


def rest_status(svc: Service) -> dict:
    with svc.client("viewer") as c:
        return c.get("/api/v1/status").json()


def entries(svc: Service) -> list[dict]:
    with svc.client("viewer") as c:
        return c.get("/api/v1/policies").json()["entries"]


async def test_anonymous_and_none_endpoint_refused_outside_dev(
    service: Service, client_cert: tuple[Path, Path]
) -> None:
    with pytest.raises((ua.UaError, OSError, asyncio.TimeoutError, ConnectionError)):
        async with connect(service, None, None):
            pass
    with pytest.raises(ua.UaError):  # a secure channel, but no user
        async with connect(service, client_cert, None):
            pass
    with pytest.raises(ua.UaError):
        async with connect(service, client_cert, "operator", password="wrong"):
            pass


async def test_operator_sets_priorities_by_method_and_the_entry_switches(
    service: Service, client_cert: tuple[Path, Path]
) -> None:
    active = rest_status(service)["active"]["entry"]
    target = next(e for e in entries(service) if e["id"] != active)
    async with connect(service, client_cert, "operator") as c:
        pri = await node(c, "Optimiser", "Priorities")
        ns = await c.get_namespace_index(NS_URI)
        result = await pri.call_method(f"{ns}:SetPriorities", [target["weights"][o] for o in OBJ])
        assert result == target["id"]
        active_id = await node(c, "Optimiser", "ActivePolicy", "Id")
        deadline = time.monotonic() + 5
        while await active_id.read_value() != target["id"]:
            assert time.monotonic() < deadline, "ActivePolicy/Id never changed"
            await asyncio.sleep(0.05)
    st = rest_status(service)
    assert st["active"]["entry"] == target["id"]
    assert st["last_switch"]["interface"] == "opcua"
    with service.client("viewer") as h:
        rec = h.get("/api/v1/audit", params={"action": "priorities", "limit": 1}).json()["records"][0]
    assert rec["interface"] == "opcua" and rec["actor"] == "operator" and rec["role"] == "operator"


async def test_variable_writes_checked_for_range_and_type(service: Service, client_cert: tuple[Path, Path]) -> None:
    async with connect(service, client_cert, "operator") as c:
        throughput = await node(c, "Optimiser", "Priorities", "Throughput")
        await throughput.write_value(ua.DataValue(ua.Variant(1.0, ua.VariantType.Double)))  # a share: at most 1
        w = rest_status(service)["requested_weights"]
        assert w["throughput"] == max(w.values())
        before = rest_status(service)["requested_weights"]
        with pytest.raises(ua.uaerrors.BadOutOfRange):
            await throughput.write_value(ua.DataValue(ua.Variant(-1.0, ua.VariantType.Double)))
        with pytest.raises(ua.uaerrors.BadTypeMismatch):
            await throughput.write_value(ua.DataValue(ua.Variant("high", ua.VariantType.String)))
        assert rest_status(service)["requested_weights"] == before
        price = await node(c, "Optimiser", "Context", "EnergyPrice")
        with pytest.raises(ua.uaerrors.BadOutOfRange):
            await price.write_value(ua.DataValue(ua.Variant("free", ua.VariantType.String)))
        assert rest_status(service)["context"]["energy_price"] == "normal"
        await price.write_value(ua.DataValue(ua.Variant("peak", ua.VariantType.String)))
        assert rest_status(service)["context"]["energy_price"] == "peak"
        await price.write_value(ua.DataValue(ua.Variant("normal", ua.VariantType.String)))
        before = rest_status(service)["requested_weights"]  # a context sets the weights
        pri = await node(c, "Optimiser", "Priorities")
        ns = await c.get_namespace_index(NS_URI)
        with pytest.raises(ua.uaerrors.BadOutOfRange):
            await pri.call_method(f"{ns}:SetPriorities", [0.5, -0.5, 0.2, 0.2, 0.3, 0.3])
        with pytest.raises(ua.UaStatusCodeError):
            await pri.call_method(f"{ns}:SetPriorities", [0.5, 0.5])
        with pytest.raises(ua.uaerrors.BadTooManyArguments):  # six scalars instead of one Double[6]
            await pri.call_method(f"{ns}:SetPriorities", 0.5, 0.1, 0.1, 0.1, 0.1, 0.1)
        opt = await node(c, "Optimiser")
        with pytest.raises(ua.uaerrors.BadInvalidArgument):
            await opt.call_method(f"{ns}:SelectPolicy", "no-such-entry")
    assert rest_status(service)["requested_weights"] == before


async def test_viewer_reads_but_may_not_write_or_call(service: Service, client_cert: tuple[Path, Path]) -> None:
    rejected = service.metric("apo_rejected_inputs_total", 'interface="opcua"')
    before = rest_status(service)["requested_weights"]
    async with connect(service, client_cert, "viewer", mode="Sign") as c:
        ticks = await node(c, "Optimiser", "LoopStats", "Ticks")
        assert await ticks.read_value() > 0
        pos = await node(
            c, "MotionDeviceSystem", "MotionDevices", "UR5", "Axes", "Axis_2", "ParameterSet", "ActualPosition"
        )
        assert isinstance(await pos.read_value(), float)
        throughput = await node(c, "Optimiser", "Priorities", "Throughput")
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await throughput.write_value(ua.DataValue(ua.Variant(0.9, ua.VariantType.Double)))
        opt = await node(c, "Optimiser")
        ns = await c.get_namespace_index(NS_URI)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await opt.call_method(f"{ns}:EmergencyStop")
    st = rest_status(service)
    assert st["requested_weights"] == before and st["state"] == "running"
    assert service.metric("apo_rejected_inputs_total", 'interface="opcua"') >= rejected + 2


async def test_subscription_receives_tick_updates_at_a_clamped_interval(
    service: Service, client_cert: tuple[Path, Path]
) -> None:
    seen: list[float] = []

    class Handler:
        def datachange_notification(self, node: Node, val: Any, data: DataChangeNotif) -> None:
            seen.append(float(val))

    async with connect(service, client_cert, "viewer") as c:
        sub = await c.create_subscription(10, Handler())  # asks for 10 ms
        assert sub.parameters.RequestedPublishingInterval >= 50.0
        ticks = await node(c, "Optimiser", "LoopStats", "Ticks")
        await sub.subscribe_data_change(ticks, sampling_interval=ua.Double(0))
        await asyncio.sleep(2.0)
        await sub.delete()
    assert len(seen) >= 10, seen
    assert all(b > a for a, b in itertools.pairwise(seen))


async def test_emergency_stop_method_latches(service: Service, client_cert: tuple[Path, Path]) -> None:
    async with connect(service, client_cert, "operator") as c:
        opt = await node(c, "Optimiser")
        ns = await c.get_namespace_index(NS_URI)
        assert await opt.call_method(f"{ns}:EmergencyStop") == "estop"
        estop = await node(c, "MotionDeviceSystem", "SafetyStates", "SafetyState", "ParameterSet", "EmergencyStop")
        deadline = time.monotonic() + 2
        while not await estop.read_value():
            assert time.monotonic() < deadline
            await asyncio.sleep(0.05)
    assert rest_status(service)["state"] == "estop"
    with service.client("operator") as h:
        assert h.post("/api/v1/control/reset").json()["state"] == "stopped"
        assert h.post("/api/v1/control/start").json()["state"] == "running"
