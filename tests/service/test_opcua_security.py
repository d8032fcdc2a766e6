"""OPC UA security outside --dev, attacked with a real asyncua client against the real service process.

A None channel the endpoints do not offer, a Sign-only channel that tries to write,
an unknown client certificate, a burst of wrong passwords, the key file's mode, and a
subscriber killed with SIGKILL whose session must not outlive the documented bound.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager
from pathlib import Path

import pytest
from asyncua import Client, ua

from tests.service.conftest import Service, start_service
from tests.service.test_opcua import node

NS_URI = "urn:apo-morl:sorting-cell"
CLIENT_URI = "urn:example:scada-client"
SESSION_TIMEOUT_S = 5.0
#: The test's slack on the documented bound (session timeout), for a busy machine.
SLACK_S = 5.0
LOCKOUT_S = 120.0


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "apo_morl", *args], capture_output=True, text=True, timeout=120, check=False
    )


def make_client_pair(out: Path, uri: str = CLIENT_URI) -> tuple[Path, Path]:
    """A client certificate and key from `apo-morl certs client` (the README's recipe)."""
    r = cli("certs", "client", "--uri", uri, "--out", str(out))
    assert r.returncode == 0, r.stderr
    cert, key = (Path(line) for line in r.stdout.split())
    return cert, key


@pytest.fixture(scope="module")
def svc(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """The secured service, with a short session timeout and a throttle loose enough for these tests."""
    tmp = tmp_path_factory.mktemp("opcua-sec")
    env = {"APO_OPCUA_SESSION_TIMEOUT_S": str(SESSION_TIMEOUT_S), "APO_AUTH_MAX_FAILURES": "1000"}
    service = start_service(tmp, None, extra_env=env)
    yield service
    service.stop()


@pytest.fixture(scope="module")
def pair(svc: Service, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A client pair the service trusts."""
    cert, key = make_client_pair(tmp_path_factory.mktemp("trusted-client"))
    assert cli("certs", "promote", str(cert), "--data-dir", str(svc.data_dir)).returncode == 0
    return cert, key


@asynccontextmanager
async def connect(
    svc: Service, pair: tuple[Path, Path], role: str, mode: str = "SignAndEncrypt", password: str | None = None
) -> AsyncIterator[Client]:
    client = Client(svc.endpoint, timeout=10)
    client.session_timeout = round(SESSION_TIMEOUT_S * 1000)  # ms
    client.application_uri = CLIENT_URI
    await client.set_security_string(f"Basic256Sha256,{mode},{pair[0]},{pair[1]}")
    client.set_user(role)
    client.set_password(password if password is not None else svc.password(role))
    async with client:
        yield client


def audit(svc: Service, action: str, limit: int = 100) -> list[dict]:
    with svc.client("admin") as c:
        r = c.get("/api/v1/audit", params={"action": action, "limit": limit})
        r.raise_for_status()
        return r.json()["records"]


def weights(svc: Service) -> dict:
    with svc.client("viewer") as c:
        return c.get("/api/v1/status").json()["requested_weights"]


async def test_none_channel_with_valid_credentials_is_refused(svc: Service, monkeypatch: pytest.MonkeyPatch) -> None:
    """The attack of issue 13: a None channel, which no endpoint offers, and an operator's real password."""
    secure = await Client(svc.endpoint).connect_and_get_server_endpoints()
    assert {e.SecurityMode for e in secure} == {ua.MessageSecurityMode.Sign, ua.MessageSecurityMode.SignAndEncrypt}
    ep = next(e for e in secure if e.SecurityMode == ua.MessageSecurityMode.SignAndEncrypt)
    # Make the client accept any endpoint list, so it sends the session requests in clear.
    monkeypatch.setattr(Client, "find_endpoint", staticmethod(lambda *_: ep))
    before = weights(svc)
    client = Client(svc.endpoint, timeout=10)
    client.set_user("operator")
    client.set_password(svc.password("operator"))
    with pytest.raises(ua.uaerrors.BadSecurityModeRejected):
        async with client:
            throughput = await node(client, "Optimiser", "Priorities", "Throughput")
            await throughput.write_value(ua.DataValue(ua.Variant(0.9, ua.VariantType.Double)))
    assert weights(svc) == before
    rows = [r for r in audit(svc, "login_failed") if "below Sign" in (r["detail"] or "")]
    assert rows and "channel None" in rows[0]["detail"], rows


async def test_sign_only_channel_reads_but_cannot_write_or_call(svc: Service, pair: tuple[Path, Path]) -> None:
    before = weights(svc)
    async with connect(svc, pair, "operator", mode="Sign") as c:
        ticks = await node(c, "Optimiser", "LoopStats", "Ticks")
        assert await ticks.read_value() >= 0
        throughput = await node(c, "Optimiser", "Priorities", "Throughput")
        with pytest.raises(ua.uaerrors.BadSecurityModeInsufficient):
            await throughput.write_value(ua.DataValue(ua.Variant(0.9, ua.VariantType.Double)))
        pri = await node(c, "Optimiser", "Priorities")
        ns = await c.get_namespace_index(NS_URI)
        with pytest.raises(ua.uaerrors.BadSecurityModeInsufficient):
            await pri.call_method(f"{ns}:SetPriorities", [0.5, 0.1, 0.1, 0.1, 0.1, 0.1])
        opt = await node(c, "Optimiser")
        with pytest.raises(ua.uaerrors.BadSecurityModeInsufficient):
            await opt.call_method(f"{ns}:EmergencyStop")
    with svc.client("viewer") as h:
        assert h.get("/api/v1/status").json()["state"] == "running"
    assert weights(svc) == before
    # The same operator over SignAndEncrypt may write.
    async with connect(svc, pair, "operator") as c:
        throughput = await node(c, "Optimiser", "Priorities", "Throughput")
        await throughput.write_value(ua.DataValue(ua.Variant(0.9, ua.VariantType.Double)))
    assert weights(svc) != before


async def test_untrusted_certificate_refused_until_promoted(svc: Service, tmp_path: Path) -> None:
    cert, key = make_client_pair(tmp_path / "new-client", "urn:example:new-client")
    client = Client(svc.endpoint, timeout=10)
    client.application_uri = "urn:example:new-client"
    await client.set_security_string(f"Basic256Sha256,SignAndEncrypt,{cert},{key}")
    client.set_user("operator")
    client.set_password(svc.password("operator"))
    with pytest.raises(ua.uaerrors.BadCertificateUntrusted):
        async with client:
            pass
    rejected = list((svc.data_dir / "pki" / "rejected").glob("*.der"))
    assert len(rejected) == 1 and rejected[0].read_bytes() == cert.read_bytes()
    listing = cli("certs", "list", "--data-dir", str(svc.data_dir))
    (line,) = [ln for ln in listing.stdout.splitlines() if ln.startswith("rejected")]
    thumbprint = line.split()[1]
    assert "urn:example:new-client" in line and rejected[0].stem == thumbprint
    assert any(thumbprint in (r["detail"] or "") for r in audit(svc, "login_failed"))

    r = cli("certs", "promote", thumbprint[:12], "--data-dir", str(svc.data_dir))
    assert r.returncode == 0, r.stderr
    assert not rejected[0].exists() and (svc.data_dir / "pki" / "trusted" / f"{thumbprint}.der").exists()
    client = Client(svc.endpoint, timeout=10)
    client.application_uri = "urn:example:new-client"
    await client.set_security_string(f"Basic256Sha256,SignAndEncrypt,{cert},{key}")
    client.set_user("operator")
    client.set_password(svc.password("operator"))
    async with client:
        ns = await client.get_namespace_index(NS_URI)
        pri = await client.nodes.objects.get_child([f"{ns}:Optimiser", f"{ns}:Priorities"])
        assert await pri.call_method(f"{ns}:SetPriorities", [0.1, 0.1, 0.1, 0.1, 0.1, 0.5])
    session = audit(svc, "opcua_session", limit=1)[0]
    assert session["actor"] == "operator" and session["role"] == "operator"
    assert session["new"]["mode"] == "SignAndEncrypt" and session["new"]["policy"] == "Basic256Sha256"
    assert session["new"]["certificate"] == thumbprint


async def test_trusted_certificate_must_name_the_clients_application_uri(svc: Service, pair: tuple[Path, Path]) -> None:
    """A trusted certificate lent to another application (a different URI) is refused."""
    client = Client(svc.endpoint, timeout=10)
    client.application_uri = "urn:example:some-other-client"
    await client.set_security_string(f"Basic256Sha256,SignAndEncrypt,{pair[0]},{pair[1]}")
    client.set_user("operator")
    client.set_password(svc.password("operator"))
    with pytest.raises(ua.uaerrors.BadCertificateUriInvalid):
        async with client:
            pass
    assert any("BadCertificateUriInvalid" in (r["detail"] or "") for r in audit(svc, "login_failed"))


def test_private_keys_are_owner_only(svc: Service, pair: tuple[Path, Path]) -> None:
    pki = svc.data_dir / "pki"
    assert (pki / "server_key.pem").stat().st_mode & 0o777 == 0o600
    for d in (pki, pki / "trusted", pki / "rejected"):
        assert d.stat().st_mode & 0o777 == 0o700, d
    assert pair[1].stat().st_mode & 0o777 == 0o600  # the client key from `apo-morl certs client`


SUBSCRIBER = """
import asyncio, sys, time
from asyncua import Client

async def main():
    client = Client(sys.argv[1], timeout=10)
    client.session_timeout = float(sys.argv[5]) * 1000
    client.application_uri = "urn:example:scada-client"
    await client.set_security_string(f"Basic256Sha256,SignAndEncrypt,{sys.argv[2]},{sys.argv[3]}")
    client.set_user("viewer")
    client.set_password(sys.argv[4])
    await client.connect()
    ns = await client.get_namespace_index("urn:apo-morl:sorting-cell")
    ticks = await client.nodes.objects.get_child([f"{ns}:Optimiser", f"{ns}:LoopStats", f"{ns}:Ticks"])
    sub = await client.create_subscription(100, type("H", (), {"datachange_notification": lambda *a: None})())
    await sub.subscribe_data_change(ticks)
    print("subscribed", flush=True)
    await asyncio.sleep(3600)

asyncio.run(main())
"""


def test_killed_subscriber_session_is_gone_within_the_bound(svc: Service, pair: tuple[Path, Path]) -> None:
    base_sessions = svc.metric("apo_opcua_sessions")
    base_subs = svc.metric("apo_opcua_subscriptions")
    # It asks for an hour; the server grants SESSION_TIMEOUT_S.
    args = [svc.endpoint, str(pair[0]), str(pair[1]), svc.password("viewer"), "3600"]
    proc = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(SUBSCRIBER), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.strip() == "subscribed", proc.stderr.read() if proc.stderr else ""
        assert svc.metric("apo_opcua_sessions") == base_sessions + 1
        assert svc.metric("apo_opcua_subscriptions") == base_subs + 1
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    killed = time.monotonic()
    while svc.metric("apo_opcua_sessions") > base_sessions or svc.metric("apo_opcua_subscriptions") > base_subs:
        assert time.monotonic() - killed < SESSION_TIMEOUT_S + SLACK_S, "the dead client's session outlived the bound"
        time.sleep(0.2)
    gone = time.monotonic() - killed
    print(f"killed subscriber's session gone after {gone:.1f} s (bound {SESSION_TIMEOUT_S:g} s)")
    assert svc.metric("apo_opcua_sessions") == base_sessions


def test_latency_bench_runs_against_the_secured_service(svc: Service, pair: tuple[Path, Path], tmp_path: Path) -> None:
    """`apo-morl bench latency --opcua-cert DIR` connects with a trusted pair (its own would be refused)."""
    out = tmp_path / "lat.json"
    r = cli(
        *("bench", "latency", "--url", svc.url, "--opcua", svc.endpoint, "--api-key", svc.key("operator")),
        *(
            "--opcua-user",
            "operator",
            "--opcua-password",
            svc.password("operator"),
            "--opcua-cert",
            str(pair[0].parent),
        ),
        *("--duration", "3", "--warmup", "0.5", "--subscribers", "1", "--rate", "5", "--json", str(out)),
    )
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["switch_opcua_ms"]["n"] >= 1 and min(res["opcua_notifications_per_subscriber"]) > 10


@pytest.fixture(scope="module")
def throttled(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """A service that locks a client out after 5 failed logins, for longer than this test takes."""
    tmp = tmp_path_factory.mktemp("opcua-throttle")
    env = {"APO_AUTH_MAX_FAILURES": "5", "APO_AUTH_LOCKOUT_S": str(LOCKOUT_S)}
    service = start_service(tmp, None, extra_env=env)
    yield service
    service.stop()


async def test_wrong_passwords_are_throttled_and_audited(throttled: Service, tmp_path: Path) -> None:
    svc = throttled
    pair = make_client_pair(tmp_path / "c")
    svc.trust(pair[0])
    start = time.monotonic()
    for _ in range(20):
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            async with connect(svc, pair, "operator", password="not-the-password"):
                pass
    # Locked out: the right password is refused too, unchecked.
    with pytest.raises(ua.uaerrors.BadUserAccessDenied):
        async with connect(svc, pair, "operator"):
            pass
    assert time.monotonic() - start < LOCKOUT_S, "too slow to be sure the lockout still holds"
    failed = [r for r in audit(svc, "login_failed") if r["interface"] == "opcua"]
    assert len(failed) == 5, failed  # counted failures up to the lockout
    assert all("wrong password for 'operator'" in r["detail"] for r in failed)
    assert f"locked out for {LOCKOUT_S:g} s" in failed[0]["detail"]  # the newest row
    (throttle_row,) = audit(svc, "login_throttled")
    assert throttle_row["interface"] == "opcua" and "127.0.0.1" in throttle_row["detail"]
    assert throttled.metric("apo_rejected_inputs_total", 'interface="opcua"') >= 21
