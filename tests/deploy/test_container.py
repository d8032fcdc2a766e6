"""Build the service image and run it: readiness, priorities over REST, the cell view, an OPC UA read, the
latency benchmark, no torch inside, the size budget.

Skipped only when the machine has no builder at all (no answering docker engine, no
buildah); see tests/deploy/engine.py for how each is driven. A first build here takes
about five minutes (debootstrap + PyPI downloads), a rebuild after a source edit about
one (cached layers under ~/.cache/apo-morl-container).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import re
import socket
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
from packaging.utils import canonicalize_name

from tests.deploy import engine as ce

pytestmark = [pytest.mark.container, pytest.mark.timeout(3600)]

KEYS = {"viewer": "test-viewer-key-7f3a", "operator": "test-operator-key-91c2", "admin": "test-admin-key-4d8e"}
NAMESPACE = "urn:apo-morl:sorting-cell"
READY_TIMEOUT = 180.0
#: Installed with mujoco, removed by the Dockerfile (the interactive viewers).
UNINSTALLED = {"mujoco-studio", "mujoco-studio-wasm", "glfw"}


def _report(request: pytest.FixtureRequest, line: str) -> None:
    """Print past pytest's output capture (build time and image size belong in the log)."""
    capman = request.config.pluginmanager.getplugin("capturemanager")
    with capman.global_and_fixture_disabled():
        print(f"\n[container] {line}", flush=True)


