"""Every start-up failure a user can cause: a non-zero exit, at most 3 lines on stderr, a hint, no traceback."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from service.credentials import hashed_form, new_key
from tests.service.conftest import KEYS, PASSWORDS, START_TIMEOUT, free_port, make_archive

REPO = Path(__file__).resolve().parents[2]
SECRETS = {
    **{f"APO_API_KEY_{role.upper()}": key for role, key in KEYS.items()},
    "APO_OPCUA_USERS": json.dumps([{"username": r, "password": pw, "role": r} for r, pw in PASSWORDS.items()]),
}


def serve(args: list[str], env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """`apo-morl serve` on loopback with valid secrets unless `env` overrides them."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("APO_")}
    full = {**base, "APO_HTTP_HOST": "127.0.0.1", "APO_OPCUA_HOST": "127.0.0.1", **SECRETS, **(env or {})}
    full = {k: v for k, v in full.items() if v != "<unset>"}
    return subprocess.run(
        [sys.executable, "-m", "apo_morl", "serve", *args],
        check=False,
        env=full,
        capture_output=True,
        text=True,
        timeout=max(120.0, START_TIMEOUT),
        cwd=REPO,
    )


def assert_refused(r: subprocess.CompletedProcess[str], code: int, *expected: str) -> None:
    """Exit `code`, at most 3 lines on stderr with an error and a hint, each of `expected` in them."""
    lines = r.stderr.strip().splitlines()
    assert r.returncode == code, r.stderr
    assert 1 <= len(lines) <= 3, r.stderr
    assert "Traceback" not in r.stderr
    assert lines[0].startswith("error: "), r.stderr
    assert any(line.startswith("hint: ") for line in lines), r.stderr
    for text in expected:
        assert text in r.stderr, f"{text!r} not in:\n{r.stderr}"


