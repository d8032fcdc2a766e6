"""The stop port (service/stop_port.py) against the real service over loopback.

POST /estop and /stop with an operator key latch the state the REST route would, the core
runs them (their halt sample appears), and the audit log names the actor. Everything else
is refused without a state change: no or wrong keys (throttled with REST's throttle), a
viewer key, bodies over 4 KiB, other paths and methods. Idle and slow connections do not
keep a real e-stop out. Speed is for `apo-morl bench stress`; these assert behaviour only.
"""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.service.conftest import KEYS, START_TIMEOUT, Service, free_port, make_archive, start_service
from tests.service.test_tls import secure_env, self_signed, serve_cmd


@pytest.fixture(scope="module")
def svc(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Service, int]]:
    tmp = tmp_path_factory.mktemp("stop")
    port = free_port()
    # A short lockout, so the throttle test does not lock the other tests (all from 127.0.0.1) out.
    env = {"APO_AUTH_MAX_FAILURES": "3", "APO_AUTH_LOCKOUT_S": "1"}
    service = start_service(tmp, make_archive(tmp / "archive", 6), extra_env=env, args=["--stop-port", str(port)])
    yield service, port
    service.stop()


def _stop_url(port: int, path: str = "/estop") -> str:
    return f"http://127.0.0.1:{port}{path}"


def _post(port: int, path: str, key: str | None, **kw: Any) -> httpx.Response:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    return httpx.post(_stop_url(port, path), headers=headers, timeout=10.0, **kw)


def _state(service: Service) -> str:
    with service.client("viewer") as c:
        return str(c.get("/api/v1/status").json()["state"])


def _wait_state(service: Service, want: str, timeout: float = 5.0) -> str:
    deadline = time.monotonic() + timeout
    while (state := _state(service)) != want and time.monotonic() < deadline:
        time.sleep(0.05)
    return state


def _running(service: Service) -> None:
    with service.client("operator") as c:
        c.post("/api/v1/control/reset").raise_for_status()
        c.post("/api/v1/control/start").raise_for_status()
    assert _wait_state(service, "running") == "running"


def _halt_sample(service: Service, halt: int, timeout: float = 5.0) -> dict[str, Any] | None:
    deadline = time.monotonic() + timeout
    with service.client("viewer") as c:
        while time.monotonic() < deadline:
            halts = c.get("/api/v1/loop/samples", params={"since_tick": 1 << 40}).json()["halts"]
            hit = next((h for h in halts if h["halt"] == halt and h["version"] is not None), None)
            if hit is not None:
                return dict(hit)
            time.sleep(0.05)
    return None


def _audit(service: Service, action: str) -> list[dict[str, Any]]:
    with service.client("admin") as c:
        return list(c.get("/api/v1/audit", params={"limit": 100, "action": action}).json()["records"])


def test_estop_latches_the_core_runs_it_and_the_audit_names_the_actor(svc: tuple[Service, int]) -> None:
    service, port = svc
    _running(service)
    before = service.metric("apo_halt_latency_seconds_count", 'command="estop"')
    r = _post(port, "/estop", KEYS["operator"])
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["state"] == "estop" and body["command"] == "estop" and isinstance(body["halt"], int)
    assert r.headers["connection"] == "close"
    assert _wait_state(service, "estop") == "estop"
    sample = _halt_sample(service, body["halt"])
    assert sample is not None, "the core never reported a tick that ran the e-stop"
    assert sample["interface"] == "stop" and sample["command"] == "estop"
    assert sample["applied"] >= sample["received"] and sample["latency_s"] >= 0
    assert service.metric("apo_halt_latency_seconds_count", 'command="estop"') == before + 1
    with service.client("viewer") as c:
        assert c.get("/api/v1/status").json()["state_version"] == sample["version"]
    rows = [r for r in _audit(service, "estop") if r["detail"] == f"stop port, halt {body['halt']}"]
    assert len(rows) == 1
    assert (rows[0]["actor"], rows[0]["role"], rows[0]["interface"]) == ("operator-key", "operator", "stop")
    assert (rows[0]["old"], rows[0]["new"]) == ("running", "estop")
    # Latched: a start without a reset is refused, as after a REST e-stop.
    with service.client("operator") as c:
        assert c.post("/api/v1/control/start").status_code == 409
    # A second e-stop (admin key) while latched keeps it latched.
    r = _post(port, "/estop", KEYS["admin"])
    assert r.status_code == 200 and r.json()["state"] == "estop"


