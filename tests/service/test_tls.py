"""HTTPS on the REST port, its start-up checks, and the viewer key on /metrics, against the real process."""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import signal
import ssl
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from service.settings import Settings
from tests.service.conftest import KEYS, PASSWORDS, START_TIMEOUT, free_port


@dataclass
class Pki:
    cert: Path
    key: Path

    def context(self) -> ssl.SSLContext:
        """A client context that trusts exactly this self-signed certificate."""
        return ssl.create_default_context(cafile=str(self.cert))


def self_signed(directory: Path, name: str = "apo-morl test") -> Pki:
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    directory.mkdir(parents=True, exist_ok=True)
    pki = Pki(directory / "cert.pem", directory / "key.pem")
    pki.cert.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    pki.key.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    pki.key.chmod(0o600)
    return pki


def serve_cmd(tmp: Path, http_port: int, *args: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "apo_morl",
        "serve",
        "--http-port",
        str(http_port),
        "--opcua-port",
        str(free_port()),
        "--data-dir",
        str(tmp / "data"),
        *args,
    ]


def secure_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("APO_")}
    env |= {f"APO_API_KEY_{role.upper()}": key for role, key in KEYS.items()}
    env["APO_OPCUA_USERS"] = json.dumps([{"username": r, "password": p, "role": r} for r, p in PASSWORDS.items()])
    return env | {"APO_HTTP_HOST": "127.0.0.1", "APO_OPCUA_HOST": "127.0.0.1", **extra}


@dataclass
class TlsService:
    proc: subprocess.Popen[bytes]
    port: int
    pki: Pki
    log: Path

    @property
    def url(self) -> str:
        return f"https://127.0.0.1:{self.port}"

    def client(self, key: str | None = None) -> httpx.Client:
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        return httpx.Client(base_url=self.url, verify=self.pki.context(), headers=headers, timeout=10.0)


@pytest.fixture(scope="module")
def tls_service(tmp_path_factory: pytest.TempPathFactory, archives: dict[str, Path]) -> Iterator[TlsService]:
    """The secured (non-dev) service serving REST over HTTPS with a certificate made here."""
    tmp = tmp_path_factory.mktemp("tls")
    pki = self_signed(tmp / "pki")
    port = free_port()
    log = tmp / "service.log"
    cmd = serve_cmd(tmp, port, "--archive", str(archives["a"]), "--tls-certfile", str(pki.cert))
    with log.open("wb") as out:  # the key from the environment: flags and APO_* variables both work
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=secure_env(APO_TLS_KEYFILE=str(pki.key)))
    svc = TlsService(proc, port, pki, log)
    deadline = time.monotonic() + START_TIMEOUT
    try:
        while True:
            assert proc.poll() is None, f"service exited with {proc.returncode}:\n{log.read_text()}"
            assert time.monotonic() < deadline, f"not ready in {START_TIMEOUT} s:\n{log.read_text()}"
            try:
                with svc.client() as c:
                    if c.get("/readyz").status_code == 200:
                        break
            except httpx.HTTPError:
                time.sleep(0.25)
        yield svc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def test_https_with_the_certificate_as_ca(tls_service: TlsService) -> None:
    with tls_service.client(KEYS["viewer"]) as c:
        r = c.get("/api/v1/status")
        assert r.status_code == 200, r.text
        assert r.json()["state"] in ("running", "stopped")
        assert c.get("/healthz").json()["status"] == "ok"


def test_https_refuses_a_client_that_does_not_trust_the_certificate(tls_service: TlsService) -> None:
    with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
        httpx.get(f"{tls_service.url}/healthz", verify=ssl.create_default_context(), timeout=10.0)


