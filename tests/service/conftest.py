"""A real `apo-morl serve` process per module, reached over loopback (HTTP and OPC UA)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from policy_store.synthetic import build_archive
from service.metrics import BUCKETS
from sim_client.config import CellConfig
from sim_client.layout import layouts_dict

#: Keys and passwords strong enough for the start-up checks outside --dev (docs/service.md#credentials).
KEYS = {
    "viewer": "test-viewer-Qm7xK2pL9vR4tW8z",
    "operator": "test-operator-Hn3bY6cJ1dF5gS0a",
    "admin": "test-admin-Ue4iO7wE2rT9yP3q",
}
PASSWORDS = {
    "viewer": "viewer-pass-word-1",
    "operator": "operator-pass-word-2",
    "admin": "admin-pass-word-3",
    "safety": "safety-pass-word-4",
}
#: Seconds for a service to become ready; raise it on a machine that is busy with other work.
START_TIMEOUT = float(os.environ.get("APO_TEST_START_TIMEOUT", "90"))
# How long the loop may be away from its grid before a test blames its input for holding it
# up. The core is a SCHED_FIFO process of its own, so a request cannot take its CPU; what is
# left on a VM is the host taking the vCPU. With both cores loaded and no request at all, the
# loop missed 38 deadlines in 240 s; 38 of 4 791 intervals between two ticks' starts were
# 100-250 ms and none longer (apo_tick_interval_seconds, 2026-12-25). So a test cannot ask for
# zero misses, but input that held the loop up, wherever in the loop, shows as a longer interval.
STALL_S = 0.25
assert STALL_S in BUCKETS, "stalled_ticks reads the histogram's bucket at STALL_S"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_archive(
    directory: Path, n_entries: int = 12, nan_output: bool = False, seed: int = 0, id_prefix: str = "p"
) -> Path:
    """A synthetic archive for the service's own cell config (so its hash matches)."""
    build_archive(
        directory,
        n_entries,
        layouts_dict(),
        seed=seed,
        nan_output=nan_output,
        id_prefix=id_prefix,
        env_config_hash=CellConfig().config_hash(),
    )
    return directory


def make_trap_archive(directory: Path, n_entries: int = 4) -> Path:
    """An archive that passes validation but outputs NaN in the first half of every episode.

    Each graph adds 0 * sqrt(elapsed - 0.5) to its action: finite at the midpoint
    observation the store warms up on, NaN whenever the episode is less than half over.
    """
    import onnx
    from onnx import helper, numpy_helper

    from policy_store.manifest import read_manifest, sha256_file, write_manifest
    from sim_client.layout import OBSERVATION

    make_archive(directory, n_entries)
    manifest = read_manifest(directory)
    k = OBSERVATION.slice("elapsed").start
    for path in sorted({directory / e.file for e in manifest.entries}):
        model = onnx.load(path)
        g = model.graph
        out = g.output[0].name
        for n in g.node:
            n.output[:] = [("pre" if o == out else o) for o in n.output]
        g.initializer.extend(
            [
                numpy_helper.from_array(np.array([k], np.int64), "trap_idx"),
                numpy_helper.from_array(np.array(0.5, np.float32), "trap_half"),
                numpy_helper.from_array(np.array(0.0, np.float32), "trap_zero"),
            ]
        )
        g.node.extend(
            [
                helper.make_node("Gather", [g.input[0].name, "trap_idx"], ["trap_x"], axis=1),
                helper.make_node("Sub", ["trap_x", "trap_half"], ["trap_d"]),
                helper.make_node("Sqrt", ["trap_d"], ["trap_s"]),
                helper.make_node("Mul", ["trap_s", "trap_zero"], ["trap_m"]),
                helper.make_node("Add", ["pre", "trap_m"], [out]),
            ]
        )
        onnx.checker.check_model(model)
        onnx.save(model, path)
    entries = [e.model_copy(update={"sha256": sha256_file(directory / e.file)}) for e in manifest.entries]
    write_manifest(manifest.model_copy(update={"entries": entries}), directory)
    return directory


