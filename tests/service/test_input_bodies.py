"""Bounded bodies and strict input against the real service over loopback.

Authentication, content type and size are checked before a body is read; every refusal is a
4xx naming the field, in valid JSON, and changes nothing (state and audit log as before).
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Iterator

import pytest

from tests.service.conftest import Service

OBJ = ("throughput", "cycle_time", "energy", "precision", "wear", "safety")
FIFTY_MB = 50 * 1000 * 1000
CHANGES = ("priorities", "context", "pin", "unpin", "archive", "start", "stop", "estop", "reset")


def raw_request(svc: Service, head: str, first_bytes: bytes, timeout: float = 5.0) -> tuple[int, dict, float]:
    """Send the request line and headers and a few body bytes, then wait for the answer.

    Returns (status, JSON body, seconds until the answer). The rest of the declared body is
    never sent: an answer at all shows the server did not wait to read it.
    """
    with socket.create_connection(("127.0.0.1", svc.http_port), timeout=timeout) as s:
        t0 = time.monotonic()
        s.sendall(head.encode() + b"\r\n" + first_bytes)
        data = b""
        while b"\r\n\r\n" not in data or len(data) < data.find(b"\r\n\r\n") + 4 + _length(data):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        elapsed = time.monotonic() - t0
    status = int(data.split(b" ", 2)[1])
    body = data.split(b"\r\n\r\n", 1)[1]
    return status, json.loads(body), elapsed


def _length(data: bytes) -> int:
    for line in data.split(b"\r\n\r\n", 1)[0].split(b"\r\n")[1:]:
        k, _, v = line.partition(b":")
        if k.strip().lower() == b"content-length":
            return int(v)
    return 0


def head(method: str, path: str, svc: Service, length: int, ctype: str, key: str | None) -> str:
    lines = [f"{method} {path} HTTP/1.1", f"Host: 127.0.0.1:{svc.http_port}", f"Content-Type: {ctype}"]
    lines.append(f"Content-Length: {length}")
    if key is not None:
        lines.append(f"Authorization: Bearer {key}")
    return "\r\n".join(lines) + "\r\n"


def state(svc: Service) -> dict:
    """Everything a refused request must leave as it was."""
    with svc.client("viewer") as c:
        st = c.get("/api/v1/status").json()
        pri = c.get("/api/v1/priorities").json()
        # The newest row of each change (rows recording a refusal may come and go).
        last = {a: c.get("/api/v1/audit", params={"action": a, "limit": 1}).json()["records"] for a in CHANGES}
    return {
        "requested": st["requested_weights"],
        "context": st["context"],
        "pinned": st["pinned"],
        "state": st["state"],
        "archive": st["archive"]["id"],
        "priorities": pri,
        "last_change": {a: rows[0]["id"] if rows else 0 for a, rows in last.items()},
    }


@pytest.fixture
def unchanged(service: Service) -> Iterator[None]:
    """The test's requests are all refused: nothing they touch may change, no tick is held up."""
    before, stalls = state(service), service.stalled_ticks()
    yield
    service.wait_ticks(5)
    # Read the counter first: the burst of reads that state() makes is not the test's input.
    assert service.stalled_ticks() == stalls
    assert state(service) == before


@pytest.mark.parametrize(
    ("path", "ctype", "role", "expected"),
    [
        ("/api/v1/priorities", "application/json", None, 401),
        ("/api/v1/priorities", "application/json", "not-a-key", 401),
        ("/api/v1/priorities", "application/json", "viewer", 403),
        ("/api/v1/priorities", "application/json", "operator", 413),
        ("/api/v1/archive", "multipart/form-data; boundary=x", None, 401),
        ("/api/v1/archive", "multipart/form-data; boundary=x", "not-a-key", 401),
        ("/api/v1/archive", "multipart/form-data; boundary=x", "operator", 403),
        # An admin may upload 50 MB (the default limit is 64 MiB), not 100.
        ("/api/v1/archive", "multipart/form-data; boundary=x", "admin", 413),
    ],
)
def test_a_50_mb_body_is_refused_before_it_is_read(
    service: Service, unchanged: None, path: str, ctype: str, role: str | None, expected: int
) -> None:
    key = role if role in (None, "not-a-key") else service.key(role)
    method = "PUT" if path.endswith("priorities") else "POST"
    length = 2 * FIFTY_MB if role == "admin" else FIFTY_MB
    status, body, elapsed = raw_request(service, head(method, path, service, length, ctype, key), b'{"wei')
    assert status == expected, body
    assert elapsed < 5.0
    if expected == 401:
        assert "key" in body["detail"]
    if expected == 413:
        assert "larger than APO_MAX_" in body["detail"]