def test_plain_http_to_the_tls_port_gets_no_answer(tls_service: TlsService) -> None:
    with pytest.raises(httpx.TransportError):
        httpx.get(f"http://127.0.0.1:{tls_service.port}/healthz", timeout=10.0)
    # Nor does a key sent in clear text reach the API.
    with pytest.raises(httpx.TransportError):
        httpx.get(
            f"http://127.0.0.1:{tls_service.port}/api/v1/status",
            headers={"Authorization": f"Bearer {KEYS['viewer']}"},
            timeout=10.0,
        )


def test_metrics_need_a_viewer_key_outside_dev(tls_service: TlsService) -> None:
    with tls_service.client() as c:
        r = c.get("/metrics")
        assert r.status_code == 401, r.text
        assert r.headers["www-authenticate"] == "Bearer"
        assert "apo_estop" not in r.text
    with tls_service.client("not-a-key") as c:
        assert c.get("/metrics").status_code == 401
    for role in ("viewer", "operator", "admin"):
        with tls_service.client(KEYS[role]) as c:
            r = c.get("/metrics")
            assert r.status_code == 200, (role, r.text)
            assert "apo_estop " in r.text and "apo_active_entry_info{" in r.text


def test_metrics_key_defaults() -> None:
    """Open in --dev, required outside it; APO_METRICS_REQUIRE_KEY overrides either way."""
    assert Settings(dev=True).metrics_key_required is False
    assert Settings(dev=False).metrics_key_required is True
    assert Settings(dev=False, metrics_require_key=False).metrics_key_required is False
    assert Settings(dev=True, metrics_require_key=True).metrics_key_required is True


def start_error(tmp: Path, *args: str, **env: str) -> tuple[int, list[str]]:
    r = subprocess.run(
        serve_cmd(tmp, free_port(), "--dev", *args),
        capture_output=True,
        text=True,
        check=False,
        timeout=120,
        env=secure_env(**env),
    )
    return r.returncode, r.stderr.splitlines()


def test_start_up_names_a_missing_key_file(tmp_path: Path) -> None:
    pki = self_signed(tmp_path / "pki")
    missing = tmp_path / "nope.pem"
    code, lines = start_error(tmp_path, "--tls-certfile", str(pki.cert), "--tls-keyfile", str(missing))
    assert code == 2
    assert lines == [
        f"error: TLS key {missing} is not readable: No such file or directory",
        "hint: point --tls-keyfile at a PEM file this user can read (docs/deploy.md#https)",
    ]


def test_start_up_names_a_certificate_without_a_key(tmp_path: Path) -> None:
    pki = self_signed(tmp_path / "pki")
    code, lines = start_error(tmp_path, "--tls-certfile", str(pki.cert))
    assert code == 2
    assert lines == [
        "error: HTTPS needs a certificate and its key; APO_TLS_KEYFILE is not set",
        "hint: set both --tls-certfile and APO_TLS_KEYFILE, or neither for plain HTTP (docs/deploy.md#https)",
    ]


def test_start_up_names_a_key_that_does_not_match(tmp_path: Path) -> None:
    one, other = self_signed(tmp_path / "one"), self_signed(tmp_path / "other")
    code, lines = start_error(tmp_path, APO_TLS_CERTFILE=str(one.cert), APO_TLS_KEYFILE=str(other.key))
    assert code == 2 and len(lines) == 2
    assert lines[0].startswith(f"error: TLS certificate {one.cert} and key {other.key} do not load: ")
    assert "KEY_VALUES_MISMATCH" in lines[0] or "key values mismatch" in lines[0]
    assert lines[1] == (
        "hint: give APO_TLS_CERTFILE and APO_TLS_KEYFILE a PEM certificate and its unencrypted private key "
        "(docs/deploy.md#https)"
    )


def test_start_up_names_a_file_that_is_not_pem(tmp_path: Path) -> None:
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    code, lines = start_error(tmp_path, "--tls-certfile", str(junk), "--tls-keyfile", str(junk))
    assert code == 2 and lines[0].startswith(f"error: TLS certificate {junk} and key {junk} do not load: "), lines