@dataclass
class Service:
    """One running service process and clients for it."""

    proc: subprocess.Popen[bytes]
    http_port: int
    opcua_port: int
    data_dir: Path
    log_path: Path
    dev: bool
    headers: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def endpoint(self) -> str:
        return f"opc.tcp://127.0.0.1:{self.opcua_port}/apo-morl/"

    def client(self, role: str | None = "viewer") -> httpx.Client:
        headers = {"Authorization": f"Bearer {self.key(role)}"} if role else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=10.0)

    def key(self, role: str | None) -> str:
        if role is None:
            return ""
        return f"dev-{role}" if self.dev else KEYS[role]

    def password(self, role: str) -> str:
        return "dev-password" if self.dev else PASSWORDS[role]

    def trust(self, cert: Path) -> None:
        """Put a client certificate in the service's OPC UA trust list (what `apo-morl certs promote` does)."""
        from service.opcua_security import TrustList

        TrustList(self.data_dir / "pki").promote(str(cert))

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def metric(self, name: str, labels: str = "") -> float:
        """The value of one sample on /metrics (0 when absent)."""
        # /metrics needs a viewer key outside --dev (APO_METRICS_REQUIRE_KEY); any key passes in dev.
        auth = {"Authorization": f"Bearer {self.key('viewer')}"}
        text = httpx.get(f"{self.url}/metrics", headers=auth, timeout=5.0).text
        prefix = f"{name}{{{labels}}}" if labels else name
        total = 0.0
        for line in text.splitlines():
            if line.startswith(prefix + " ") or (not labels and line.startswith(name + "{")):
                total += float(line.rsplit(" ", 1)[1])
        return total

    def stalled_ticks(self) -> float:
        """Intervals between consecutive ticks' starts so far that were longer than STALL_S."""
        auth = {"Authorization": f"Bearer {self.key('viewer')}"}
        text = httpx.get(f"{self.url}/metrics", headers=auth, timeout=5.0).text  # one scrape: both counts agree
        (family,) = (f for f in text_string_to_metric_families(text) if f.name == "apo_tick_interval_seconds")
        samples = {(s.name, s.labels.get("le")): s.value for s in family.samples}
        intervals = samples[("apo_tick_interval_seconds_count", None)]
        return intervals - samples[("apo_tick_interval_seconds_bucket", str(STALL_S))]

    def wait_ticks(self, n: int, timeout: float = 30.0) -> None:
        start = self.metric("apo_ticks_total")
        deadline = time.monotonic() + timeout
        while self.metric("apo_ticks_total") < start + n:
            if time.monotonic() > deadline:
                raise AssertionError(f"fewer than {n} ticks in {timeout} s")
            time.sleep(0.05)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return int(self.proc.returncode)


def start_service(
    tmp: Path,
    archive: Path | None,
    dev: bool = False,
    extra_env: dict[str, str] | None = None,
    args: list[str] | None = None,
) -> Service:
    http_port, opcua_port = free_port(), free_port()
    data_dir = tmp / "data"
    env = {k: v for k, v in os.environ.items() if not k.startswith("APO_")}
    if not dev:
        env.update({f"APO_API_KEY_{role.upper()}": key for role, key in KEYS.items()})
        env["APO_OPCUA_USERS"] = json.dumps(
            [{"username": role, "password": pw, "role": role} for role, pw in PASSWORDS.items()]
        )
    env.update({"APO_HTTP_HOST": "127.0.0.1", "APO_OPCUA_HOST": "127.0.0.1", **(extra_env or {})})
    cmd = [
        sys.executable,
        "-m",
        "apo_morl",
        "serve",
        "--http-port",
        str(http_port),
        "--opcua-port",
        str(opcua_port),
        "--data-dir",
        str(data_dir),
    ]
    if archive is not None:
        cmd += ["--archive", str(archive)]
    if dev:
        cmd.append("--dev")
    cmd += args or []
    log_path = tmp / "service.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
    svc = Service(proc, http_port, opcua_port, data_dir, log_path, dev)
    deadline = time.monotonic() + START_TIMEOUT
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"service exited with {proc.returncode}:\n{svc.log()}")
        try:
            if httpx.get(f"{svc.url}/readyz", timeout=2.0).status_code == 200:
                return svc
        except httpx.HTTPError:
            pass
        time.sleep(0.25)
    svc.stop(signal.SIGKILL)
    raise AssertionError(f"service not ready within {START_TIMEOUT} s:\n{svc.log()}")


@pytest.fixture(scope="module")
def archives(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("archives")
    return {
        "a": make_archive(root / "a", 12, seed=0, id_prefix="a"),
        "b": make_archive(root / "b", 8, seed=1, id_prefix="b"),
    }


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory, archives: dict[str, Path]) -> Iterator[Service]:
    """The secured (non-dev) service every REST and OPC UA test of a module shares."""
    svc = start_service(tmp_path_factory.mktemp("svc"), archives["a"])
    yield svc
    svc.stop()
