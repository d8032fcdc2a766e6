"""The safety input: a scanner's separation distance, written over OPC UA by the safety role only.

Against the real service process (its control core in a process of its own): the reading
reaches the core's filter, a restricted-zone reading brings a protective stop, and no other
role may write it, nor may the safety role write anything else. In --dev it can also be set
over REST, so tests and demos can place the person.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import pytest
from asyncua import ua

from tests.service.conftest import Service, start_service
from tests.service.test_opcua import NS_URI, client_cert, connect, node  # noqa: F401  (a fixture)

SEPARATION = ("MotionDeviceSystem", "SafetyStates", "SafetyState", "ParameterSet", "SeparationDistance")
ZONE = ("MotionDeviceSystem", "SafetyStates", "SafetyState", "ParameterSet", "Zone")


def _safety(svc: Service) -> dict:
    with svc.client("viewer") as c:
        return c.get("/api/v1/status").json()["safety"]


def _wait(svc: Service, pred: Callable[[dict], object], timeout: float = 5.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        s = _safety(svc)
        if pred(s) or time.monotonic() > deadline:
            return s
        time.sleep(0.05)


def _double(v: float) -> ua.DataValue:
    return ua.DataValue(ua.Variant(v, ua.VariantType.Double))


async def test_safety_role_writes_the_separation_and_the_filter_stops_the_arm(
    service: Service,
    client_cert: tuple[Path, Path],  # noqa: F811
) -> None:
    async with connect(service, client_cert, "safety") as c:
        sep = await node(c, *SEPARATION)
        await sep.write_value(_double(0.3))  # inside the restricted zone (0.5 m)
        s = _wait(service, lambda s: s["protective_stop"])
        assert s["separation_input_m"] == pytest.approx(0.3)
        assert s["zone"] == "restricted"
        assert s["protective_stop"] is True
        assert await (await node(c, *ZONE)).read_value() == "restricted"
        await sep.write_value(_double(0.8))  # collaborative: reduced speed, no stop
        s = _wait(service, lambda s: not s["protective_stop"] and s["reduced_speed"])
        assert (s["zone"], s["protective_stop"], s["reduced_speed"]) == ("collaborative", False, True)
        with pytest.raises(ua.uaerrors.BadOutOfRange):
            await sep.write_value(_double(250.0))
        await sep.write_value(_double(-1.0))  # no reading: the simulated person alone
        s = _wait(service, lambda s: s["separation_input_m"] is None)
        assert s["separation_input_m"] is None and s["zone"] == "clear"
    with service.client("admin") as c:
        rows = c.get("/api/v1/audit", params={"limit": 50}).json()["records"]
    zones = [(r["old"], r["new"]) for r in rows if r["action"] == "safety_input"]
    assert ("clear", "restricted") in zones and ("restricted", "collaborative") in zones


async def test_only_the_safety_role_writes_it_and_it_writes_nothing_else(
    service: Service,
    client_cert: tuple[Path, Path],  # noqa: F811
) -> None:
    for role in ("operator", "admin"):
        async with connect(service, client_cert, role) as c:
            with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                await (await node(c, *SEPARATION)).write_value(_double(0.3))
    with service.client("viewer") as c:
        before = c.get("/api/v1/status").json()["requested_weights"]
    async with connect(service, client_cert, "safety") as c:
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await (await node(c, "Optimiser", "Priorities", "Throughput")).write_value(_double(0.9))
        opt = await node(c, "Optimiser")
        ns = await c.get_namespace_index(NS_URI)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await opt.call_method(f"{ns}:EmergencyStop")
    s = _safety(service)
    assert s["separation_input_m"] is None and not s["protective_stop"]
    with service.client("viewer") as c:
        assert c.get("/api/v1/status").json()["requested_weights"] == before


def test_rest_sets_it_in_dev_only(service: Service, tmp_path: Path) -> None:
    with service.client("admin") as c:
        r = c.put("/api/v1/safety/separation", json={"distance_m": 0.3})
    assert r.status_code == 403 and "safety role" in r.json()["detail"]
    assert _safety(service)["separation_input_m"] is None
    dev = start_service(tmp_path, None, dev=True)
    try:
        with dev.client("operator") as c:
            r = c.put("/api/v1/safety/separation", json={"distance_m": 0.3})
            assert r.status_code == 200 and r.json() == {"separation_m": 0.3, "zone": "restricted"}
            assert c.put("/api/v1/safety/separation", json={"distance_m": 1e9}).status_code == 422
        s = _wait(dev, lambda s: s["protective_stop"])
        assert s["protective_stop"] and s["zone"] == "restricted"
    finally:
        dev.stop()
