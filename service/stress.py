"""`apo-morl bench stress`: hostile and busy clients against a real service, phase by phase.

Starts the service (`--dev`, on loopback) and runs, one after the other:

1. `rest`: 200 concurrent REST clients (75 % status, 20 % metrics, 5 % priority PUTs; no wrong
   keys: the login throttle would lock every client on loopback out, which is its job). The
   PUTs alternate the entry of the archive's largest policy file (its heaviest network) and
   one of another file, and each later phase starts on the heaviest, so the in-loop
   inference figure is the slowest network's;
2. `opcua_sessions`: 50 OPC UA clients opening a session, reading, closing, over and over;
3. `opcua_killed`: 20 processes that subscribe and are then SIGKILLed, leaving their sessions;
4. `bodies`: unauthenticated 50 MB JSON bodies and oversized archive uploads, back to back.

During every phase an e-stop prober sends an e-stop on the stop port (service/stop_port.py),
lets the control core run it, and resets and restarts the cell over REST, over and over;
every fourth time it sends the e-stop over REST instead (`POST /api/v1/control/estop`), so
both figures show. Its latency is from the moment the client sent the request to the start
of the first core tick that ran it (both CLOCK_MONOTONIC on this machine), matched after
the phase from the service's halt samples (by halt count, or by version for REST). The
loop's own figures (lateness, compute, in-loop inference, missed
deadlines) come raw from the service (`/api/v1/loop/samples`), and the resident memory of
every service process (the interface and the control core) from /proc.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import multiprocessing as mp
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from service.bench import NS_URI, free_port, local_service, machine, pick_targets, policy_file_sizes, summarise
from sim_client.layout import OBJECTIVES

OPERATOR = {"Authorization": "Bearer dev-operator"}
VIEWER = {"Authorization": "Bearer dev-viewer"}
ADMIN = {"Authorization": "Bearer dev-admin"}
REST_EVERY = 4  # every fourth probe e-stop goes over REST
APPLIED_WAIT = 0.25  # s between an e-stop's answer and the reset: it runs at the next tick (50 ms)


@dataclass
class Phase:
    name: str
    seconds: float
    requests: int = 0
    errors: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
    estop_s: list[float] = field(default_factory=list)  # stop port, from the client's send
    estop_core_s: list[float] = field(default_factory=list)  # stop port, from the service taking the request
    estop_rest_s: list[float] = field(default_factory=list)  # REST route, from the client's send
    estop_rest_core_s: list[float] = field(default_factory=list)
    entry: str = ""  # the entry active when the phase started
    start_tick: int = 0
    end_tick: int = 0
    notes: list[str] = field(default_factory=list)

    def count(self, status: int | str) -> None:
        self.requests += 1
        self.statuses[str(status)] = self.statuses.get(str(status), 0) + 1


def rss_mb(pid: int) -> dict[str, float]:
    """Resident memory of `pid` and every descendant (the control core, the renderer), in MB."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        with contextlib.suppress(OSError, IndexError, ValueError):
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(d.name))
    out: dict[str, float] = {}
    todo = [pid]
    while todo:
        p = todo.pop()
        todo += children.get(p, [])
        with contextlib.suppress(OSError):
            status = Path(f"/proc/{p}/status").read_text()
            name = next(line.split()[1] for line in status.splitlines() if line.startswith("Name:"))
            kb = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:"))
            out[f"{name}:{p}"] = kb / 1024
    return out


async def _status(c: httpx.AsyncClient, url: str) -> dict[str, Any]:
    r = await c.get(f"{url}/api/v1/status", headers=VIEWER, timeout=30)
    return dict(r.json())


