"""deploy/systemd/apo-morl.service: required keys, `systemd-analyze verify` and its security score."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.deploy.contract import DATA_DIR, DEPLOY

UNIT = DEPLOY / "systemd" / "apo-morl.service"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed")


def _unit() -> dict[str, dict[str, list[str]]]:
    """Section -> key -> values (systemd keys repeat, e.g. Environment=)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for raw in UNIT.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), {})
            continue
        assert current is not None, f"key outside a section: {line}"
        key, _, value = line.partition("=")
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def test_required_keys() -> None:
    u = _unit()
    svc = u["Service"]
    assert svc["ExecStart"][0].endswith("/venv/bin/apo-morl serve")
    assert svc["EnvironmentFile"][0].startswith("/etc/apo-morl/")
    assert svc["Restart"] == ["on-failure"]
    assert svc.get("DynamicUser") == ["yes"] or svc.get("User"), "runs as root"
    assert svc["StateDirectory"] == ["apo-morl"]
    env = dict(e.split("=", 1) for e in svc["Environment"])
    assert env["APO_DATA_DIR"] == DATA_DIR  # = /var/lib/ + StateDirectory
    assert env["MUJOCO_GL"] == "egl"
    for key in ("NoNewPrivileges", "ProtectSystem", "ProtectHome", "PrivateTmp", "PrivateDevices"):
        assert svc[key][0] in ("yes", "strict", "true"), key
    assert svc["CapabilityBoundingSet"] == [""]
    assert u["Install"]["WantedBy"] == ["multi-user.target"]
    assert "network-online.target" in u["Unit"]["After"][0]


def test_env_example_lists_the_secrets() -> None:
    text = (DEPLOY / "apo-morl.env.example").read_text()
    parser = configparser.ConfigParser(interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # keep the keys' case
    parser.read_string("[env]\n" + text)
    env = parser["env"]
    for key in ("APO_API_KEY_VIEWER", "APO_API_KEY_OPERATOR", "APO_API_KEY_ADMIN", "APO_OPCUA_USERS"):
        assert "CHANGE_ME" in env[key], key


def _local_copy(tmp_path: Path) -> Path:
    """The unit with ExecStart pointing at this venv's apo-morl (verify checks that the binary exists)."""
    venv = Path(sys.prefix)
    if not (venv / "bin" / "apo-morl").exists():
        pytest.skip("apo-morl is not installed in this interpreter's environment")
    copy = tmp_path / UNIT.name
    copy.write_text(UNIT.read_text().replace("/opt/apo-morl/venv", str(venv)))
    return copy


def _analyze(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run([ANALYZE, *args], capture_output=True, text=True, timeout=60, check=False, cwd=cwd)


@needs_analyze
def test_systemd_analyze_verify(tmp_path: Path) -> None:
    proc = _analyze("verify", str(_local_copy(tmp_path)), cwd=tmp_path)
    assert proc.returncode == 0 and not proc.stderr.strip(), proc.stdout + proc.stderr


@needs_analyze
def test_systemd_analyze_security(tmp_path: Path) -> None:
    """Exposure level at most 3.0 ("OK") in systemd's own scoring."""
    proc = _analyze("security", "--offline=yes", "--threshold=30", str(_local_copy(tmp_path)), cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr
