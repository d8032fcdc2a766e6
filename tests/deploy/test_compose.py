"""deploy/docker-compose.yml: the service, Prometheus and Grafana, their ports, volumes and mounts."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import pytest

from tests.deploy.contract import DATA_DIR, DEPLOY, HTTP_PORT, OPCUA_PORT, REPO, STOP_PORT

yaml = pytest.importorskip("yaml")

COMPOSE = DEPLOY / "docker-compose.yml"
SECRETS = ("APO_API_KEY_VIEWER", "APO_API_KEY_OPERATOR", "APO_API_KEY_ADMIN", "APO_OPCUA_USERS")


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return dict(yaml.safe_load(COMPOSE.read_text()))


def _bind_sources(service: dict[str, Any]) -> dict[str, str]:
    """container path -> host path of the relative bind mounts."""
    out = {}
    for v in service.get("volumes", []):
        src, dst = v.split(":")[:2]
        if src.startswith("."):
            out[dst] = src
    return out


def test_services(compose: dict[str, Any]) -> None:
    assert set(compose["services"]) == {"apo-morl", "prometheus", "grafana"}


def test_service_build_ports_and_data_volume(compose: dict[str, Any]) -> None:
    svc = compose["services"]["apo-morl"]
    context = (DEPLOY / svc["build"]["context"]).resolve()
    assert context == REPO and (context / svc["build"]["dockerfile"]).is_file()
    assert f"{HTTP_PORT}:{HTTP_PORT}" in svc["ports"] and f"{OPCUA_PORT}:{OPCUA_PORT}" in svc["ports"]
    assert f"{STOP_PORT}:{STOP_PORT}" in svc["ports"] and svc["environment"]["APO_STOP_PORT"] == str(STOP_PORT)
    named = [v.split(":") for v in svc["volumes"] if not v.startswith(".")]
    assert [vol for vol, path in named if path == DATA_DIR] == ["apo-data"]
    assert "apo-data" in compose["volumes"]
    assert svc["environment"]["APO_DATA_DIR"] == DATA_DIR
    assert svc["hostname"], "the OPC UA certificate names the hostname: it must not change per container"


def test_secrets_have_no_defaults(compose: dict[str, Any]) -> None:
    """Secrets must come from deploy/.env: compose stops with a message when one is unset."""
    env = compose["services"]["apo-morl"]["environment"]
    for name in SECRETS:
        assert re.fullmatch(rf"\$\{{{name}:\?[^}}]+\}}", env[name]), f"{name}: {env[name]!r}"
    example = (DEPLOY / "env.example").read_text()
    for name in SECRETS:
        assert re.search(rf"^{name}=.*CHANGE_ME", example, re.M), f"env.example: {name} without a placeholder"
    assert ".env" in (DEPLOY / ".gitignore").read_text().split()


def test_prometheus_mounts_its_config(compose: dict[str, Any]) -> None:
    prom = compose["services"]["prometheus"]
    mounts = _bind_sources(prom)
    conf_dir = DEPLOY / mounts["/etc/prometheus"]
    assert (conf_dir / "prometheus.yml").is_file() and (conf_dir / "alerts.yml").is_file()
    assert "--config.file=/etc/prometheus/prometheus.yml" in prom["command"]
    assert any(v.startswith("prometheus-data:") for v in prom["volumes"]) and "prometheus-data" in compose["volumes"]
    assert "9090:9090" in prom["ports"]


def test_grafana_mounts_provisioning_and_dashboards(compose: dict[str, Any]) -> None:
    graf = compose["services"]["grafana"]
    mounts = _bind_sources(graf)
    prov = DEPLOY / mounts["/etc/grafana/provisioning"]
    assert (prov / "datasources").is_dir() and (prov / "dashboards").is_dir()
    dashboards = DEPLOY / mounts["/var/lib/grafana/dashboards"]
    assert list(dashboards.glob("*.json"))
    assert graf["environment"]["GF_SECURITY_ADMIN_PASSWORD"].startswith("${GRAFANA_ADMIN_PASSWORD:?")
    assert "3000:3000" in graf["ports"] and "grafana-data" in compose["volumes"]


def test_build_takes_base_image_and_the_ca_folder(compose: dict[str, Any]) -> None:
    build = compose["services"]["apo-morl"]["build"]
    assert build["args"]["BASE_IMAGE"] == "${BASE_IMAGE:-python:3.11-slim}"
    # The CA certificates come from deploy/ca/ in the build context (no build secret: 1.29 has none).
    assert (DEPLOY / build["context"] / "deploy" / "ca" / "README.md").is_file()
    assert "name" not in compose, "docker-compose 1.29 refuses a top-level name"
    assert re.search(r"^COMPOSE_PROJECT_NAME=apo-morl$", (DEPLOY / "env.example").read_text(), re.M)


COMPOSE_CLIS = {"docker-compose 1.x": ["docker-compose"], "compose v2": ["docker", "compose"]}


def _compose_cli(kind: str) -> list[str] | None:
    import shutil
    import subprocess

    cmd = COMPOSE_CLIS[kind]
    if shutil.which(cmd[0]) is None:
        return None
    r = subprocess.run([*cmd, "version"], capture_output=True, text=True, timeout=60, check=False)
    return cmd if r.returncode == 0 else None


@pytest.mark.parametrize("kind", list(COMPOSE_CLIS))
def test_compose_cli_validates_the_file(kind: str, tmp_path: Path) -> None:
    """`config` with the real CLI and a filled-in env file: the schema, the interpolation, BASE_IMAGE."""
    import subprocess

    cmd = _compose_cli(kind)
    if cmd is None:
        pytest.skip(f"{kind} is not installed")
    env_file = tmp_path / "test.env"
    env_file.write_text((DEPLOY / "env.example").read_text().replace("CHANGE_ME", "not-a-placeholder"))
    run = [*cmd, "--env-file", str(env_file), "-f", str(COMPOSE), "config"]
    env = {"PATH": os.environ["PATH"], "HOME": str(tmp_path), "BASE_IMAGE": "localhost/base:offline"}
    r = subprocess.run(run, capture_output=True, text=True, timeout=120, check=False, env=env, cwd=DEPLOY)
    assert r.returncode == 0, r.stderr
    out = yaml.safe_load(r.stdout)
    assert out["services"]["apo-morl"]["build"]["args"]["BASE_IMAGE"] == "localhost/base:offline"
    assert out["services"]["apo-morl"]["environment"]["APO_API_KEY_VIEWER"] == "not-a-placeholder"