def test_a_body_streamed_past_the_limit_without_length_is_refused(service: Service, unchanged: None) -> None:
    sent = 0

    def chunks() -> Iterator[bytes]:
        nonlocal sent
        yield b'{"weights": [' + b"0.1, " * 5
        for _ in range(2000):  # 2000 x 1 KiB > the 64 KiB limit, in chunked encoding
            sent += 1024
            yield b" " * 1024
        yield b"0.1]}"

    with service.client("operator") as c:
        r = c.put("/api/v1/priorities", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413, r.text
    assert "APO_MAX_BODY_KB = 64 KiB" in r.json()["detail"]


@pytest.mark.parametrize(
    ("path", "ctype"),
    [
        ("/api/v1/priorities", "text/plain"),
        ("/api/v1/priorities", None),
        ("/api/v1/context", "application/x-www-form-urlencoded"),
        ("/api/v1/archive", "application/json"),
    ],
)
def test_a_wrong_content_type_is_415(service: Service, unchanged: None, path: str, ctype: str | None) -> None:
    role = "admin" if path.endswith("archive") else "operator"
    headers = {"content-type": ctype} if ctype else {}
    with service.client(role) as c:
        r = c.request(
            "POST" if not path.endswith("priorities") else "PUT",
            path,
            content=b'{"weights": [1,1,1,1,1,1]}',
            headers=headers,
        )
    assert r.status_code == 415, r.text
    assert "Content-Type must be" in r.json()["detail"]


def no_nan(text: str) -> dict:
    """Parse strictly: JSON has no NaN or Infinity, so a body holding them is not JSON."""

    def refuse(c: str) -> None:
        raise ValueError(f"{c} in a JSON response")

    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize(
    ("path", "body", "field", "kind"),
    [
        ("/api/v1/priorities", '{"weights": [1e308, 1e308, 1e308, 1e308, 1e308, 1e308]}', "weights", "out_of_range"),
        ("/api/v1/priorities", '{"weights": [2e6, 0, 0, 0, 0, 0]}', "weights", "out_of_range"),
        ("/api/v1/priorities", '{"weights": [NaN, 0, 0, 0, 0, 1]}', "weights", "not_finite"),
        ("/api/v1/priorities", '{"weights": [1, 1, 1, 1, 1, 1], "wieghts": [1]}', "wieghts", "unknown_field"),
        ("/api/v1/priorities", '{"wieghts": [1, 1, 1, 1, 1, 1]}', "wieghts", "unknown_field"),
        ("/api/v1/context", '{"demand_ratio": NaN}', "demand_ratio", "not_finite"),
        ("/api/v1/context", '{"demand_ratio": Infinity}', "demand_ratio", "not_finite"),
        ("/api/v1/context", '{"demand_ratio": -Infinity}', "demand_ratio", "not_finite"),
        ("/api/v1/context", '{"hour": NaN}', "hour", "out_of_range"),
        ("/api/v1/context", '{"hour": 24}', "hour", "out_of_range"),
        ("/api/v1/context", '{"energy_price": "free"}', "energy_price", "unknown_value"),
        ("/api/v1/context", '{"people_present": true, "peeple": true}', "peeple", "unknown_field"),
        ("/api/v1/context", "[1, 2]", "body", "type"),
        ("/api/v1/priorities", '{"weights": [1, 1', "body", "json_invalid"),
    ],
)
def test_refused_bodies_name_the_field_in_valid_json_and_change_nothing(
    service: Service, unchanged: None, path: str, body: str, field: str, kind: str
) -> None:
    with service.client("operator") as c:
        method = "PUT" if path.endswith("priorities") else "POST"
        r = c.request(method, path, content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    detail = no_nan(r.text)["detail"]
    assert any(field in d["loc"] for d in detail), detail
    if kind != "json_invalid":
        assert any(d["type"] == kind for d in detail), detail


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"since_id": 2**70}, "since_id"),
        ({"since_id": -1}, "since_id"),
        ({"limit": 0}, "limit"),
        ({"action": "x" * 65}, "action"),
    ],
)
def test_refused_queries_are_422_naming_the_parameter(service: Service, params: dict, field: str) -> None:
    with service.client("viewer") as c:
        r = c.get("/api/v1/audit", params=params)
        assert r.status_code == 422, r.text
        assert any(field in d["loc"] for d in r.json()["detail"])
        assert c.get("/api/v1/loop/samples", params={"since_tick": 2**70}).status_code == 422


def test_a_refused_pin_is_neither_applied_nor_audited(service: Service, unchanged: None) -> None:
    with service.client("operator") as c:
        r = c.post("/api/v1/policies/no-such-entry/pin")
        assert r.status_code == 404, r.text
        assert c.post(f"/api/v1/policies/{'x' * 200}/pin").status_code == 422


def test_pin_and_unpin_work_after_refused_weights(service: Service) -> None:
    """The old overflow stored all-zero weights, after which pin and unpin answered 500."""
    with service.client("operator") as c:
        bad = c.put("/api/v1/priorities", json={"weights": [1e308] * 6})
        assert bad.status_code == 422
        entry = c.get("/api/v1/policies").json()["entries"][0]["id"]
        pin = c.post(f"/api/v1/policies/{entry}/pin")
        assert pin.status_code == 200 and pin.json()["entry"] == entry, pin.text
        unpin = c.delete("/api/v1/policies/pin")
        assert unpin.status_code == 200, unpin.text
        assert c.get("/api/v1/status").json()["pinned"] is None
        audit = c.get("/api/v1/audit", params={"limit": 10}).json()["records"]
    assert [a["action"] for a in audit if a["action"] in ("pin", "unpin", "priorities")][:2] == ["unpin", "pin"]
