"""Property-based fuzz of every REST body model against the real service (hypothesis).

PrioritiesIn (PUT /priorities), ProductionContext (POST /context) and the archive upload
(POST /archive) get generated bodies, near-valid and arbitrary JSON (NaN, infinities, huge
integers, unknown fields, wrong types) or bytes. Properties: never a 5xx, every answer is
strict JSON, and a refused request changes nothing. APO_FUZZ_EXAMPLES bounds the examples
per model (default 60, a few seconds each model on the CI box).
"""

from __future__ import annotations

import io
import json
import math
import os
import tarfile
from typing import Literal

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.service.conftest import Service

EXAMPLES = int(os.environ.get("APO_FUZZ_EXAMPLES", "60"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,  # each example is a few HTTP round trips to a live process
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=True,  # the same examples on every CI run; a failure reproduces
    database=None,  # nothing written to .hypothesis in the checkout
)
CHANGES = {"priorities", "context", "pin", "unpin", "archive", "rollback", "start", "stop", "estop", "reset"}

# The values that broke the service before (sum overflow, NaN in a 422, 64-bit overflow) come often.
edges = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0, 2.0, 1e9, 2**63, 10**400])
numbers = edges | st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(10**400), 10**400)
scalars = st.none() | st.booleans() | numbers | st.text(max_size=12)
json_values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=7) | st.dictionaries(st.text(max_size=10), inner, max_size=5),
    max_leaves=15,
)
shares = st.floats(min_value=0.0, max_value=1.0) | st.integers(0, 1)
priorities = (
    st.fixed_dictionaries(
        {
            "weights": st.lists(shares | numbers | json_values, max_size=8)
            | st.lists(shares | edges, min_size=6, max_size=6)
            | edges.map(lambda x: [x] * 6)
        },
        optional={"wieghts": json_values, "source": json_values},
    )
    | json_values
)
context = (
    st.fixed_dictionaries(
        {},
        optional={
            "demand_ratio": st.floats(min_value=0, max_value=3) | numbers | json_values,
            "energy_price": st.sampled_from(["peak", "normal", "off_peak", "free", ""]) | json_values,
            "quality_audit": st.booleans() | json_values,
            "maintenance_due": st.booleans() | json_values,
            "people_present": st.booleans() | json_values,
            "hour": st.none() | st.floats(min_value=0, max_value=24) | numbers | json_values,
            "shift": json_values,
        },
    )
    | json_values
)


def strict_json(text: str) -> object:
    def refuse(c: str) -> None:
        raise AssertionError(f"{c} in a JSON response: {text[:200]}")

    return json.loads(text, parse_constant=refuse)


def state(svc: Service) -> dict:
    with svc.client("viewer") as c:
        st_ = c.get("/api/v1/status").json()
        rows = c.get("/api/v1/audit", params={"limit": 50}).json()["records"]
    return {
        "requested": st_["requested_weights"],
        "context": st_["context"],
        "pinned": st_["pinned"],
        "state": st_["state"],
        "archive": st_["archive"]["id"],
        "last_change": max((r["id"] for r in rows if r["action"] in CHANGES), default=0),
    }


def send(svc: Service, role: str, method: str, path: str, **kwargs: object) -> None:
    before = state(svc)
    with svc.client(role) as c:
        r = c.request(method, path, **kwargs)  # type: ignore[arg-type]
    assert r.status_code < 500, (kwargs, r.status_code, r.text)
    body = strict_json(r.text)
    if r.status_code >= 400:
        assert isinstance(body, dict) and "detail" in body, body
        assert state(svc) == before, (kwargs, r.text)


def dumps(value: object) -> bytes:
    return json.dumps(value, allow_nan=True).encode()  # NaN and Infinity tokens on purpose


@FUZZ
@given(body=priorities)
def test_fuzz_put_priorities(service: Service, body: object) -> None:
    send(
        service,
        "operator",
        "PUT",
        "/api/v1/priorities",
        content=dumps(body),
        headers={"content-type": "application/json"},
    )


@FUZZ
@given(body=context)
def test_fuzz_post_context(service: Service, body: object) -> None:
    send(
        service,
        "operator",
        "POST",
        "/api/v1/context",
        content=dumps(body),
        headers={"content-type": "application/json"},
    )


member_names = st.sampled_from(
    ["manifest.json", "a/manifest.json", "../x", "/abs", "a/../../b", "ok.onnx", ""]
) | st.text(max_size=20)
TAR_MODES: tuple[Literal["w", "w:gz"], ...] = ("w", "w:gz")
member_types = st.sampled_from(
    [tarfile.REGTYPE, tarfile.DIRTYPE, tarfile.SYMTYPE, tarfile.LNKTYPE, tarfile.FIFOTYPE, tarfile.CHRTYPE]
)


@st.composite
def small_tars(draw: st.DrawFn) -> bytes:
    buf = io.BytesIO()
    mode: Literal["w", "w:gz"] = draw(st.sampled_from(TAR_MODES))
    with tarfile.open(fileobj=buf, mode=mode) as tf:
        for _ in range(draw(st.integers(0, 5))):
            ti = tarfile.TarInfo(draw(member_names).replace("\x00", "") or "x")
            ti.type = draw(member_types)
            data = draw(st.binary(max_size=64)) if ti.type == tarfile.REGTYPE else b""
            ti.size, ti.linkname = len(data), draw(member_names).replace("\x00", "")
            tf.addfile(ti, io.BytesIO(data))
    raw = buf.getvalue()
    cut = draw(st.integers(0, len(raw)))
    return raw if draw(st.booleans()) else raw[:cut]


@settings(FUZZ, max_examples=max(10, EXAMPLES // 3))
@given(data=small_tars() | st.binary(max_size=512), name=st.text(max_size=30))
def test_fuzz_upload_archive(service: Service, data: bytes, name: str) -> None:
    send(
        service, "admin", "POST", "/api/v1/archive", files={"archive": (name or "a", data, "application/octet-stream")}
    )
