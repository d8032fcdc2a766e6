"""Credentials outside --dev: hashed keys, two keys per role for rotation, strength rules, and the REST throttle.

The REST tests run against the real service process; the key and throttle rules also
have unit tests with a fake clock.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from service.credentials import KeyRing, entry_problem, hashed_form, key_problem, new_key
from service.throttle import MAX_CLIENTS, FailureThrottle
from tests.service.conftest import KEYS, Service, start_service
from tests.service.test_startup import assert_refused, ports, serve

OLD_OPERATOR = KEYS["operator"]
NEW_OPERATOR = new_key()
FILE_ADMIN = new_key()
LOCKOUT_S = 8.0  # long enough that 20 requests on a busy 2-core box fit inside it
MAX_FAILURES = 8


# --- unit: keys -------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("key", "why"),
    [
        ("a", "is 1 hex digits, needs at least 32"),
        ("x", "is 1 characters, needs at least 22"),
        ("test-operator-key-2", "needs at least 22"),
        ("0123456789abcdef0123456789abcde", "needs at least 32"),  # 31 hex digits: 124 bits
        ("changeme-changeme-changeme", "distinct characters"),
        ("xyxyxyxyxyxyxyxyxyxyxyxyxyxyxyxyxy", "distinct characters"),
    ],
)
def test_weak_keys_are_named(key: str, why: str) -> None:
    assert why in (key_problem(key) or "")


def test_strong_keys_and_digests_pass() -> None:
    assert key_problem(new_key()) is None
    assert key_problem("0123456789abcdef0123456789abcdef") is None  # 32 hex digits, 128 bits
    assert entry_problem(hashed_form("anything")) is None
    assert "64 lower-case hex" in (entry_problem("sha256:abc") or "")


def test_keyring_matches_plain_and_hashed_entries_only() -> None:
    ring = KeyRing.from_entries([(hashed_form("k-one"), "viewer"), ("k-two", "operator")])
    assert ring.get("k-one") == "viewer" and ring.get("k-two") == "operator"
    assert ring.get(hashed_form("k-one")) is None  # the stored digest is not itself a key
    assert ring.get("k-three") is None and ring.get("") is None


# --- unit: the throttle -------------------------------------------------------------------
class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_throttle_locks_out_doubles_and_ages() -> None:
    clock = Clock()
    th = FailureThrottle(max_failures=3, window_s=60, lockout_s=10, max_lockout_s=25, clock=clock)
    assert [th.failure("a") for _ in range(3)] == [0, 0, 10]
    assert th.retry_after("a") == 10 and th.retry_after("b") == 0
    assert th.first_refusal("a") and not th.first_refusal("a")
    clock.t += 10
    assert th.retry_after("a") == 0
    assert [th.failure("a") for _ in range(3)] == [0, 0, 20]  # the second lockout doubles
    clock.t += 20
    assert [th.failure("a") for _ in range(3)] == [0, 0, 25]  # capped
    clock.t += 25 + 61
    assert [th.failure("a") for _ in range(3)] == [0, 0, 10]  # forgiven after a quiet spell
    clock.t += 10
    th.failure("a")
    clock.t += 61  # the failure left the window
    assert [th.failure("a") for _ in range(2)] == [0, 0]


def test_throttle_memory_is_bounded() -> None:
    clock = Clock()
    th = FailureThrottle(max_failures=3, window_s=1, lockout_s=10, max_lockout_s=10, clock=clock)
    for i in range(MAX_CLIENTS + 50):
        th.failure(f"10.0.{i // 256}.{i % 256}")
        clock.t += 0.01
    assert len(th._clients) <= MAX_CLIENTS


# --- start-up: weak secrets refused ----------------------------------------------------------
@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"APO_API_KEY_OPERATOR": "a"}, ["APO_API_KEY_OPERATOR is 1 hex digits, needs at least 32"]),
        ({"APO_API_KEY_VIEWER": "sha256:1234"}, ["APO_API_KEY_VIEWER", "64 lower-case hex"]),
        ({"APO_API_KEY_ADMIN": f"{KEYS['admin']},{KEYS['viewer']}"}, ["also a key of viewer"]),
        (
            {"APO_OPCUA_USERS": '[{"username": "scada", "password": "1", "role": "operator"}]'},
            ["'scada' has a password of 1 characters, needs at least 12"],
        ),
    ],
)
def test_weak_secrets_refused_at_startup(tmp_path: Path, env: dict[str, str], expected: list[str]) -> None:
    r = serve(["--data-dir", str(tmp_path / "d"), *ports()], env=env)
    assert_refused(r, 2, *expected)


def test_bad_keys_file_refused_at_startup(tmp_path: Path) -> None:
    keys = tmp_path / "api-keys"
    keys.write_text(f"operator {hashed_form(new_key())}\nroot {new_key()}\nviewer short\n")
    r = serve(["--data-dir", str(tmp_path / "d"), *ports()], env={"APO_API_KEYS_FILE": str(keys)})
    assert_refused(r, 2, f"{keys} line 2 is not `ROLE KEY`", f"{keys} line 3 is 5 characters, needs at least 22")


# --- REST against the real process -----------------------------------------------------------
@pytest.fixture(scope="module")
def keys_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("keys") / "api-keys"
    path.write_text(f"# role key\nadmin {hashed_form(FILE_ADMIN)}\n")
    return path


@pytest.fixture(scope="module")
def svc(tmp_path_factory: pytest.TempPathFactory, keys_file: Path) -> Iterator[Service]:
    """Operator keys in rotation (the old one as its sha256 form, the new one plain), a keys file, a short lockout."""
    tmp = tmp_path_factory.mktemp("creds")
    env = {
        "APO_API_KEY_OPERATOR": f"{hashed_form(OLD_OPERATOR)}, {NEW_OPERATOR}",
        "APO_API_KEY_VIEWER": hashed_form(KEYS["viewer"]),
        "APO_API_KEYS_FILE": str(keys_file),
        "APO_AUTH_MAX_FAILURES": str(MAX_FAILURES),
        "APO_AUTH_LOCKOUT_S": str(LOCKOUT_S),
    }
    service = start_service(tmp, None, extra_env=env)
    yield service
    service.stop()


def get(svc: Service, key: str, path: str = "/api/v1/status") -> httpx.Response:
    return httpx.get(svc.url + path, headers={"Authorization": f"Bearer {key}"}, timeout=10)


def test_hashed_keys_and_both_rotation_keys_accepted(svc: Service) -> None:
    assert get(svc, KEYS["viewer"]).status_code == 200  # configured only as its sha256 form
    for key in (OLD_OPERATOR, NEW_OPERATOR):
        r = httpx.put(
            svc.url + "/api/v1/priorities",
            headers={"Authorization": f"Bearer {key}"},
            json={"weights": [0.3, 0.2, 0.2, 0.1, 0.1, 0.1]},
            timeout=10,
        )
        assert r.status_code == 200, r.text
    assert get(svc, hashed_form(KEYS["viewer"])).status_code == 401  # the digest is no key


async def test_stream_socket_keys_are_counted_like_rest(svc: Service) -> None:
    """The operator page's socket takes the same keys and counts a wrong one as a failed login."""
    from websockets.asyncio.client import connect

    url = svc.url.replace("http", "ws", 1) + "/api/v1/stream"
    async with connect(url) as ws:
        await ws.send(json.dumps({"key": f"wrong-{new_key()}"}))
        msg = json.loads(await ws.recv())
    assert msg["type"] == "error" and msg["status"] == 401
    async with connect(url) as ws:
        await ws.send(json.dumps({"key": KEYS["viewer"]}))  # configured as its sha256 form
        msg = json.loads(await ws.recv())
    assert msg["type"] == "hello" and msg["role"] == "viewer"
    with svc.client("admin") as c:
        rows = c.get("/api/v1/audit", params={"action": "login_failed"}).json()["records"]
    assert any(r["interface"] == "ui" for r in rows), rows


