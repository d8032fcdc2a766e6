"""tests/deploy/engine.py picks an engine that can build here, and falls back to buildah when docker cannot.

Stub `docker` and `buildah` executables on PATH play each case (no daemon, a current client
without buildx, a daemon with no registry and no debootstrap, a working engine), so these run
on any machine; test_container.py then builds for real with whichever engine was picked.
"""

from __future__ import annotations

import io
import os
import stat
from pathlib import Path

import pytest

from tests.deploy import engine as ce

# A docker client whose behaviour the test sets with environment variables:
# STUB_INFO_RC (`docker info`), STUB_BUILDX_RC (`docker buildx version`), STUB_BUILD_RC
# (`docker build`, printing the buildx error when it fails with BuildKit on), STUB_IMAGE_RC
# (`docker image inspect`), STUB_PULL_RC (`docker pull`). Every call is appended to STUB_LOG.
DOCKER_STUB = """#!/bin/sh
echo "docker $* DOCKER_BUILDKIT=$DOCKER_BUILDKIT" >> "$STUB_LOG"
case "$1" in
  info) exit "$STUB_INFO_RC" ;;
  buildx) exit "$STUB_BUILDX_RC" ;;
  build)
    if [ "$STUB_BUILD_RC" != 0 ] && [ "$DOCKER_BUILDKIT" = 1 ]; then
      echo "ERROR: BuildKit is enabled but the buildx component is missing or broken." >&2
    fi
    exit "$STUB_BUILD_RC" ;;
  image) [ "$2" = rm ] && exit 0; exit "$STUB_IMAGE_RC" ;;
  pull) exit "$STUB_PULL_RC" ;;
esac
exit 0
"""
# buildah: `from scratch` fails, so the storage driver probe settles on vfs without mounting anything.
BUILDAH_STUB = """#!/bin/sh
echo "buildah $*" >> "$STUB_LOG"
case " $* " in *" from "*) exit 1 ;; esac
exit 0
"""


def _install(bin_dir: Path, name: str, text: str) -> None:
    path = bin_dir / name
    path.write_text(text)
    path.chmod(path.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)


@pytest.fixture
def stubs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """PATH holds only the stubs (they are shell scripts with builtins only); returns the call log."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    _install(bin_dir, "docker", DOCKER_STUB)
    _install(bin_dir, "buildah", BUILDAH_STUB)
    log = tmp_path / "calls.log"
    log.touch()
    monkeypatch.setenv("PATH", str(bin_dir))
    monkeypatch.setenv("STUB_LOG", str(log))
    for var, rc in {"INFO": 0, "BUILDX": 1, "BUILD": 0, "IMAGE": 0, "PULL": 1}.items():
        monkeypatch.setenv(f"STUB_{var}_RC", str(rc))
    monkeypatch.delenv("APO_CONTAINER_BASE_IMAGE", raising=False)
    monkeypatch.delenv("APO_CONTAINER_STORAGE_DRIVER", raising=False)
    monkeypatch.setattr(ce, "CACHE", tmp_path / "cache")  # no cached debootstrap tarball
    return log


def _kinds(engines: list[ce.Engine]) -> list[str]:
    return [e.kind for e in engines]


def test_docker_first_when_its_engine_can_build(stubs: Path) -> None:
    engines = ce.candidates()
    assert _kinds(engines) == ["docker", "buildah"]
    docker = engines[0]
    assert not docker.buildkit, "no buildx: the classic builder"
    calls = stubs.read_text()
    assert "docker build --quiet" in calls and "DOCKER_BUILDKIT=0" in calls, calls


def test_no_daemon_means_buildah(stubs: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A docker client with no daemon behind it (`docker info` fails): buildah, and no build is tried."""
    monkeypatch.setenv("STUB_INFO_RC", "1")
    assert _kinds(ce.candidates()) == ["buildah"]
    assert "docker build" not in stubs.read_text()


def test_a_daemon_that_cannot_build_means_buildah(stubs: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`docker info` answers, but the probe build fails (BuildKit on, the buildx plugin broken)."""
    monkeypatch.setenv("STUB_BUILDX_RC", "0")
    monkeypatch.setenv("STUB_BUILD_RC", "1")
    assert _kinds(ce.candidates()) == ["buildah"]
    assert "DOCKER_BUILDKIT=1" in stubs.read_text()


def test_no_base_image_means_buildah(stubs: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No python:3.11-slim, no registry, and no debootstrap (not root, or not installed)."""
    monkeypatch.setenv("STUB_IMAGE_RC", "1")
    monkeypatch.setattr(ce, "_can_debootstrap", lambda: False)
    assert _kinds(ce.candidates()) == ["buildah"]


def test_nothing_at_all(stubs: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STUB_INFO_RC", "1")
    os.unlink(stubs.parent / "bin" / "buildah")
    assert ce.candidates() == [] and ce.find_engine() is None


def test_build_falls_back_when_docker_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    """A docker build that fails all the same (here: the base) hands over to buildah, saying why."""
    docker, buildah = ce.Engine("docker"), ce.Engine("buildah")
    monkeypatch.setattr(ce, "trim_store", lambda engine: False)

    def base_image(engine: ce.Engine, log: object) -> str:
        if engine.kind == "docker":
            raise ce.EngineError("docker import ... -> 1\nno space left on device")
        return "localhost/base"

    built_with: list[str] = []

    def build(engine: ce.Engine, base: str, tag: str, log: object) -> float:
        built_with.append(engine.kind)
        return 1.0

    monkeypatch.setattr(ce, "base_image", base_image)
    monkeypatch.setattr(ce, "build", build)
    log = io.StringIO()
    result = ce.build_with_fallback([docker, buildah], log)
    assert result.engine is buildah and result.base == "localhost/base" and built_with == ["buildah"]
    assert len(result.failed) == 1 and "no space left on device" in result.failed[0]
    assert "docker could not build" in log.getvalue()

    def no_base(engine: ce.Engine, log: object) -> str:
        raise ce.EngineError(f"{engine.kind}: no base")

    monkeypatch.setattr(ce, "base_image", no_base)
    with pytest.raises(ce.EngineError, match="no engine could build") as exc:
        ce.build_with_fallback([docker, buildah])
    assert "docker: no base" in str(exc.value) and "buildah: no base" in str(exc.value)


def test_docker_builds_on_the_host_network() -> None:
    """A daemon without a bridge or NAT (dockerd --bridge=none, --iptables=false) still reaches PyPI."""
    cmd = ce.build_command(ce.Engine("docker"), "localhost/base")
    assert cmd[:2] == ["docker", "build"] and cmd[cmd.index("--network") + 1] == "host"
    assert "BASE_IMAGE=localhost/base" in cmd and cmd[-1] == str(ce.REPO)