def _probe(url: str, stop_url: str, seconds: float, out: Any) -> None:
    """E-stop, reset, start; again for `seconds`. In a process of its own, so that the load's own
    client tasks do not delay the probe's requests. The halt samples are fetched once at the end
    (waiting for each over REST would take most of the phase under REST load)."""
    sent: list[tuple[str, int, float]] = []  # (route, halt count or version, sent)
    notes: list[str] = []
    rnd = random.Random(0)
    until = time.monotonic() + seconds
    with httpx.Client(timeout=30) as c:
        k = 0
        while time.monotonic() < until - 1.0:
            rest = k % REST_EVERY == REST_EVERY - 1
            k += 1
            t = time.monotonic()
            if rest:
                r = c.post(f"{url}/api/v1/control/estop", headers=OPERATOR)
                ident = r.json().get("version") if r.status_code == 200 else None
            else:
                r = c.post(f"{stop_url}/estop", headers=OPERATOR)
                ident = r.json().get("halt") if r.status_code == 200 else None
            if ident is None:
                notes.append(f"{'REST' if rest else 'stop port'} e-stop answered {r.status_code}: {r.text[:200]}")
            else:
                sent.append(("rest" if rest else "stop", int(ident), t))
            time.sleep(APPLIED_WAIT)
            c.post(f"{url}/api/v1/control/reset", headers=OPERATOR)
            c.post(f"{url}/api/v1/control/start", headers=OPERATOR)
            time.sleep(0.1 + rnd.random() * 0.3)
        time.sleep(0.5)
        halts = c.get(f"{url}/api/v1/loop/samples", headers=VIEWER, params={"since_tick": 1 << 40}).json()["halts"]
    by_halt = {h["halt"]: h for h in halts if h.get("interface") == "stop"}
    by_version = {h["version"]: h for h in halts if h.get("interface") != "stop"}
    result: dict[str, list[float]] = {"stop": [], "stop_core": [], "rest": [], "rest_core": []}
    for route, ident, t in sent:
        hit = (by_halt if route == "stop" else by_version).get(ident)
        if hit is None:
            notes.append(f"{route} e-stop {ident} not seen applied")
            continue
        result[route].append(hit["applied"] - t)
        result[f"{route}_core"].append(hit["latency_s"])
    out.put((result, notes))


async def estop_prober(url: str, stop_url: str, until: float, phase: Phase) -> None:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_probe, args=(url, stop_url, until - asyncio.get_running_loop().time(), q))
    proc.start()
    result, notes = await asyncio.to_thread(q.get)
    await asyncio.to_thread(proc.join)
    phase.estop_s += result["stop"]
    phase.estop_core_s += result["stop_core"]
    phase.estop_rest_s += result["rest"]
    phase.estop_rest_core_s += result["rest_core"]
    phase.notes += notes


async def rest_clients(url: str, until: float, phase: Phase, weights: list[list[float]], n: int = 200) -> None:
    limits = httpx.Limits(max_connections=n, max_keepalive_connections=n)
    async with httpx.AsyncClient(timeout=30, limits=limits) as c:

        async def one(i: int) -> None:
            rnd = random.Random(i)
            loop = asyncio.get_running_loop()
            while loop.time() < until:
                x = rnd.random()
                try:
                    if x < 0.05:
                        r = await c.put(f"{url}/api/v1/priorities", headers=OPERATOR, json={"weights": weights[i % 2]})
                    elif x < 0.30:
                        r = await c.get(f"{url}/metrics")
                    else:
                        r = await c.get(f"{url}/api/v1/status", headers=VIEWER)
                    phase.count(r.status_code)
                except httpx.HTTPError as exc:
                    phase.errors += 1
                    phase.count(type(exc).__name__)

        await asyncio.gather(*(one(i) for i in range(n)))


async def opcua_sessions(endpoint: str, until: float, phase: Phase, n: int = 50) -> None:
    from asyncua import Client

    async def one(i: int) -> None:
        loop = asyncio.get_running_loop()
        while loop.time() < until:
            try:
                async with Client(endpoint, timeout=10) as client:
                    ns = await client.get_namespace_index(NS_URI)
                    ticks = await client.nodes.objects.get_child([f"{ns}:Optimiser", f"{ns}:LoopStats", f"{ns}:Ticks"])
                    await ticks.read_value()
                phase.count("session")
            except Exception as exc:  # a refused or timed-out session is a result here
                phase.errors += 1
                phase.count(type(exc).__name__)

    await asyncio.gather(*(one(i) for i in range(n)))


SUBSCRIBER = """
import asyncio, sys
from asyncua import Client
async def main():
    client = Client(sys.argv[1], timeout=10)
    await client.connect()
    ns = await client.get_namespace_index("urn:apo-morl:sorting-cell")
    opt = await client.nodes.objects.get_child([f"{ns}:Optimiser"])
    nodes = [await opt.get_child([f"{ns}:LoopStats", f"{ns}:Ticks"])]
    nodes.append(await opt.get_child([f"{ns}:KPIs", f"{ns}:Throughput"]))
    class H:
        def datachange_notification(self, node, val, data): pass
    sub = await client.create_subscription(50, H())
    await sub.subscribe_data_change(nodes, sampling_interval=50)
    print("subscribed", flush=True)
    await asyncio.sleep(3600)
asyncio.run(main())
"""


async def opcua_killed(endpoint: str, until: float, phase: Phase, n: int = 20) -> None:
    """Start `n` subscriber processes, SIGKILL each once it has subscribed; their sessions stay behind."""
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", SUBSCRIBER, endpoint], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL
        )
        for _ in range(n)
    ]
    loop = asyncio.get_running_loop()
    for p in procs:
        assert p.stdout is not None
        line = await loop.run_in_executor(None, p.stdout.readline)
        phase.count("subscribed" if line.startswith(b"subscribed") else "failed")
        await asyncio.sleep(0.5)
        p.send_signal(signal.SIGKILL)
        p.wait()
    await asyncio.sleep(max(0.0, until - loop.time()))