def test_stop_stops_and_leaves_no_latch(svc: tuple[Service, int]) -> None:
    service, port = svc
    _running(service)
    r = _post(port, "/stop", KEYS["operator"])
    assert r.status_code == 200 and r.json()["state"] == "stopped"
    assert _wait_state(service, "stopped") == "stopped"
    assert _halt_sample(service, r.json()["halt"]) is not None
    with service.client("operator") as c:
        assert c.post("/api/v1/control/start").json()["state"] == "running"


def test_missing_wrong_and_viewer_keys_change_nothing(svc: tuple[Service, int]) -> None:
    service, port = svc
    _running(service)
    failed_before = len(_audit(service, "login_failed"))
    r = _post(port, "/estop", None)
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    r = httpx.post(_stop_url(port), headers={"Authorization": f"Basic {KEYS['operator']}"}, timeout=10.0)
    assert r.status_code == 401
    r = _post(port, "/estop", "not-a-key-of-this-service")
    assert r.status_code == 401
    r = _post(port, "/stop", KEYS["viewer"])
    assert r.status_code == 403
    time.sleep(0.3)  # anything that slipped through would have reached the core by now
    assert _state(service) == "running"
    failed = _audit(service, "login_failed")
    assert len(failed) == failed_before + 1 and failed[0]["interface"] == "stop"
    assert service.metric("apo_rejected_inputs_total", 'interface="stop"') >= 2


def test_wrong_keys_are_throttled_like_rest(svc: tuple[Service, int]) -> None:
    service, port = svc
    _running(service)
    codes: list[int] = []
    for _ in range(5):
        codes.append(_post(port, "/estop", "guess-" + str(len(codes))).status_code)
        if codes[-1] == 429:
            break
    assert codes[-1] == 429, codes
    # Locked out: even the right key gets 429 without being looked at, here and on REST (one throttle).
    r = _post(port, "/estop", KEYS["operator"])
    assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
    with service.client("viewer") as c:
        assert c.get("/api/v1/status").status_code == 429
    time.sleep(1.2)  # APO_AUTH_LOCKOUT_S=1
    assert _audit(service, "login_throttled")[0]["interface"] == "stop"
    assert _state(service) == "running"
    r = _post(port, "/stop", KEYS["operator"])
    assert r.status_code == 200
    assert _wait_state(service, "stopped") == "stopped"


def test_bodies_paths_and_methods_refused(svc: tuple[Service, int]) -> None:
    service, port = svc
    _running(service)
    key = KEYS["operator"]
    auth = {"Authorization": f"Bearer {key}"}
    assert _post(port, "/estop", key, content=b"x" * 5000).status_code == 413
    # A body far larger than the limit is refused from its Content-Length, never read.
    r = _raw(port, b"POST /estop HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer " + key.encode() + b"\r\n"
             b"Content-Length: 52428800\r\n\r\n" + b"{" * 65536)  # fmt: skip
    assert r.startswith(b"HTTP/1.0 413"), r[:100]
    r = _raw(port, b"POST /estop HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n")
    assert r.startswith(b"HTTP/1.0 411"), r[:100]
    r = _raw(port, b"POST /estop HTTP/1.1\r\nHost: x\r\n" + b"X-Pad: " + b"a" * 20000 + b"\r\n\r\n")
    assert r.split(b" ", 2)[1] in (b"431", b"400"), r[:100]
    for method, path, status in [
        ("GET", "/estop", 405),
        ("PUT", "/stop", 405),
        ("DELETE", "/estop", 405),
        ("GET", "/", 404),
        ("POST", "/", 404),
        ("POST", "/api/v1/control/estop", 404),
        ("POST", "/reset", 404),
        ("POST", "/start", 404),
    ]:
        resp = httpx.request(method, _stop_url(port, path), headers=auth, timeout=10.0)
        assert resp.status_code == status, (method, path, resp.status_code)
    assert _raw(port, b"BREW /estop HTTP/1.0\r\n\r\n").split(b" ", 2)[1] in (b"405", b"501")
    time.sleep(0.3)
    assert _state(service) == "running"
    # A small body is allowed (and ignored).
    assert _post(port, "/stop", key, json={"why": "test"}).status_code == 200


