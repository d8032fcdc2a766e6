"""The Dockerfile and .dockerignore, read without building (test_container.py builds)."""

from __future__ import annotations

import json
import re

from tests.deploy.contract import DATA_DIR, HTTP_PORT, OPCUA_PORT, REPO, STOP_PORT

DOCKERFILE = (REPO / "Dockerfile").read_text()
# Instructions with their continuation lines joined.
INSTRUCTIONS = [
    " ".join(line.split())
    for line in re.sub(r"\\\n", " ", DOCKERFILE).splitlines()
    if line.strip() and not line.lstrip().startswith("#")
]


def _stages() -> list[list[str]]:
    stages: list[list[str]] = []
    for ins in INSTRUCTIONS:
        if ins.startswith("FROM "):
            stages.append([])
        if stages:
            stages[-1].append(ins)
    return stages


def test_base_image_is_a_build_arg() -> None:
    assert INSTRUCTIONS[0] == "ARG BASE_IMAGE=python:3.11-slim"
    froms = [i for i in INSTRUCTIONS if i.startswith("FROM ")]
    assert froms == ["FROM ${BASE_IMAGE} AS builder", "FROM ${BASE_IMAGE} AS runtime"]


def test_runtime_dependencies_only() -> None:
    """`pip install` of the project without extras; nothing names torch or the [train]/[peers] extras."""
    pip = [cmd.split("&&")[0] for i in INSTRUCTIONS for cmd in i.split("pip install")[1:]]
    assert len(pip) == 2, pip  # the dependencies, then the project
    assert not [c for c in pip if re.search(r"\[(train|peers|dev)|torch", c)], pip
    assert "-r /tmp/requirements.txt" in pip[0] and "--no-deps" in pip[1] and "/src" in pip[1]
    assert "-c /src/deploy/constraints-runtime.txt" in pip[0], "the dependencies are not installed with the pins"
    assert all("--only-binary=:all:" in c for c in pip)  # wheels only
    assert '["project"]["dependencies"]' in DOCKERFILE  # requirements = the runtime list, not optional-dependencies
    assert any("import torch" in i and "! " in i for i in INSTRUCTIONS), "the build does not check for torch"


def test_plain_dockerfile_syntax() -> None:
    """No BuildKit-only syntax: Docker 20.10's default builder and docker-compose 1.29 must build it."""
    assert not [i for i in INSTRUCTIONS if "--mount=" in i or i.startswith(("# syntax", "RUN <<"))]
    assert not DOCKERFILE.lstrip().startswith("# syntax")


def test_extra_ca_from_deploy_ca_for_every_pip_step_and_only_in_the_builder() -> None:
    builder, runtime = _stages()
    copy = builder.index("COPY deploy/ca/ /tmp/extra-ca/")
    cert = builder.index("ENV PIP_CERT=/tmp/ca.pem")
    pips = [i for i, ins in enumerate(builder) if "pip install" in ins]
    assert copy < cert < min(pips), "pip must trust the extra CAs from its first install"
    assert "/tmp/extra-ca/*.pem" in builder[cert - 1] and "/tmp/extra-ca/*.crt" in builder[cert - 1]
    assert not [i for i in runtime if "extra-ca" in i or "ca.pem" in i or "PIP_CERT" in i]
    assert "COPY --from=builder /opt/venv /opt/venv" in runtime  # only the venv crosses over
    # The folder exists in a clone, so COPY finds it; what users put in it is never committed.
    ignored = (REPO / "deploy" / "ca" / ".gitignore").read_text().split()
    assert {"*.pem", "*.crt"} <= set(ignored) and (REPO / "deploy" / "ca" / "README.md").is_file()


def test_runtime_stage() -> None:
    runtime = _stages()[-1]
    text = "\n".join(runtime)
    # EGL with Mesa's llvmpipe; libOpenGL (GLVND) for the GL entry points, not libGL (GLX).
    for pkg in ("libegl1", "libopengl0", "libegl-mesa0", "libgl1-mesa-dri"):
        assert re.search(rf"\b{pkg}\b", text), pkg
    assert not re.search(r"\blibgl1\b(?!-mesa-dri)", text), "libgl1 (GLX) is not needed for EGL"
    assert "COPY --from=builder /opt/venv /opt/venv" in runtime
    (user,) = [i for i in runtime if i.startswith("USER ")]
    assert user.split()[1].split(":")[0] not in ("0", "root")
    assert f'VOLUME ["{DATA_DIR}"]' in runtime
    assert f"EXPOSE {HTTP_PORT} {OPCUA_PORT} {STOP_PORT}" in runtime
    (health,) = [i for i in runtime if i.startswith("HEALTHCHECK ")]
    assert "/readyz" in health
    (entry,) = [i for i in runtime if i.startswith("ENTRYPOINT ")]
    assert json.loads(entry.removeprefix("ENTRYPOINT ")) == ["apo-morl", "serve"]
    env = " ".join(i for i in runtime if i.startswith("ENV "))
    assert f"APO_DATA_DIR={DATA_DIR}" in env and "MUJOCO_GL=egl" in env
    assert f"APO_STOP_PORT={STOP_PORT}" in env


def test_dockerignore_keeps_the_context_small() -> None:
    lines = [ln.strip() for ln in (REPO / ".dockerignore").read_text().splitlines()]
    rules = [ln for ln in lines if ln and not ln.startswith("#")]
    assert rules[0] == "*", "allow-list expected"
    allowed = {r[1:].rstrip("/") for r in rules if r.startswith("!")}
    assert allowed == {
        "pyproject.toml",
        "README.md",
        "deploy/constraints-runtime.txt",
        "deploy/ca",
        "apo_morl",
        "sim_client",
        "policy_store",
        "service",
        "training",
    }
    assert "**/__pycache__" in rules


def test_constraints_are_copied_before_the_dependency_install() -> None:
    builder = _stages()[0]
    copy = builder.index("COPY deploy/constraints-runtime.txt /src/deploy/constraints-runtime.txt")
    install = next(i for i, ins in enumerate(builder) if "-r /tmp/requirements.txt" in ins)
    assert copy < install < builder.index("COPY . /src"), "the pins must be in the cached dependency layer"
