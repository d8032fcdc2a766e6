"""`apo-morl bench latency`: measure a running service (or one it starts) under load.

What it measures, each as p50 / p95 / p99 / p99.9 / max:

- policy inference: ONNX Runtime as the service calls it, beside torch eager on
  the same weights (when torch is installed) and a plain numpy forward pass, on the
  archive's largest policy file (the heaviest network);
- inference in the loop, per policy file: the switches cycle through entries of
  distinct files, the largest first, so the heaviest network runs in the loop too;
- tick compute and tick lateness, read raw from the service (`/api/v1/loop/samples`);
- switch latency, measured by the service from receiving a request to the first
  tick acting on the new entry, for REST priority changes and OPC UA method calls;
- REST latency under an open-loop load: request i is due at t0 + i/rate and its
  latency counts from that due time, so a slow server cannot slow the load down
  (no coordinated omission);
- resident memory of the service process (`process_resident_memory_bytes`).

OPC UA subscribers run alongside and their notifications are counted.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from numpy.typing import NDArray

from policy_store.machine import cpu_model, cpu_simd
from sim_client.layout import OBJECTIVES

#: What the reference article claims, without a measurement behind it.
ARTICLE_CLAIMS = {"inference": ("< 32 ms", 32.0), "switch": ("< 1 s", 1000.0), "memory": ("< 2 GB", 2048.0)}
QUANTILES = (50.0, 95.0, 99.0, 99.9)
NS_URI = "urn:apo-morl:sorting-cell"


@dataclass
class BenchConfig:
    url: str | None = None
    opcua: str | None = None
    duration: float = 60.0
    warmup: float = 10.0
    rate: float = 20.0
    subscribers: int = 5
    switch_every: float = 1.0
    api_key: str = "dev-operator"
    opcua_user: str | None = None
    opcua_password: str | None = None
    opcua_cert: Path | None = None
    """a directory from `apo-morl certs client` (cert.der, key.pem) that the service trusts."""
    archive: Path | None = None
    inference_calls: int = 20_000


def summarise(values_s: list[float] | NDArray[np.float64]) -> dict[str, float]:
    """Percentiles in milliseconds (and the sample count); NaN marks a tick with nothing to count."""
    v = np.asarray(values_s, dtype=np.float64) * 1000.0
    v = v[~np.isnan(v)]
    if v.size == 0:
        return {"n": 0}
    out = {f"p{q:g}": float(np.percentile(v, q)) for q in QUANTILES}
    return {"n": int(v.size), **out, "max": float(v.max()), "mean": float(v.mean())}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def machine() -> dict[str, Any]:
    import onnxruntime as ort

    return {
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "simd": cpu_simd(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "onnxruntime": ort.__version__,
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


# --- inference ---------------------------------------------------------------------
#: One graph step: (op, input names, output name, attribute values).
Step = tuple[str, list[str], str, dict[str, Any]]
_OPS = ("Gemm", "MatMul", "Add", "Sub", "Mul", "Relu", "Tanh", "Slice", "Shape", "Concat", "Expand")


def _graph_program(path: Path) -> tuple[list[Step], dict[str, Any], str, str]:
    """The graph as straight-line steps over named values, with its constants.

    Policies are small dataflow graphs (the actor adds a set-point branch on the weights
    to a residual on the whole state; a constant set point is Shape, Concat and Expand),
    so the floor runs them step by step; any op outside the few a policy uses is refused
    with its name.
    """
    import onnx
    from onnx import helper, numpy_helper

    g = onnx.load(path).graph
    consts: dict[str, Any] = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    steps: list[Step] = []
    for n in g.node:
        if n.op_type == "Constant":
            consts[n.output[0]] = numpy_helper.to_array(n.attribute[0].t)
        elif n.op_type in _OPS:
            steps.append(
                (n.op_type, list(n.input), n.output[0], {a.name: helper.get_attribute_value(a) for a in n.attribute})
            )
        else:
            raise ValueError(f"{path.name}: op {n.op_type} is not one an MLP policy uses ({', '.join(_OPS)})")
    return steps, consts, g.input[0].name, g.output[0].name


def _forward(
    program: tuple[list[Step], dict[str, Any], str, str], lib: Any, convert: Callable[[Any], Any]
) -> Callable[[Any], Any]:
    """Compile the program for an array library (numpy or torch) into (op, inputs, output, operand) steps."""
    steps, consts, x_name, y_name = program
    values0 = {k: convert(v) for k, v in consts.items()}
    plan: list[tuple[str, list[str], str, Any]] = []
    for op, ins, out, attrs in steps:
        if op == "Gemm":  # x @ W(^T) (+ b): fold the transpose once, here
            w = values0[ins[1]].T if attrs.get("transB", 0) else values0[ins[1]]
            plan.append(("MatMul", [ins[0]], out, w))
            if len(ins) > 2 and ins[2]:
                plan.append(("Add", [out, ins[2]], out, None))
        elif op == "Slice":  # constant bounds on non-negative axes
            bounds = [[int(v) for v in consts[i].ravel()] for i in ins[1:3]]
            axes = [int(v) for v in consts[ins[3]].ravel()] if len(ins) > 3 and ins[3] else [0]
            strides = [int(v) for v in consts[ins[4]].ravel()] if len(ins) > 4 and ins[4] else [1] * len(axes)
            if min(axes) < 0:
                raise ValueError("Slice on a negative axis is not supported by the numpy floor")
            index: list[Any] = [slice(None)] * (max(axes) + 1)
            for ax, lo, hi, st in zip(axes, *bounds, strides, strict=True):
                index[ax] = slice(lo, hi, st)
            plan.append(("Slice", [ins[0]], out, tuple(index)))
        elif op == "Shape":
            plan.append(("Shape", [ins[0]], out, (attrs.get("start", 0), attrs.get("end"))))
        elif op == "Concat":
            plan.append(("Concat", ins, out, int(attrs.get("axis", 0))))
        else:
            plan.append((op, ins, out, None))
    cat = getattr(lib, "concatenate", None) or lib.cat

    def f(x: Any) -> Any:
        v = dict(values0)
        v[x_name] = x
        for op, ins, out, c in plan:
            a = v[ins[0]]
            if op == "MatMul":
                v[out] = a @ (c if c is not None else v[ins[1]])
            elif op == "Slice":
                v[out] = a[c]
            elif op == "Relu":
                v[out] = lib.maximum(a, a * 0)
            elif op == "Tanh":
                v[out] = lib.tanh(a)
            elif op == "Add":
                v[out] = a + v[ins[1]]
            elif op == "Sub":
                v[out] = a - v[ins[1]]
            elif op == "Shape":  # as plain ints: they only feed Concat and Expand
                v[out] = [int(d) for d in tuple(a.shape)[c[0] : c[1]]]
            elif op == "Concat":
                parts = [v[i] for i in ins]
                shaped = any(isinstance(p, list) for p in parts)  # a shape being built
                v[out] = [int(d) for p in parts for d in p] if shaped else cat(parts, c)
            elif op == "Expand":  # ONNX Expand broadcasts both ways
                shape = [int(d) for d in v[ins[1]]]
                v[out] = lib.broadcast_to(a, tuple(lib.broadcast_shapes(tuple(a.shape), tuple(shape))))
            else:
                v[out] = a * v[ins[1]]
        return v[y_name]

    return f


def _numpy_forward(
    program: tuple[list[Step], dict[str, Any], str, str],
) -> Callable[[NDArray[np.float32]], NDArray[np.float32]]:
    return _forward(program, np, np.asarray)


def _time_calls(fn: Callable[[], object], calls: int) -> list[float]:
    for _ in range(min(500, calls)):
        fn()
    out = []
    perf = time.perf_counter
    for _ in range(calls):
        t0 = perf()
        fn()
        out.append(perf() - t0)
    return out


def inference_bench(archive: Path, calls: int) -> dict[str, Any]:
    """The heaviest entry's action through ORT (as the service calls it), torch eager and numpy."""
    from policy_store import PolicyStore
    from sim_client.config import CellConfig
    from sim_client.layout import OBSERVATION, layouts_dict

    store = PolicyStore(layouts_dict(), expected_config_hash=CellConfig().config_hash())
    loaded = store.load(archive)
    # The largest file is the slowest network (a constant set point is a few Shape/Expand nodes).
    entry = max(loaded.entries, key=lambda e: (loaded.path / e.entry.file).stat().st_size)
    rng = np.random.default_rng(0)
    obs = rng.uniform(OBSERVATION.low, OBSERVATION.high).astype(np.float32)
    result: dict[str, Any] = {
        "entry": entry.id,
        "file": entry.entry.file,
        "file_bytes": (loaded.path / entry.entry.file).stat().st_size,
        "calls": calls,
        "onnxruntime": summarise(_time_calls(lambda: entry.act(obs), calls)),
    }
    path = loaded.path / entry.entry.file
    x = obs[None, :]
    try:
        program = _graph_program(path)
    except ValueError as exc:
        result["numpy"] = {"skipped": str(exc)}
        return result
    f = _numpy_forward(program)
    result["numpy"] = summarise(_time_calls(lambda: f(x), calls))
    try:
        import torch
    except ImportError:
        result["torch_eager"] = {"skipped": "torch is not installed (the runtime image has none)"}
        return result
    torch.set_num_threads(1)
    tfwd = _forward(program, torch, lambda c: torch.tensor(np.array(c, dtype=np.float32)))
    tx = torch.as_tensor(x)

    def tf() -> None:
        with torch.inference_mode():
            tfwd(tx)

    result["torch_eager"] = summarise(_time_calls(tf, calls // 4))
    return result


# --- a local service -----------------------------------------------------------------
@contextlib.asynccontextmanager
async def local_service(archive: Path | None, stop_port: int = 0) -> AsyncIterator[tuple[str, str, int]]:
    """A `--dev` service on loopback: (REST URL, OPC UA endpoint, pid); with a stop port if `stop_port`."""
    http_port, opcua_port = free_port(), free_port()
    with tempfile.TemporaryDirectory(prefix="apo-bench-") as tmp:
        cmd = [
            sys.executable,
            "-m",
            "apo_morl",
            "serve",
            "--dev",
            "--http-port",
            str(http_port),
            "--opcua-port",
            str(opcua_port),
            "--data-dir",
            tmp,
        ]
        if archive is not None:
            cmd += ["--archive", str(archive)]
        if stop_port:
            cmd += ["--stop-port", str(stop_port)]
        env = {
            **{k: v for k, v in os.environ.items() if not k.startswith("APO_")},
            "APO_HTTP_HOST": "127.0.0.1",
            "APO_OPCUA_HOST": "127.0.0.1",
            "APO_LOG_LEVEL": "WARNING",
        }
        log = Path(tmp) / "service.log"
        with log.open("wb") as fh:
            proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env)
        url = f"http://127.0.0.1:{http_port}"
        try:
            async with httpx.AsyncClient() as c:
                for _ in range(600):
                    if proc.poll() is not None:
                        raise RuntimeError(f"the service exited with {proc.returncode}:\n{log.read_text()}")
                    with contextlib.suppress(httpx.HTTPError):
                        if (await c.get(f"{url}/readyz", timeout=2)).status_code == 200:
                            break
                    await asyncio.sleep(0.2)
                else:
                    raise RuntimeError("the service did not become ready in 120 s")
            yield url, f"opc.tcp://127.0.0.1:{opcua_port}/apo-morl/", proc.pid
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()


# --- the load ------------------------------------------------------------------------
@dataclass
class Load:
    """Everything the concurrent tasks record."""

    rest: list[float] = field(default_factory=list)
    rest_errors: int = 0
    rest_switch_requests: int = 0
    opcua_switch_requests: int = 0
    notifications: list[int] = field(default_factory=list)
    rss_bytes: list[float] = field(default_factory=list)
    ticks: list[tuple[float, float, float]] = field(default_factory=list)  # compute, lateness, inference
    tick_ids: list[int] = field(default_factory=list)  # the tick number of each row of `ticks`
    switches: list[tuple[str, float]] = field(default_factory=list)
    switched_to: list[tuple[int, str]] = field(default_factory=list)  # (first tick on it, entry)
    first_entry: str = ""  # active when the measurement started
    files: dict[str, str] = field(default_factory=dict)  # entry -> its policy file
    warm: list[float] = field(default_factory=list)  # the core's warm-up pass before deciding ticks


async def _open_loop(client: httpx.AsyncClient, rate: float, until: float, load: Load, record: bool) -> None:
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    pending: set[asyncio.Task[None]] = set()

    async def one(due: float) -> None:
        try:
            r = await client.get("/api/v1/status")
            ok = r.status_code == 200
        except httpx.HTTPError:
            ok = False
        if record:
            if ok:
                load.rest.append(loop.time() - due)
            else:
                load.rest_errors += 1

    i = 0
    while True:
        due = t0 + i / rate
        if due >= until:
            break
        await asyncio.sleep(max(0.0, due - loop.time()))
        task = asyncio.create_task(one(due))
        pending.add(task)
        task.add_done_callback(pending.discard)
        i += 1
    if pending:
        await asyncio.wait(pending, timeout=10)


async def _rest_switcher(
    client: httpx.AsyncClient, targets: list[list[float]], every: float, until: float, load: Load
) -> None:
    loop = asyncio.get_running_loop()
    k = 0
    while loop.time() + every < until:
        await asyncio.sleep(every)
        r = await client.put("/api/v1/priorities", json={"weights": targets[k % 2]})
        r.raise_for_status()
        load.rest_switch_requests += 1
        k += 1


@contextlib.asynccontextmanager
async def _opcua_client(cfg: BenchConfig, endpoint: str, tmp: Path) -> AsyncIterator[Any]:
    from asyncua import Client

    client = Client(endpoint, timeout=10)
    if cfg.opcua_user:
        from asyncua.crypto import cert_gen
        from cryptography.x509.oid import ExtendedKeyUsageOID

        key, cert = tmp / "bench_key.pem", tmp / "bench_cert.der"
        uri = "urn:apo-morl:latency-bench"
        if cfg.opcua_cert is not None:  # outside --dev the service needs a certificate it trusts
            from service.opcua_security import cert_info

            key, cert = cfg.opcua_cert / "key.pem", cfg.opcua_cert / "cert.der"
            uri = cert_info(cert, "trusted").uri
        elif not cert.exists():
            await cert_gen.setup_self_signed_certificate(
                key, cert, uri, socket.gethostname(), [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": uri}
            )
        client.application_uri = uri
        await client.set_security_string(f"Basic256Sha256,SignAndEncrypt,{cert},{key}")
        client.set_user(cfg.opcua_user)
        client.set_password(cfg.opcua_password or "")
    async with client:
        yield client


async def _opcua_switcher(
    cfg: BenchConfig, endpoint: str, tmp: Path, targets: list[list[float]], until: float, load: Load
) -> None:
    async with _opcua_client(cfg, endpoint, tmp) as c:
        ns = await c.get_namespace_index(NS_URI)
        pri = await c.nodes.objects.get_child([f"{ns}:Optimiser", f"{ns}:Priorities"])
        loop = asyncio.get_running_loop()
        await asyncio.sleep(cfg.switch_every / 2)  # interleave with the REST switches
        k = 0
        while loop.time() + cfg.switch_every < until:
            await asyncio.sleep(cfg.switch_every)
            await pri.call_method(f"{ns}:SetPriorities", targets[k % 2])
            load.opcua_switch_requests += 1
            k += 1


async def _subscriber(cfg: BenchConfig, endpoint: str, tmp: Path, until: float, load: Load, index: int) -> None:
    counter = [0]

    class Handler:
        def datachange_notification(self, node: Any, val: Any, data: Any) -> None:
            counter[0] += 1

    async with _opcua_client(cfg, endpoint, tmp) as c:
        ns = await c.get_namespace_index(NS_URI)
        opt = await c.nodes.objects.get_child([f"{ns}:Optimiser"])
        nodes = [
            await opt.get_child([f"{ns}:LoopStats", f"{ns}:Ticks"]),
            await opt.get_child([f"{ns}:ActivePolicy", f"{ns}:Id"]),
            await opt.get_child([f"{ns}:KPIs", f"{ns}:Throughput"]),
        ]
        sub = await c.create_subscription(50, Handler())
        await sub.subscribe_data_change(nodes, sampling_interval=50)
        await asyncio.sleep(max(0.0, until - asyncio.get_running_loop().time()))
        await sub.delete()
    load.notifications.append(counter[0])


async def _collector(client: httpx.AsyncClient, start_tick: int, until: float, load: Load) -> int:
    """Polls raw tick samples every 10 s (small responses, so the poll itself costs the loop little)."""
    loop = asyncio.get_running_loop()
    last = start_tick
    while True:
        done = loop.time() >= until
        if not done:
            await asyncio.sleep(min(10.0, max(0.0, until - loop.time())))
        r = (await client.get("/api/v1/loop/samples", params={"since_tick": last})).json()
        n = len(r["compute_s"])
        # Inference only on the ticks the policy decided; the others held its action.
        load.ticks += [
            (c, late, inf if dec else float("nan"))
            for c, late, inf, dec in zip(r["compute_s"], r["lateness_s"], r["inference_s"], r["decided"], strict=True)
        ]
        load.tick_ids += range(r["first_tick"], r["first_tick"] + n)
        load.warm += [w for w in r.get("warm_s", []) if w > 0]
        load.switches += [(s["interface"], s["latency_s"]) for s in r["switches"]]
        load.switched_to += [(s["tick"], s["entry"]) for s in r["switches"] if "entry" in s]
        last = r["first_tick"] + n - 1 if n else last
        with contextlib.suppress(httpx.HTTPError, ValueError):
            text = (await client.get("/metrics")).text
            for line in text.splitlines():
                if line.startswith("process_resident_memory_bytes "):
                    load.rss_bytes.append(float(line.split()[1]))
        if done or loop.time() >= until:
            return last


def policy_file_sizes(archive: Path) -> dict[str, int]:
    """Bytes of each ONNX file of an archive directory, keyed as the manifest names files."""
    return {p.relative_to(archive).as_posix(): p.stat().st_size for p in archive.rglob("*.onnx")}


def pick_targets(entries: list[dict[str, Any]], sizes: dict[str, int]) -> list[dict[str, Any]]:
    """Four entries, of distinct policy files where the archive has them, the largest file first.

    REST alternates the first two and OPC UA the other two, so the heaviest network runs
    in the loop. (Every fourth entry, as before, were all one constant set point.)
    """
    if len(entries) < 4:
        raise RuntimeError("the archive needs at least 4 entries for the switch benchmark")
    by_file: dict[str, dict[str, Any]] = {}
    for e in entries:
        by_file.setdefault(e["file"], e)
    ranked = sorted(by_file.values(), key=lambda e: -sizes.get(e["file"], 0))  # stable: archive order on ties
    rest = [e for e in entries if e not in ranked]
    return (ranked + rest)[:4]


async def _targets(client: httpx.AsyncClient, load: Load, sizes: dict[str, int]) -> list[list[float]]:
    entries = (await client.get("/api/v1/policies")).json()["entries"]
    load.files = {e["id"]: e["file"] for e in entries}
    return [[e["weights"][o] for o in OBJECTIVES] for e in pick_targets(entries, sizes)]


def inference_by_file(load: Load) -> dict[str, NDArray[np.float64]]:
    """In-loop inference (ms, deciding ticks) split by the policy file of the entry that ran each tick."""
    ticks = np.asarray(load.ticks, dtype=np.float64).reshape(-1, 3)
    ids = np.asarray(load.tick_ids, dtype=np.int64)
    switched = sorted(load.switched_to)
    starts = np.asarray([t for t, _ in switched], dtype=np.int64)
    names = [load.first_entry] + [e for _, e in switched]
    active = np.searchsorted(starts, ids, side="right")  # index into names: 0 before the first switch
    out: dict[str, list[float]] = {}
    for k, inf in zip(active, ticks[:, 2], strict=True):
        if not np.isnan(inf):
            out.setdefault(load.files.get(names[k], names[k]), []).append(inf)
    return {f: np.asarray(v) for f, v in sorted(out.items())}


async def run_load(
    cfg: BenchConfig, url: str, endpoint: str, sizes: dict[str, int] | None = None
) -> tuple[Load, dict[str, Any], dict[str, Any]]:
    headers = {"Authorization": f"Bearer {cfg.api_key}"}
    load = Load()
    limits = httpx.Limits(max_connections=64, max_keepalive_connections=64)
    with tempfile.TemporaryDirectory(prefix="apo-bench-pki-") as tmp_s:
        tmp = Path(tmp_s)
        async with httpx.AsyncClient(base_url=url, headers=headers, timeout=10, limits=limits) as client:
            targets = await _targets(client, load, sizes or {})
            loop = asyncio.get_running_loop()
            # Warm-up: the same load, not recorded.
            await _open_loop(client, cfg.rate, loop.time() + cfg.warmup, load, record=False)
            before = (await client.get("/api/v1/loop/samples", params={"since_tick": 10**12})).json()["counts"]
            start_tick = int(before["ticks"])
            load.first_entry = (await client.get("/api/v1/status")).json()["active"]["entry"]
            until = loop.time() + cfg.duration
            tasks = [
                _open_loop(client, cfg.rate, until, load, record=True),
                _rest_switcher(client, targets[:2], cfg.switch_every, until, load),
                _opcua_switcher(cfg, endpoint, tmp, targets[2:], until, load),
                *(_subscriber(cfg, endpoint, tmp, until, load, i) for i in range(cfg.subscribers)),
                _collector(client, start_tick, until, load),
            ]
            *_, last_tick = await asyncio.gather(*tasks)
            await asyncio.sleep(0.5)  # the last switch's first tick
            await _collector(client, int(last_tick or start_tick), loop.time(), load)
            after = (await client.get("/api/v1/loop/samples", params={"since_tick": 10**12})).json()["counts"]
    return load, before, after


def report(
    cfg: BenchConfig,
    load: Load,
    before: dict[str, Any],
    after: dict[str, Any],
    inference: dict[str, Any] | None,
    info: dict[str, Any],
) -> dict[str, Any]:
    ticks = np.asarray(load.ticks, dtype=np.float64).reshape(-1, 3)
    delta = {k: after[k] - before[k] for k in ("ticks", "late", "missed", "fallbacks", "switches", "rejected")}
    expected_notifications = cfg.duration / 0.05
    return {
        "machine": info,
        "settings": {
            "duration_s": cfg.duration,
            "warmup_s": cfg.warmup,
            "rest_rate_per_s": cfg.rate,
            "opcua_subscribers": cfg.subscribers,
            "switch_every_s": cfg.switch_every,
            "url": cfg.url or "local (started by the benchmark)",
        },
        "inference_ms": inference,
        "tick_compute_ms": summarise(ticks[:, 0]),
        "tick_lateness_ms": summarise(ticks[:, 1]),
        "tick_inference_ms": summarise(ticks[:, 2]),
        "tick_inference_by_file_ms": {f: summarise(v) for f, v in inference_by_file(load).items()},
        "tick_warm_ms": summarise(load.warm),
        "switch_rest_ms": summarise([v for i, v in load.switches if i == "rest"]),
        "switch_opcua_ms": summarise([v for i, v in load.switches if i == "opcua"]),
        "rest_request_ms": summarise(load.rest),
        "rest_errors": load.rest_errors,
        "switch_requests": {"rest": load.rest_switch_requests, "opcua": load.opcua_switch_requests},
        "counters": delta,
        "opcua_notifications_per_subscriber": load.notifications,
        "opcua_tick_updates_expected": expected_notifications,
        "rss_mb": {
            "max": max(load.rss_bytes) / 2**20 if load.rss_bytes else None,
            "last": load.rss_bytes[-1] / 2**20 if load.rss_bytes else None,
        },
    }


def format_table(r: dict[str, Any]) -> str:
    rows: list[tuple[str, dict[str, Any], str]] = []
    inf = r.get("inference_ms") or {}
    for key, label in (
        ("onnxruntime", "inference, ONNX Runtime"),
        ("torch_eager", "inference, torch eager"),
        ("numpy", "inference, numpy forward"),
    ):
        if key in inf:
            rows.append((label, inf[key], ARTICLE_CLAIMS["inference"][0] if key == "onnxruntime" else ""))
    if r.get("tick_inference_ms"):
        rows.append(("inference, in the loop (decisions)", r["tick_inference_ms"], ""))
    for file, s in (r.get("tick_inference_by_file_ms") or {}).items():
        rows.append((f"  in the loop, {file}", s, ""))
    if r.get("tick_warm_ms"):
        rows.append(("warm-up pass before the deadline", r["tick_warm_ms"], ""))
    rows += [
        ("tick compute", r["tick_compute_ms"], ""),
        ("tick lateness", r["tick_lateness_ms"], ""),
        ("switch, REST", r["switch_rest_ms"], ARTICLE_CLAIMS["switch"][0]),
        ("switch, OPC UA", r["switch_opcua_ms"], ARTICLE_CLAIMS["switch"][0]),
        (f"REST request ({r['settings']['rest_rate_per_s']:g}/s open loop)", r["rest_request_ms"], ""),
    ]
    head = f"{'ms':<38}{'n':>8}{'p50':>9}{'p95':>9}{'p99':>9}{'p99.9':>9}{'max':>9}   article"
    lines = [head, "-" * len(head)]
    for label, s, claim in rows:
        if "skipped" in s or s.get("n", 0) == 0:
            lines.append(f"{label:<38}{'-':>8}   {s.get('skipped', 'no samples')}")
            continue
        lines.append(
            f"{label:<38}{s['n']:>8}"
            + "".join(f"{s[k]:>9.3f}" for k in ("p50", "p95", "p99", "p99.9", "max"))
            + f"   {claim}"
        )
    c = r["counters"]
    rss = r["rss_mb"]["max"]
    errors = r["rest_errors"]
    lines += [
        "",
        f"ticks {c['ticks']:.0f}, missed deadlines {c['missed']:.0f}, late ticks (>1 ms) {c['late']:.0f}, "
        f"fallbacks {c['fallbacks']:.0f}, switches {c['switches']:.0f}",
        f"resident memory of the interface process max {rss:.0f} MB   (article: {ARTICLE_CLAIMS['memory'][0]})"
        if rss
        else "resident memory: n/a",
        f"OPC UA notifications per subscriber: {r['opcua_notifications_per_subscriber']}, REST errors {errors}",
    ]
    if inf.get("file"):
        lines.append(f"isolated inference: entry {inf['entry']}, {inf['file']} ({inf['file_bytes'] / 1024:.0f} KiB)")
    lines += [
        f"machine: {r['machine']['cpu']}, {r['machine']['cores']} cores, {r['machine']['platform']}",
    ]
    return "\n".join(lines)


async def run(cfg: BenchConfig) -> dict[str, Any]:
    from service.app import DEFAULT_ARCHIVE

    info = machine()
    archive = cfg.archive or (DEFAULT_ARCHIVE if cfg.url is None else None)
    inference = inference_bench(archive, cfg.inference_calls) if archive is not None else None
    # Keyed as the manifest names files (relative to the archive); a remote service's archive is unknown here.
    sizes = policy_file_sizes(archive) if archive else {}
    if cfg.url is None:
        async with local_service(cfg.archive) as (url, endpoint, _pid):
            load, before, after = await run_load(cfg, url, endpoint, sizes)
    else:
        endpoint = cfg.opcua or f"opc.tcp://{httpx.URL(cfg.url).host}:4840/apo-morl/"
        load, before, after = await run_load(cfg, cfg.url, endpoint, sizes)
    return report(cfg, load, before, after, inference, info)


def write_json(result: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
