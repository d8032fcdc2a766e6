"""deploy/k8s: schema validation (kubernetes-validate, where installed) and the structure k3s edge nodes need."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from tests.deploy.contract import DATA_DIR, DEPLOY, HTTP_PORT, OPCUA_PORT, STOP_PORT

yaml = pytest.importorskip("yaml")

K8S = DEPLOY / "k8s"
KUBERNETES_VERSION = "1.31"  # k3s stable channel at the time of writing; any 1.2x+ accepts these


def _docs() -> list[tuple[Path, dict[str, Any]]]:
    out = []
    for path in sorted(K8S.glob("*.yaml")):
        out += [(path, doc) for doc in yaml.safe_load_all(path.read_text()) if doc]
    return out


def _by_kind() -> dict[str, list[dict[str, Any]]]:
    kinds: dict[str, list[dict[str, Any]]] = {}
    for _, doc in _docs():
        kinds.setdefault(doc["kind"], []).append(doc)
    return kinds


def _one(kind: str) -> dict[str, Any]:
    (doc,) = _by_kind()[kind]
    return doc


API_VERSIONS = {
    "Namespace": "v1",
    "ConfigMap": "v1",
    "Secret": "v1",
    "PersistentVolumeClaim": "v1",
    "Service": "v1",
    "Deployment": "apps/v1",
    "Kustomization": "kustomize.config.k8s.io/v1beta1",
}


def test_every_manifest_has_api_version_kind_and_metadata() -> None:
    for path, doc in _docs():
        assert API_VERSIONS.get(doc["kind"]) == doc["apiVersion"], f"{path.name}: {doc['kind']} {doc['apiVersion']}"
        if doc["kind"] != "Kustomization":
            assert doc["metadata"]["name"], path.name
            if doc["kind"] != "Namespace":
                assert doc["metadata"]["namespace"] == "apo-morl", path.name


def test_schema_with_kubernetes_validate() -> None:
    kv = pytest.importorskip("kubernetes_validate", reason="kubernetes-validate not installed (pip)")
    for path, doc in _docs():
        if doc["kind"] == "Kustomization":
            continue  # not a Kubernetes API object
        try:
            kv.validate(doc, KUBERNETES_VERSION, strict=True)
        except kv.ValidationError as exc:
            pytest.fail(f"{path.name}: {exc.message} at {list(exc.path)}")


def test_kustomization_lists_every_file() -> None:
    kust = _one("Kustomization")
    listed = set(kust["resources"])
    files = {p.name for p in K8S.glob("*.yaml") if p.name != "kustomization.yaml"}
    assert listed == files


def test_deployment_one_pod_per_cell_pinned_to_its_node() -> None:
    dep = _one("Deployment")
    spec, pod = dep["spec"], dep["spec"]["template"]["spec"]
    assert spec["replicas"] == 1
    assert spec["strategy"]["type"] == "Recreate"  # never two controllers for one cell, even during a rollout
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert spec["selector"]["matchLabels"].items() <= labels.items()
    assert pod.get("nodeSelector") or pod.get("affinity", {}).get("nodeAffinity"), "not pinned to the cell's node"
    assert pod["hostname"], "the OPC UA certificate names the hostname: it must not change per pod"


def test_deployment_probes_ports_resources_and_security() -> None:
    pod = _one("Deployment")["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"http": HTTP_PORT, "opcua": OPCUA_PORT, "stop": STOP_PORT}
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    for probe in ("livenessProbe", "readinessProbe", "startupProbe"):
        port = c[probe]["httpGet"]["port"]
        assert port in ("http", HTTP_PORT), probe
    for kind in ("requests", "limits"):
        assert {"cpu", "memory"} <= set(c["resources"][kind]), kind
    assert pod["securityContext"]["runAsNonRoot"] is True
    assert pod["securityContext"]["runAsUser"] != 0
    assert c["securityContext"]["allowPrivilegeEscalation"] is False
    assert c["securityContext"]["capabilities"]["drop"] == ["ALL"]


def test_deployment_config_secret_and_volume_references() -> None:
    pod = _one("Deployment")["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    refs = {k: v["name"] for src in c["envFrom"] for k, v in src.items()}
    assert refs == {
        "configMapRef": _one("ConfigMap")["metadata"]["name"],
        "secretRef": _one("Secret")["metadata"]["name"],
    }
    mounts = {m["mountPath"]: m["name"] for m in c["volumeMounts"]}
    volumes = {v["name"]: v for v in pod["volumes"]}
    data = volumes[mounts[DATA_DIR]]
    assert data["persistentVolumeClaim"]["claimName"] == _one("PersistentVolumeClaim")["metadata"]["name"]
    if c["securityContext"].get("readOnlyRootFilesystem"):
        assert "/tmp" in mounts, "a read-only root needs a writable /tmp"


def test_configmap_has_no_secrets_and_secret_has_marked_placeholders() -> None:
    config = _one("ConfigMap")["data"]
    assert all(k.startswith("APO_") for k in config)
    assert config["APO_DATA_DIR"] == DATA_DIR
    assert config["APO_HTTP_PORT"] == str(HTTP_PORT) and config["APO_OPCUA_PORT"] == str(OPCUA_PORT)
    assert config["APO_STOP_PORT"] == str(STOP_PORT)
    assert not {k for k in config if "KEY" in k or "USERS" in k or "PASSWORD" in k}
    secret = _one("Secret")["stringData"]
    assert set(secret) == {"APO_API_KEY_VIEWER", "APO_API_KEY_OPERATOR", "APO_API_KEY_ADMIN", "APO_OPCUA_USERS"}
    for key in ("APO_API_KEY_VIEWER", "APO_API_KEY_OPERATOR", "APO_API_KEY_ADMIN"):
        assert secret[key] == "CHANGE_ME"  # a value the service refuses, so a forgotten one cannot go live
    users = json.loads(secret["APO_OPCUA_USERS"])
    assert users and all(u["password"] == "CHANGE_ME" and u["role"] in {"viewer", "operator", "admin"} for u in users)
    assert "PLACEHOLDER" in (K8S / "secret.yaml").read_text().upper()


def test_service_exposes_http_and_opcua_to_the_pod() -> None:
    svc, dep = _one("Service"), _one("Deployment")
    assert svc["spec"]["selector"].items() <= dep["spec"]["template"]["metadata"]["labels"].items()
    ports = {p["name"]: (p["port"], p["targetPort"]) for p in svc["spec"]["ports"]}
    assert ports == {"http": (HTTP_PORT, "http"), "opcua": (OPCUA_PORT, "opcua"), "stop": (STOP_PORT, "stop")}


def test_pvc_is_single_node_storage() -> None:
    pvc = _one("PersistentVolumeClaim")["spec"]
    assert pvc["accessModes"] == ["ReadWriteOnce"]
    assert pvc["resources"]["requests"]["storage"]