@pytest.fixture(scope="module")
def built(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> ce.Built:
    """The image, built by the first engine that can (docker if its daemon can build here, else buildah)."""
    engines = ce.candidates()
    if not engines:
        pytest.skip("no container builder: no docker engine that can build here and buildah is not installed")
    log_path = tmp_path_factory.mktemp("container") / "build.log"
    with log_path.open("w") as log:
        try:
            result = ce.build_with_fallback(engines, log)
        except ce.EngineError as exc:
            pytest.fail(f"image build failed ({exc}); full log: {log_path}\n{ce._tail(log_path.read_text(), 80)}")
    for failure in result.failed:
        _report(request, f"could not build with {failure.splitlines()[0]}; the next engine took over")
    if result.trimmed:
        _report(request, "emptied the oversized build store; building from the cached base tarball")
    size = ce.image_size(result.engine)
    _report(request, f"engine: {result.engine.describe()}")
    _report(request, f"build: {' '.join(ce.build_command(result.engine, result.base))}")
    times = f"{result.base_s:.0f} s; image build {result.build_s:.0f} s"
    _report(request, f"base image {result.base}: {times}; size {size / 1e6:.0f} MB")
    return result


@pytest.fixture(scope="module")
def engine(built: ce.Built) -> ce.Engine:
    return built.engine


@pytest.fixture(scope="module")
def image(built: ce.Built) -> str:
    return ce.IMAGE


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ----------------------------------------------------------------------------- image


def test_image_config(engine: ce.Engine, image: str) -> None:
    cfg = ce.image_config(engine, image)
    assert cfg["User"] not in ("", "0", "root") and not cfg["User"].startswith(("0:", "root"))
    assert {"8000/tcp", "4840/tcp"} <= set(cfg["ExposedPorts"])
    assert "/var/lib/apo-morl" in cfg["Volumes"]
    assert cfg["Entrypoint"] == ["apo-morl", "serve"]
    assert "/readyz" in " ".join(cfg["Healthcheck"]["Test"])
    env = dict(item.split("=", 1) for item in cfg["Env"])
    assert env["APO_DATA_DIR"] == "/var/lib/apo-morl"
    assert env["MUJOCO_GL"] == "egl"


def test_image_size(engine: ce.Engine, image: str) -> None:
    """The issue's budget: at most 600 MB uncompressed (APO_CONTAINER_MAX_MB overrides, e.g. for another base)."""
    limit = float(os.environ.get("APO_CONTAINER_MAX_MB", "600"))
    size = ce.image_size(engine, image) / 1e6
    assert size <= limit, f"image is {size:.0f} MB uncompressed, budget {limit:.0f} MB (docs/deploy.md, The image)"


def test_no_torch_and_no_training_extras(engine: ce.Engine, image: str) -> None:
    rc, out = ce.run_once(engine, ["python", "-c", "import torch"])
    assert rc != 0 and "No module named 'torch'" in out, out
    probe = (
        "import importlib.metadata as m, json; "
        "print(json.dumps(sorted(d.metadata['Name'].lower() for d in m.distributions())))"
    )
    rc, out = ce.run_once(engine, ["python", "-c", probe])
    assert rc == 0, out
    installed = set(json.loads(next(line for line in out.splitlines() if line.startswith("["))))
    extras = {"torch", "stable-baselines3", "mo-gymnasium", "pymoo", "ray", "morl-baselines", "scipy", "matplotlib"}
    assert not installed & extras, f"training extras in the runtime image: {sorted(installed & extras)}"
    assert {"apo-morl", "onnxruntime", "mujoco", "asyncua", "fastapi"} <= installed


def test_installed_versions_are_the_pins(engine: ce.Engine, image: str) -> None:
    """pip installed exactly deploy/constraints-runtime.txt (less what the Dockerfile uninstalls)."""
    from tests.deploy.constraints import read

    probe = (
        "import importlib.metadata as m, json; "
        "print(json.dumps({d.metadata['Name']: d.version for d in m.distributions()}))"
    )
    rc, out = ce.run_once(engine, ["python", "-c", probe])
    assert rc == 0, out
    raw = json.loads(next(line for line in out.splitlines() if line.startswith("{")))
    installed: dict[str, str] = {canonicalize_name(k): v for k, v in raw.items()}
    installed.pop("apo-morl")
    pins = read()
    assert {n: v for n, v in installed.items() if pins.get(n) != v} == {}, "installed but not at the pinned version"
    assert set(pins) - set(installed) <= UNINSTALLED, sorted(set(pins) - set(installed) - UNINSTALLED)


def test_embedded_default_archive(engine: ce.Engine, image: str) -> None:
    probe = (
        "import importlib.resources as r; p = r.files('policy_store') / 'default_archive' / 'manifest.json'; "
        "print('manifest', p.is_file())"
    )
    rc, out = ce.run_once(engine, ["python", "-c", probe])
    assert rc == 0 and "manifest True" in out, (
        f"no embedded archive (policy_store/default_archive) in the image:\n{out}"
    )


def test_simulation_runs(engine: ce.Engine, image: str) -> None:
    rc, out = ce.run_once(engine, ["apo-morl", "sim", "run", "--episodes", "1", "--seed", "1000"], timeout=600)
    assert rc == 0, out
    assert "misrouted 0" in out


def test_offscreen_render_with_egl(engine: ce.Engine, image: str) -> None:
    rc, out = ce.run_once(engine, ["apo-morl", "sim", "render", "--out", "/tmp/cell.png"], timeout=300)
    assert rc == 0, out
    assert "MUJOCO_GL=egl" in out


def test_bench_latency(engine: ce.Engine, image: str) -> None:
    """`apo-morl bench latency` starts its own service in the container; ONNX Runtime and the numpy floor (onnx)."""
    cmd = ["apo-morl", "bench", "latency", "--duration", "4", "--warmup", "2", "--json", "/tmp/bench.json"]
    rc, out = ce.run_once(engine, cmd, timeout=600)
    assert rc == 0, out
    rows = ("inference, ONNX Runtime", "inference, numpy forward", "tick lateness", "switch, REST", "switch, OPC UA")
    for row in rows:
        line = next((ln for ln in out.splitlines() if ln.startswith(row)), "")
        assert re.search(r"\s\d+\s+\d+\.\d+", line), f"no numbers for {row!r}:\n{out}"
    assert "REST errors 0" in out, out


# ----------------------------------------------------------------------------- service


def _weights_in(doc: Any, want: list[float]) -> bool:
    """Whether some list or mapping of six numbers in the JSON document equals `want`."""
    if isinstance(doc, dict):
        vals = list(doc.values())
        children = vals
    elif isinstance(doc, list):
        vals = doc
        children = doc
    else:
        return False
    nums = [v for v in vals if isinstance(v, int | float) and not isinstance(v, bool)]
    if len(vals) == len(want) == len(nums) and all(
        math.isclose(a, b, abs_tol=1e-6) for a, b in zip(nums, want, strict=True)
    ):
        return True
    return any(_weights_in(c, want) for c in children)


async def _opcua_read(url: str) -> dict[str, Any]:
    """Anonymous read on the None endpoint (dev mode): server state and one variable of our namespace."""
    from asyncua import Client, ua

    async with Client(url=url, timeout=10) as client:
        state = await client.get_node(ua.ObjectIds.Server_ServerStatus_State).read_value()
        ns = await client.get_namespace_index(NAMESPACE)
        queue = [(client.nodes.objects, 0)]
        while queue:
            node, depth = queue.pop(0)
            for child in await node.get_children():
                if child.nodeid.NamespaceIndex != ns:
                    continue
                if await child.read_node_class() == ua.NodeClass.Variable:
                    name = (await child.read_browse_name()).Name
                    return {"state": state, "ns": ns, "name": name, "value": await child.read_value()}
                if depth < 4:
                    queue.append((child, depth + 1))
        return {"state": state, "ns": ns, "name": None, "value": None}


@contextlib.contextmanager
def serving(
    engine: ce.Engine, image: str, data_dir: Path, env: dict[str, str] | None = None, volumes: Sequence[str] = ()
) -> Iterator[tuple[ce.Container, str, str]]:
    """`apo-morl serve` in dev mode (None OPC UA endpoint) with the test's own keys, until /readyz is 200.

    data_dir is bind-mounted at the image's data volume; yields (container, REST base URL, OPC UA URL).
    """
    import httpx

    data_dir.mkdir(parents=True, exist_ok=True)
    if os.geteuid() == 0:
        os.chown(data_dir, 10001, 10001)  # the image's service user
    else:
        data_dir.chmod(0o777)
    http_port, opcua_port = _free_port(), _free_port()
    full_env = {
        "APO_DEV": "true",
        "APO_HTTP_HOST": "127.0.0.1",
        "APO_HTTP_PORT": str(http_port),
        "APO_OPCUA_HOST": "127.0.0.1",
        "APO_OPCUA_PORT": str(opcua_port),
        "APO_STOP_PORT": str(_free_port()),  # the image's 8002 would clash between containers on the host network
        **{f"APO_API_KEY_{role.upper()}": key for role, key in KEYS.items()},
        **(env or {}),
    }
    base = f"http://127.0.0.1:{http_port}"
    with ce.Container(engine, image, env=full_env, volumes=[f"{data_dir}:/var/lib/apo-morl", *volumes]) as ctr:
        deadline = time.monotonic() + READY_TIMEOUT
        last = "no answer"
        while True:
            if (rc := ctr.exit_code()) is not None:
                pytest.fail(f"apo-morl serve exited with {rc} before /readyz:\n{ce._tail(ctr.logs(), 80)}")
            try:
                r = httpx.get(f"{base}/readyz", timeout=2)
                if r.status_code == 200:
                    break
                last = f"{r.status_code} {r.text[:200]}"
            except httpx.TransportError as exc:
                last = repr(exc)
            if time.monotonic() > deadline:
                pytest.fail(f"/readyz not 200 after {READY_TIMEOUT:.0f} s ({last}):\n{ce._tail(ctr.logs(), 80)}")
            time.sleep(1)
        yield ctr, base, f"opc.tcp://127.0.0.1:{opcua_port}/apo-morl/"
    assert ctr.exit_code() is not None, "the container still runs after stop"


@pytest.fixture
def service(engine: ce.Engine, image: str, tmp_path: Path) -> Iterator[tuple[ce.Container, str, str]]:
    with serving(engine, image, tmp_path / "data") as running:
        yield running
    # The server certificate and the audit database live in the data volume.
    assert any((tmp_path / "data").iterdir()), "nothing written to the data volume /var/lib/apo-morl"


def test_service_in_container(service: tuple[ce.Container, str, str]) -> None:
    import httpx

    ctr, base, opcua_url = service
    auth = {"Authorization": f"Bearer {KEYS['operator']}"}
    assert httpx.get(f"{base}/healthz", timeout=5).status_code == 200

    raw = [3.0, 1.0, 1.0, 2.0, 1.0, 2.0]
    want = [w / sum(raw) for w in raw]
    r = httpx.put(f"{base}/api/v1/priorities", json={"weights": raw}, headers=auth, timeout=10)
    assert r.status_code == 200, r.text
    r = httpx.put(f"{base}/api/v1/priorities", json={"weights": raw}, timeout=10)
    assert r.status_code in (401, 403), f"PUT without a key: {r.status_code}"

    status = httpx.get(f"{base}/api/v1/status", headers=auth, timeout=10)
    assert status.status_code == 200, status.text
    assert _weights_in(status.json(), want), f"status does not show the weights {want}: {status.text[:2000]}"

    # The operator page's cell view: MuJoCo on EGL (llvmpipe) in the render process, as a JPEG over REST.
    # The first frame waits for that process to import MuJoCo and make its context at SCHED_IDLE.
    viewer = {"Authorization": f"Bearer {KEYS['viewer']}"}
    deadline = time.monotonic() + 120
    while (cell := httpx.get(f"{base}/api/v1/cell.jpg", headers=viewer, timeout=30)).status_code == 503:
        assert time.monotonic() < deadline, f"no cell view: {cell.text}\n{ce._tail(ctr.logs(), 40)}"
    assert cell.status_code == 200, cell.text
    assert cell.headers["content-type"] == "image/jpeg" and cell.content[:3] == b"\xff\xd8\xff", cell.headers

    metrics = httpx.get(f"{base}/metrics", timeout=10).text
    for name in ("apo_ticks_total", "apo_tick_lateness_seconds_bucket", "apo_switches_total", "apo_fallback_active"):
        assert name in metrics, f"{name} missing from /metrics"

    read = asyncio.run(_opcua_read(opcua_url))
    assert read["state"] == 0, read  # ServerState.Running
    assert read["name"] is not None, f"no variable in namespace {NAMESPACE}: {read}"
    assert ctr.exit_code() is None, ce._tail(ctr.logs())


def test_refuses_to_start_without_secrets(engine: ce.Engine, image: str) -> None:
    """Outside dev mode, placeholder keys and no OPC UA users must stop the service at start."""
    env = {f"APO_API_KEY_{role.upper()}": "CHANGE_ME" for role in KEYS}
    env |= {"APO_HTTP_HOST": "127.0.0.1", "APO_HTTP_PORT": str(_free_port()), "APO_OPCUA_PORT": str(_free_port())}
    rc, out = ce.run_once(engine, ["apo-morl", "serve"], env=env, timeout=120)
    assert rc != 0, out
    assert "placeholder" in out.lower() or "refusing" in out.lower(), out