async def big_bodies(url: str, until: float, phase: Phase) -> None:
    """Unauthenticated 50 MB JSON bodies and oversized uploads (70 MB), each on a raw socket."""
    host, port = url.removeprefix("http://").split(":")
    chunk = b" " * (1 << 20)

    async def send(head: bytes, size: int) -> str:
        reader, writer = await asyncio.open_connection(host, int(port))
        try:
            writer.write(head)
            sent = 0
            with contextlib.suppress(ConnectionError):
                while sent < size:
                    writer.write(chunk)
                    await writer.drain()
                    sent += len(chunk)
            line = await asyncio.wait_for(reader.readline(), 30)
            return line.split(b" ")[1].decode() if line else "closed"
        except (ConnectionError, TimeoutError, IndexError) as exc:
            return type(exc).__name__
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    body = 50 << 20
    upload = 70 << 20
    loop = asyncio.get_running_loop()
    k = 0
    while loop.time() < until:
        if k % 2 == 0:
            head = (
                f"PUT /api/v1/priorities HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
                f"Content-Length: {body}\r\n\r\n"
            ).encode()
            phase.count(await send(head, body))
        else:
            head = (
                f"POST /api/v1/archive HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer dev-admin\r\n"
                f"Content-Type: multipart/form-data; boundary=x\r\nContent-Length: {upload}\r\n\r\n"
            ).encode()
            phase.count(await send(head, upload))
        k += 1


async def _heaviest_first(c: httpx.AsyncClient, url: str, archive: Path) -> list[list[float]]:
    """The weights of two entries: the largest policy file's and one of another file."""
    entries = (await c.get(f"{url}/api/v1/policies", headers=VIEWER)).json()["entries"]
    return [[e["weights"][o] for o in OBJECTIVES] for e in pick_targets(entries, policy_file_sizes(archive))[:2]]


async def run(seconds: float, archive: Path | None) -> dict[str, Any]:
    from service.app import DEFAULT_ARCHIVE

    targets: list[list[float]] = []
    phases: list[tuple[Phase, Callable[[str, str, float, Phase], Awaitable[None]]]] = [
        (Phase("rest", seconds), lambda u, e, t, p: rest_clients(u, t, p, targets)),
        (Phase("opcua_sessions", seconds), lambda u, e, t, p: opcua_sessions(e, t, p)),
        (Phase("opcua_killed", max(seconds, 25.0)), lambda u, e, t, p: opcua_killed(e, t, p)),
        (Phase("bodies", seconds), lambda u, e, t, p: big_bodies(u, t, p)),
    ]
    stop_port = free_port()
    stop_url = f"http://127.0.0.1:{stop_port}"
    async with local_service(archive, stop_port) as (url, endpoint, pid), httpx.AsyncClient(timeout=30) as c:
        targets += await _heaviest_first(c, url, archive or DEFAULT_ARCHIVE)
        await c.post(f"{url}/api/v1/control/start", headers=OPERATOR)
        await asyncio.sleep(5.0)  # settle
        first = (await _status(c, url))["tick"]
        rss: list[dict[str, float]] = [rss_mb(pid)]
        loop = asyncio.get_running_loop()
        for phase, load in phases:
            r = await c.put(f"{url}/api/v1/priorities", headers=OPERATOR, json={"weights": targets[0]})
            r.raise_for_status()
            phase.entry = r.json()["entry"]
            await asyncio.sleep(0.2)  # the switch lands at the next tick
            phase.start_tick = (await _status(c, url))["tick"]
            until = loop.time() + phase.seconds
            t0 = time.monotonic()
            await asyncio.gather(load(url, endpoint, until, phase), estop_prober(url, stop_url, until, phase))
            phase.notes.append(f"ran {time.monotonic() - t0:.1f} s")
            phase.end_tick = (await _status(c, url))["tick"]
            rss.append(rss_mb(pid))
            print(f"{phase.name}: {phase.requests} requests, {len(phase.estop_s)} e-stops", file=sys.stderr)
        samples = (await c.get(f"{url}/api/v1/loop/samples", headers=VIEWER, params={"since_tick": first})).json()
        status = await _status(c, url)
    return report(phases, samples, status, rss)


def _slice(samples: dict[str, Any], key: str, lo: int, hi: int) -> list[float]:
    first = samples["first_tick"]
    values: list[float] = samples[key]
    return values[max(0, lo - first) : max(0, hi - first + 1)]