def _raw(port: int, data: bytes) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=10.0) as s:
        with contextlib.suppress(OSError):
            s.sendall(data)
        out = b""
        with contextlib.suppress(OSError):
            while chunk := s.recv(65536):
                out += chunk
        return out


def test_idle_and_slow_connections_do_not_keep_an_estop_out(svc: tuple[Service, int]) -> None:
    service, port = svc
    _running(service)
    socks: list[socket.socket] = []
    try:
        for i in range(150):  # more than the listener keeps open (64): the oldest are closed for newer ones
            s = socket.create_connection(("127.0.0.1", port), timeout=10.0)
            if i % 3 == 1:
                s.sendall(b"POST /estop HTTP/1.1\r\nHost: x\r\n")  # headers that never end
            elif i % 3 == 2:
                s.sendall(b"POST /estop HTTP/1.1\r\nContent-Length: 100\r\n\r\n{")  # a body that never comes
            socks.append(s)
        r = _post(port, "/estop", KEYS["operator"])
        assert r.status_code == 200, r.text
        assert _wait_state(service, "estop") == "estop"
        assert _halt_sample(service, r.json()["halt"]) is not None
        # Every one of them is closed by the listener within its request deadline (5 s).
        deadline = time.monotonic() + 20.0
        open_ = list(socks)
        while open_ and time.monotonic() < deadline:
            still = []
            for s in open_:
                s.settimeout(0.01)
                try:
                    if s.recv(65536) == b"":
                        continue
                except TimeoutError:
                    pass
                except OSError:
                    continue
                still.append(s)
            open_ = still
            time.sleep(0.2)
        assert not open_, f"{len(open_)} idle connections still open"
    finally:
        for s in socks:
            s.close()
    # The REST route still works alongside.
    with service.client("operator") as c:
        assert c.post("/api/v1/control/reset").json()["state"] == "stopped"


def test_stop_port_speaks_tls_when_rest_does(tmp_path: Path, archives: dict[str, Path]) -> None:
    pki = self_signed(tmp_path / "pki")
    http_port, stop_port = free_port(), free_port()
    cmd = serve_cmd(tmp_path, http_port, "--archive", str(archives["a"]), "--stop-port", str(stop_port))
    cmd += ["--tls-certfile", str(pki.cert), "--tls-keyfile", str(pki.key)]
    log = tmp_path / "service.log"
    with log.open("wb") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=secure_env())
    try:
        deadline = time.monotonic() + START_TIMEOUT
        while True:
            assert proc.poll() is None, log.read_text()
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"https://127.0.0.1:{http_port}/readyz", verify=pki.context()).status_code == 200:
                    break
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.25)
        auth = {"Authorization": f"Bearer {KEYS['operator']}"}
        with pytest.raises(httpx.HTTPError):  # no plain HTTP on it
            httpx.post(f"http://127.0.0.1:{stop_port}/estop", headers=auth, timeout=5.0)
        # A client that never starts its handshake does not hold the listener up.
        with socket.create_connection(("127.0.0.1", stop_port)):
            r = httpx.post(f"https://127.0.0.1:{stop_port}/estop", headers=auth, verify=pki.context(), timeout=10.0)
        assert r.status_code == 200 and r.json()["state"] == "estop"
        viewer = {"Authorization": f"Bearer {KEYS['viewer']}"}
        status_url = f"https://127.0.0.1:{http_port}/api/v1/status"
        for _ in range(50):  # the record follows on the event loop
            state = httpx.get(status_url, headers=viewer, verify=pki.context()).json()["state"]
            if state == "estop":
                break
            time.sleep(0.1)
        assert state == "estop"
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
