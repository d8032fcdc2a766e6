"""The README's OPC UA section, run as written in a new shell against a real `apo-morl serve --dev`."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.service.conftest import START_TIMEOUT, Service, make_archive, start_service

REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"


def section(title: str) -> str:
    text = README.read_text()
    start = text.index(f"### {title}\n")
    end = text.find("\n### ", start + 1)
    return text[start : end if end > 0 else None]


def code_blocks(text: str, lang: str = "") -> list[str]:
    """The fenced blocks of `text` whose info string is `lang`."""
    blocks = re.findall(r"^```(\w*)\n(.*?)^```$", text, re.S | re.M)
    return [body for info, body in blocks if info == lang]


@pytest.fixture(scope="module")
def svc(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    tmp = tmp_path_factory.mktemp("readme")
    service = start_service(tmp, make_archive(tmp / "archive", 8), dev=True)
    yield service
    service.stop()


def new_shell(script: str, svc: Service) -> subprocess.CompletedProcess[str]:
    """bash with a PATH that has no venv on it; the README's `source .venv/bin/activate` must provide one."""
    script = script.replace("localhost:4840", f"127.0.0.1:{svc.opcua_port}")
    script = script.replace("source .venv/bin/activate", f"source {Path(sys.prefix)}/bin/activate")
    env = {"PATH": "/usr/bin:/bin", "HOME": os.environ.get("HOME", "/root"), "LANG": "C.UTF-8"}
    return subprocess.run(
        ["bash", "-euo", "pipefail", "-c", script],
        capture_output=True,
        text=True,
        timeout=max(120.0, START_TIMEOUT),
        env=env,
        cwd=REPO,
        check=False,
    )


def test_opcua_shell_example_runs_as_written(svc: Service) -> None:
    # The state the README's HTTP example leaves.
    with svc.client("operator") as c:
        c.put("/api/v1/priorities", json={"weights": [0.4, 0.2, 0.1, 0.1, 0.1, 0.1]}).raise_for_status()
    (block,) = [b for b in code_blocks(section("Change priorities over OPC UA")) if "uawrite" in b]
    assert block.startswith("source .venv/bin/activate\n")
    r = new_shell(block, svc)
    assert r.returncode == 0, r.stderr
    # asyncua's clients get the session timeout they ask for: no warning on each call.
    assert "session timeout" not in r.stderr.lower(), r.stderr
    energy, entry = r.stdout.split()
    assert float(energy) == pytest.approx(0.6)  # the share written; the README explains the others
    with svc.client("viewer") as c:
        status = c.get("/api/v1/status").json()
    assert entry == status["active"]["entry"]
    others = [0.4 * x / 0.9 for x in (0.4, 0.2, 0.1, 0.1, 0.1)]
    assert list(status["requested_weights"].values()) == pytest.approx([*others[:2], 0.6, *others[2:]])


def test_python_example_runs_as_written(svc: Service) -> None:
    (block,) = code_blocks(section("Change priorities over OPC UA"), "python")
    code = block.replace("localhost:4840", f"127.0.0.1:{svc.opcua_port}")
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=max(120.0, START_TIMEOUT), check=False
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("now running ")
    assert "session timeout" not in r.stderr.lower(), r.stderr
    with svc.client("viewer") as c:
        weights = c.get("/api/v1/priorities").json()["weights"]
    assert list(weights.values()) == pytest.approx([0.4, 0.2, 0.1, 0.1, 0.1, 0.1])


async def test_secure_client_with_the_readme_certificate(service: Service, tmp_path: Path) -> None:
    """The README's `apo-morl certs` recipe, run as written, gives a pair the secured (non-dev) endpoint accepts."""
    from asyncua import Client

    (recipe,) = [b for b in code_blocks(section("Change priorities over OPC UA")) if "apo-morl certs client" in b]
    script = recipe.replace("source .venv/bin/activate", f"source {Path(sys.prefix)}/bin/activate")
    script = script.replace("/var/lib/apo-morl", str(service.data_dir))
    env = {"PATH": "/usr/bin:/bin", "HOME": os.environ.get("HOME", "/root"), "LANG": "C.UTF-8"}
    if "PYTHONPATH" in os.environ:  # a checkout under test other than the venv's own
        env["PYTHONPATH"] = os.environ["PYTHONPATH"]
    r = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", script],
        check=False,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env=env,
        timeout=max(120.0, START_TIMEOUT),
    )
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "scada" / "key.pem").stat().st_mode & 0o777 == 0o600
    client = Client(service.endpoint, timeout=10)
    client.application_uri = "urn:example:scada-client"
    client.session_timeout = 60_000
    client.set_user("operator")
    client.set_password(service.password("operator"))
    scada = tmp_path / "scada"
    await client.set_security_string(f"Basic256Sha256,SignAndEncrypt,{scada / 'cert.der'},{scada / 'key.pem'}")
    async with client:
        ns = await client.get_namespace_index("urn:apo-morl:sorting-cell")
        pri = await client.nodes.objects.get_child([f"{ns}:Optimiser", f"{ns}:Priorities"])
        entry = await pri.call_method(f"{ns}:SetPriorities", [0.1, 0.1, 0.1, 0.1, 0.1, 0.5])
    assert isinstance(entry, str) and entry
