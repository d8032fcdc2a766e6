"""OPC UA writes obey the REST rules (one validator): out-of-range values get a Bad code and change nothing."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from asyncua import ua

from service.validation import STATUS, Kind
from tests.service.conftest import Service
from tests.service.test_opcua import NS_URI, client_cert, connect, node, rest_status  # noqa: F401 (fixture)

PRIORITY = ("Optimiser", "Priorities", "Throughput")


@pytest.mark.parametrize("value", [2.0, 1e9, -0.1, math.nan, math.inf])
async def test_a_priority_share_outside_0_1_is_refused(
    service: Service,
    client_cert: tuple[Path, Path],  # noqa: F811
    value: float,
) -> None:
    before = rest_status(service)["requested_weights"]
    async with connect(service, client_cert, "operator") as c:
        throughput = await node(c, *PRIORITY)
        shown = await throughput.read_value()
        with pytest.raises(ua.uaerrors.BadOutOfRange):
            await throughput.write_value(ua.DataValue(ua.Variant(value, ua.VariantType.Double)))
        assert await throughput.read_value() == shown
    assert rest_status(service)["requested_weights"] == before


async def test_set_priorities_method_refuses_shares_above_1(service: Service, client_cert: tuple[Path, Path]) -> None:  # noqa: F811
    before = rest_status(service)["requested_weights"]
    async with connect(service, client_cert, "operator") as c:
        pri = await node(c, "Optimiser", "Priorities")
        ns = await c.get_namespace_index(NS_URI)
        with pytest.raises(ua.uaerrors.BadOutOfRange):
            await pri.call_method(f"{ns}:SetPriorities", [1e308] * 6)
        with pytest.raises(ua.uaerrors.BadOutOfRange):
            await pri.call_method(f"{ns}:SetPriorities", [2e6, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert rest_status(service)["requested_weights"] == before


@pytest.mark.parametrize(
    ("name", "value"),
    [("DemandRatio", math.nan), ("DemandRatio", math.inf), ("DemandRatio", -1.0), ("Hour", math.nan), ("Hour", 24.0)],
)
async def test_context_writes_outside_the_rest_range_are_refused(
    service: Service,
    client_cert: tuple[Path, Path],  # noqa: F811
    name: str,
    value: float,
) -> None:
    before = rest_status(service)
    async with connect(service, client_cert, "operator") as c:
        n = await node(c, "Optimiser", "Context", name)
        with pytest.raises(ua.uaerrors.BadOutOfRange):
            await n.write_value(ua.DataValue(ua.Variant(value, ua.VariantType.Double)))
    after = rest_status(service)
    assert after["context"] == before["context"] and after["requested_weights"] == before["requested_weights"]


def test_every_kind_has_a_rest_status_and_a_bad_opcua_code() -> None:
    for kind in Kind:
        http, opcua = STATUS[kind]
        assert 400 <= http < 500
        assert ua.StatusCode(ua.UInt32(opcua)).is_bad(), kind