def key_notes(svc: Service) -> list[str]:
    with svc.client("admin") as c:
        return [r["detail"] for r in c.get("/api/v1/audit", params={"action": "api_keys"}).json()["records"]]


def wait_note(svc: Service, text: str, count: int, timeout: float = 15.0) -> None:
    """Until `count` audit notes contain `text` (each request makes the service look at the file, once a second)."""
    deadline = time.monotonic() + timeout
    while sum(text in n for n in key_notes(svc)) < count:
        assert time.monotonic() < deadline, key_notes(svc)
        time.sleep(0.3)


def test_keys_file_rotates_without_a_restart(svc: Service, keys_file: Path) -> None:
    newer = new_key()
    assert get(svc, FILE_ADMIN).status_code == 200
    pid = svc.proc.pid
    keys_file.write_text(f"admin {hashed_form(FILE_ADMIN)}\nadmin {hashed_form(newer)}\n")
    wait_note(svc, "keys reloaded", 1)
    assert get(svc, newer).status_code == 200  # the new key works, the old still does
    assert get(svc, FILE_ADMIN).status_code == 200
    keys_file.write_text("admin not-a-strong-key\n")  # a broken edit: refused, the old keys stay
    wait_note(svc, "not applied", 1)
    assert any("line 1" in n and "needs at least" in n for n in key_notes(svc))
    assert get(svc, newer).status_code == 200 and get(svc, FILE_ADMIN).status_code == 200
    keys_file.write_text(f"admin {hashed_form(newer)}\n")  # the old key retired
    wait_note(svc, "keys reloaded", 2)
    assert get(svc, newer).status_code == 200
    assert get(svc, FILE_ADMIN).status_code == 401
    assert svc.proc.pid == pid and svc.proc.poll() is None  # no restart


def test_wrong_keys_are_throttled_then_audited(svc: Service) -> None:
    """Runs last in this module: it locks 127.0.0.1 out for LOCKOUT_S."""
    codes = [get(svc, f"guess-{i}-{new_key()}").status_code for i in range(20)]
    # The MAX_FAILURES-th unknown key from this address (earlier tests sent some) starts the lockout.
    k = codes.count(401)
    assert 1 <= k <= MAX_FAILURES and codes == [401] * k + [429] * (20 - k), codes
    r = get(svc, KEYS["viewer"])  # the right key, from the locked-out address
    assert r.status_code == 429
    retry = int(r.headers["Retry-After"])
    assert 0 < retry <= LOCKOUT_S
    time.sleep(retry + 0.2)
    assert get(svc, KEYS["viewer"]).status_code == 200  # the lockout ends
    with svc.client("admin") as c:
        failed = c.get("/api/v1/audit", params={"action": "login_failed"}).json()["records"]
        throttled = c.get("/api/v1/audit", params={"action": "login_throttled"}).json()["records"]
    assert len(failed) == MAX_FAILURES and {r["interface"] for r in failed} <= {"rest", "ui"}
    assert all("unknown API key from 127.0.0.1" in r["detail"] for r in failed)
    assert f"locked out for {LOCKOUT_S:g} s" in failed[0]["detail"]
    assert len(throttled) == 1 and "127.0.0.1" in throttled[0]["detail"]
    assert svc.metric("apo_rejected_inputs_total", 'interface="rest"') >= 21