@pytest.fixture
def listening() -> Iterator[int]:
    """A port that another process (this one) listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield int(s.getsockname()[1])


def ports(http: int = 0, opcua: int = 0) -> list[str]:
    return ["--http-port", str(http or free_port()), "--opcua-port", str(opcua or free_port())]


def test_missing_archive(tmp_path: Path) -> None:
    r = serve(["--archive", str(tmp_path / "nonexistent"), "--data-dir", str(tmp_path / "d"), *ports()])
    assert_refused(r, 3, "archive directory not found", str(tmp_path / "nonexistent"), "--archive")


def _bad_manifest(a: Path) -> None:
    (a / "manifest.json").write_text("{ not json")


def _no_manifest(a: Path) -> None:
    (a / "manifest.json").unlink()


def _missing_policy(a: Path) -> None:
    next(a.rglob("*.onnx")).unlink()


def _tampered_policy(a: Path) -> None:
    p = next(a.rglob("*.onnx"))
    p.write_bytes(p.read_bytes() + b"\0")


def _truncated_policy(a: Path) -> None:
    # A file that is not a graph, with the checksum the manifest expects: ONNX Runtime refuses it.
    from policy_store.manifest import read_manifest, sha256_file, write_manifest

    p = next(a.rglob("*.onnx"))
    p.write_bytes(p.read_bytes()[:100])
    m = read_manifest(a)
    entries = [e.model_copy(update={"sha256": sha256_file(p)}) if (a / e.file) == p else e for e in m.entries]
    write_manifest(m.model_copy(update={"entries": entries}), a)


@pytest.mark.parametrize(
    ("corrupt", "reason"),
    [
        (_bad_manifest, "manifest.json"),
        (_no_manifest, "manifest.json"),
        (_missing_policy, ".onnx"),
        (_tampered_policy, "sha256 mismatch"),
        (_truncated_policy, "ONNX Runtime cannot load the graph"),
    ],
    ids=["bad-json-manifest", "no-manifest", "missing-policy", "tampered-policy", "not-a-graph"],
)
def test_corrupt_archive(tmp_path: Path, corrupt: Callable[[Path], None], reason: str) -> None:
    archive = make_archive(tmp_path / "a", 3)
    corrupt(archive)
    r = serve(["--archive", str(archive), "--data-dir", str(tmp_path / "d"), *ports()])
    assert_refused(r, 3, "archive refused", reason, "--archive", "apo-morl export")


def test_http_port_in_use(tmp_path: Path, listening: int) -> None:
    r = serve(["--data-dir", str(tmp_path / "d"), *ports(http=listening)])
    assert_refused(r, 3, f"HTTP port {listening} on 127.0.0.1 is already in use", "--http-port")


def test_opcua_port_in_use(tmp_path: Path, listening: int) -> None:
    r = serve(["--data-dir", str(tmp_path / "d"), *ports(opcua=listening)])
    assert_refused(r, 3, f"OPC UA port {listening} on 127.0.0.1 is already in use", "--opcua-port")


@pytest.mark.parametrize("layout", ["file", "under-a-file", "read-only"])
def test_unusable_data_dir(tmp_path: Path, layout: str) -> None:
    (tmp_path / "f").write_text("a file, not a directory")
    data = {"file": tmp_path / "f", "under-a-file": tmp_path / "f" / "data", "read-only": tmp_path / "ro"}[layout]
    if layout == "read-only":
        if os.geteuid() == 0:
            pytest.skip("root writes into a read-only directory; the other layouts cover the error path")
        data.mkdir(mode=0o500)
    r = serve(["--data-dir", str(data), *ports()])
    assert_refused(r, 3, f"data directory {data} is not usable", "--data-dir")


def test_data_dir_from_the_environment_names_the_variable(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("")
    r = serve(ports(), {"APO_DATA_DIR": str(tmp_path / "f")})
    assert_refused(r, 3, "not usable", "APO_DATA_DIR")


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"APO_OPCUA_USERS": "[{'username': 'scada'}]"}, ("APO_OPCUA_USERS is not valid JSON", '"role": "operator"')),
        (
            {"APO_OPCUA_USERS": '[{"username": "scada", "password": "pw-123456", "role": "root"}]'},
            ("APO_OPCUA_USERS[0].role",),
        ),
        ({"APO_CONTROL_PERIOD": "fast"}, ("APO_CONTROL_PERIOD", "'fast'", "docs/service.md")),
        ({"APO_SELECTION_MODE": "best"}, ("APO_SELECTION_MODE", "'nearest' or 'utility'")),
    ],
    ids=["opcua-users-not-json", "opcua-users-bad-role", "control-period", "selection-mode"],
)
def test_bad_setting_names_the_variable(tmp_path: Path, env: dict[str, str], expected: tuple[str, ...]) -> None:
    r = serve(["--data-dir", str(tmp_path / "d"), *ports()], env)
    assert_refused(r, 2, *expected)


def test_bad_flag_value_names_the_flag(tmp_path: Path) -> None:
    r = serve(["--data-dir", str(tmp_path / "d"), "--http-port", "70000", "--opcua-port", str(free_port())])
    assert_refused(r, 2, "--http-port", "70000")


def test_missing_secrets_point_to_the_example(tmp_path: Path) -> None:
    r = serve(["--data-dir", str(tmp_path / "d"), *ports()], dict.fromkeys(SECRETS, "<unset>"))
    assert_refused(r, 2, "refusing to start outside --dev", "APO_API_KEY_VIEWER is missing", "APO_OPCUA_USERS is empty")
    assert "deploy/apo-morl.env.example" in r.stderr and "--env-file" in r.stderr and "--dev" in r.stderr
    assert (REPO / "deploy" / "apo-morl.env.example").is_file()


def test_env_file_is_read(tmp_path: Path, listening: int) -> None:
    """The unedited example is refused for its placeholders; a filled-in copy passes the secrets check."""
    unset = dict.fromkeys(SECRETS, "<unset>")
    example = REPO / "deploy" / "apo-morl.env.example"
    r = serve(["--env-file", str(example), "--data-dir", str(tmp_path / "d"), *ports()], unset)
    assert_refused(r, 2, "APO_API_KEY_VIEWER is a placeholder", "placeholder password")

    filled = tmp_path / "apo-morl.env"
    text = example.read_text()
    for role in ("VIEWER", "OPERATOR", "ADMIN"):  # as the example says: the sha256 form of `apo-morl keys new`
        text = text.replace(f"APO_API_KEY_{role}=CHANGE_ME", f"APO_API_KEY_{role}={hashed_form(new_key())}")
    filled.write_text(text.replace('"password":"CHANGE_ME"', '"password":"a-real-one-of-16"'))
    # It gets past the secrets to the next check, the busy port.
    r = serve(["--env-file", str(filled), "--data-dir", str(tmp_path / "d"), *ports(http=listening)], unset)
    assert_refused(r, 3, "HTTP port", "already in use")

    r = serve(["--env-file", str(tmp_path / "nope.env"), *ports()], unset)
    assert_refused(r, 2, "nope.env not found", "deploy/apo-morl.env.example")


@pytest.mark.parametrize("how", ["flag", "env"])
def test_debug_shows_the_traceback(tmp_path: Path, how: str) -> None:
    args = ["--archive", str(tmp_path / "nonexistent"), "--data-dir", str(tmp_path / "d"), *ports()]
    r = serve([*args, "--debug"] if how == "flag" else args, {"APO_DEBUG": "1"} if how == "env" else None)
    assert r.returncode != 0
    assert "Traceback" in r.stderr and "MissingFileError" in r.stderr


def test_nothing_written_before_the_archive_is_accepted(tmp_path: Path) -> None:
    """A refused start leaves no audit log or certificates behind (the data dir is only probed)."""
    data = tmp_path / "d"
    serve(["--archive", str(tmp_path / "nonexistent"), "--data-dir", str(data), *ports()])
    assert data.is_dir() and not any(data.iterdir())
    shutil.rmtree(data)