def report(
    phases: list[tuple[Phase, Any]], samples: dict[str, Any], status: dict[str, Any], rss: list[dict[str, float]]
) -> dict[str, Any]:
    decided = np.asarray(samples["decided"], dtype=bool)
    inference = np.asarray(samples["inference_s"])[decided]
    out: dict[str, Any] = {
        "machine": machine(),
        "load_average_at_end": list(os.getloadavg()),  # what else the machine was doing
        "core": status.get("core", {}),
        "counts": samples["counts"],
        "lateness_ms": summarise(np.asarray(samples["lateness_s"])),
        "compute_ms": summarise(np.asarray(samples["compute_s"])),
        "inference_ms": summarise(inference),
        # The core's warm-up pass before each deciding tick's deadline: off the critical path.
        "warm_ms": summarise(np.asarray([w for w in samples.get("warm_s", []) if w > 0])),
        "rss_mb": [
            {"after": p, "total": round(sum(r.values()), 1), "processes": r}
            for p, r in zip(["start"] + [ph.name for ph, _ in phases], rss, strict=True)
        ],
        "phases": [],
    }
    all_estops: list[float] = []
    for ph, _ in phases:
        lat = _slice(samples, "lateness_s", ph.start_tick, ph.end_tick)
        dec = _slice(samples, "decided", ph.start_tick, ph.end_tick)
        inf = [v for v, d in zip(_slice(samples, "inference_s", ph.start_tick, ph.end_tick), dec, strict=True) if d]
        all_estops += ph.estop_s
        out["phases"].append(
            {
                "name": ph.name,
                "entry": ph.entry,
                "seconds": ph.seconds,
                "ticks": [ph.start_tick, ph.end_tick],
                "requests": ph.requests,
                "statuses": ph.statuses,
                "errors": ph.errors,
                "lateness_ms": summarise(np.asarray(lat)),
                "inference_ms": summarise(np.asarray(inf)),
                "estop_ms": summarise(np.asarray(ph.estop_s)),
                "estop_from_received_ms": summarise(np.asarray(ph.estop_core_s)),
                "estops": len(ph.estop_s),
                "estop_rest_ms": summarise(np.asarray(ph.estop_rest_s)),
                "estop_rest_from_received_ms": summarise(np.asarray(ph.estop_rest_core_s)),
                "estops_rest": len(ph.estop_rest_s),
                "notes": ph.notes,
            }
        )
    out["estop_ms"] = summarise(np.asarray(all_estops))
    return out


def format_table(r: dict[str, Any]) -> str:
    lines = [
        f"control core: {r['core']}",
        f"ticks {r['counts'].get('ticks')}, missed deadlines {r['counts'].get('missed')}, "
        f"late (> 1 ms) {r['counts'].get('late')}, dropped reports {r['counts'].get('dropped_reports')}",
        f"in-loop inference p50 / p99 {r['inference_ms'].get('p50', 0):.3f} / "
        f"{r['inference_ms'].get('p99', 0):.3f} ms; "
        f"warm-up pass before the deadline p50 / p99 {r.get('warm_ms', {}).get('p50', 0):.3f} / "
        f"{r.get('warm_ms', {}).get('p99', 0):.3f} ms",
        "",
        "| phase | requests | lateness p99 ms | max ms | in-loop inference p99 ms (entry at start) | stop-port e-stops "
        "| e-stop p50 / p99 / max ms, from sent | p99 from received "
        "| REST e-stops | REST p50 / p99 / max ms, from sent |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for p in r["phases"]:
        e, lat, inf, rst = p["estop_ms"], p["lateness_ms"], p["inference_ms"], p["estop_rest_ms"]
        lines.append(
            f"| {p['name']} | {p['requests']} | {lat.get('p99', 0):.3f} | {lat.get('max', 0):.3f} | "
            f"{inf.get('p99', 0):.3f} ({p.get('entry') or '-'}) | {p['estops']} | "
            f"{e.get('p50', 0):.1f} / {e.get('p99', 0):.1f} / {e.get('max', 0):.1f} | "
            f"{p['estop_from_received_ms'].get('p99', 0):.1f} | {p['estops_rest']} | "
            f"{rst.get('p50', 0):.1f} / {rst.get('p99', 0):.1f} / {rst.get('max', 0):.1f} |"
        )
    lines.append("")
    lines.append("RSS of all service processes, MB: " + ", ".join(f"{x['after']} {x['total']}" for x in r["rss_mb"]))
    return "\n".join(lines)


def main(seconds: float, archive: Path | None, json_path: Path | None) -> dict[str, Any]:
    result = asyncio.run(run(seconds, archive))
    print(format_table(result))
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result, indent=2) + "\n")
    return result
