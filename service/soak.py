"""`apo-morl bench soak`: a long run of clients that connect, subscribe and drop.

Starts the service (`--dev`, on loopback), starts the cell, and for `minutes` keeps up:

- 10 REST clients polling status and metrics, each every 0.2 s;
- 10 OPC UA clients, each opening a session, subscribing to loop and KPI nodes for
  2–8 s and closing it, over and over;
- every 30 s, 2 subscriber processes that are SIGKILLed once subscribed (their
  sessions stay behind until the server's session timeout reaps them).

Every 30 s it records the resident memory of every service process (/proc) and pulls
the loop's raw samples since the last pull, so the whole run's lateness, in-loop
inference and missed deadlines are covered, not only the last 20 minutes the service
keeps. The memory bar is on the total over all service processes, and its growth over
the last 20 minutes (last sample against the one 20 minutes before the end).
"""

from __future__ import annotations

import asyncio
import json
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from tqdm import tqdm

from service.bench import NS_URI, local_service, machine, summarise
from service.stress import OPERATOR, SUBSCRIBER, VIEWER, rss_mb

SAMPLE_EVERY_S = 30.0


async def _rest(c: httpx.AsyncClient, url: str, until: float, counts: dict[str, int]) -> None:
    loop = asyncio.get_running_loop()
    rnd = random.Random()
    while loop.time() < until:
        try:
            if rnd.random() < 0.3:
                r = await c.get(f"{url}/metrics")
            else:
                r = await c.get(f"{url}/api/v1/status", headers=VIEWER)
            counts[f"rest {r.status_code}"] = counts.get(f"rest {r.status_code}", 0) + 1
        except httpx.HTTPError as exc:
            counts[type(exc).__name__] = counts.get(type(exc).__name__, 0) + 1
        await asyncio.sleep(0.2)


async def _subscriber(endpoint: str, until: float, counts: dict[str, int], seed: int) -> None:
    from asyncua import Client, ua

    class Handler:
        def datachange_notification(self, node: Any, val: Any, data: Any) -> None:
            pass

    loop = asyncio.get_running_loop()
    rnd = random.Random(seed)
    while loop.time() < until:
        try:
            async with Client(endpoint, timeout=10) as client:
                ns = await client.get_namespace_index(NS_URI)
                opt = await client.nodes.objects.get_child([f"{ns}:Optimiser"])
                nodes = [
                    await opt.get_child([f"{ns}:LoopStats", f"{ns}:Ticks"]),
                    await opt.get_child([f"{ns}:KPIs", f"{ns}:Throughput"]),
                ]
                sub = await client.create_subscription(100, Handler())
                await sub.subscribe_data_change(nodes, sampling_interval=ua.Double(100))
                await asyncio.sleep(2 + 6 * rnd.random())
                await sub.delete()
            counts["opcua session"] = counts.get("opcua session", 0) + 1
        except Exception as exc:  # a refused or timed-out session is a result here
            counts[type(exc).__name__] = counts.get(type(exc).__name__, 0) + 1


async def _killed(endpoint: str, counts: dict[str, int], n: int = 2) -> None:
    loop = asyncio.get_running_loop()
    for _ in range(n):
        p = subprocess.Popen(
            [sys.executable, "-c", SUBSCRIBER, endpoint], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL
        )
        assert p.stdout is not None
        line = await loop.run_in_executor(None, p.stdout.readline)
        counts["killed subscriber" if line.startswith(b"subscribed") else "subscriber failed"] = (
            counts.get("killed subscriber" if line.startswith(b"subscribed") else "subscriber failed", 0) + 1
        )
        p.send_signal(signal.SIGKILL)
        await loop.run_in_executor(None, p.wait)


async def run(minutes: float, archive: Path | None) -> dict[str, Any]:
    counts: dict[str, int] = {}
    rss: list[dict[str, Any]] = []
    lateness: list[float] = []
    inference: list[float] = []
    async with local_service(archive) as (url, endpoint, pid), httpx.AsyncClient(timeout=30) as c:
        await c.post(f"{url}/api/v1/control/start", headers=OPERATOR)
        await asyncio.sleep(5.0)  # settle
        never = {"since_tick": 1 << 40}  # no tick samples, only the counts
        start_counts = (await c.get(f"{url}/api/v1/loop/samples", headers=VIEWER, params=never)).json()["counts"]
        last_tick = (await c.get(f"{url}/api/v1/status", headers=VIEWER)).json()["tick"]
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        until = t0 + minutes * 60
        load = [asyncio.ensure_future(_rest(c, url, until, counts)) for _ in range(10)]
        load += [asyncio.ensure_future(_subscriber(endpoint, until, counts, i)) for i in range(10)]
        with tqdm(total=round(minutes * 60), unit="s", desc="soak", file=sys.stderr) as bar:
            while loop.time() < until:
                await asyncio.sleep(min(SAMPLE_EVERY_S, max(0.0, until - loop.time())))
                await _killed(endpoint, counts)
                s = (await c.get(f"{url}/api/v1/loop/samples", headers=VIEWER, params={"since_tick": last_tick})).json()
                decided = np.asarray(s["decided"], dtype=bool)
                lateness += list(s["lateness_s"])
                inference += list(np.asarray(s["inference_s"])[decided]) if decided.size else []
                last_tick = max(last_tick, s["first_tick"] + len(s["lateness_s"]) - 1)
                r = rss_mb(pid)
                rss.append({"t_s": round(loop.time() - t0, 1), "total": round(sum(r.values()), 1), "processes": r})
                bar.update(round(loop.time() - t0) - bar.n)
                bar.set_postfix(rss_mb=rss[-1]["total"], missed=s["counts"].get("missed", 0) - start_counts["missed"])
        await asyncio.gather(*load)
        end = (await c.get(f"{url}/api/v1/loop/samples", headers=VIEWER, params=never)).json()
        status = (await c.get(f"{url}/api/v1/status", headers=VIEWER)).json()
    return report(minutes, counts, rss, lateness, inference, start_counts, end["counts"], status)


def report(
    minutes: float,
    counts: dict[str, int],
    rss: list[dict[str, Any]],
    lateness: list[float],
    inference: list[float],
    before: dict[str, int],
    after: dict[str, int],
    status: dict[str, Any],
) -> dict[str, Any]:
    end_t = rss[-1]["t_s"]
    ref = min(rss, key=lambda x: abs(x["t_s"] - (end_t - 20 * 60)))
    return {
        "machine": machine(),
        "minutes": minutes,
        "core": status.get("core", {}),
        "requests": counts,
        "counts": {k: after.get(k, 0) - before.get(k, 0) for k in after},
        "lateness_ms": summarise(np.asarray(lateness)),
        "inference_ms": summarise(np.asarray(inference)),
        "rss_mb": {
            "max_total": max(x["total"] for x in rss),
            "last_total": rss[-1]["total"],
            "growth_last_20_min_pct": round(100 * (rss[-1]["total"] / ref["total"] - 1), 2),
            "growth_from_t_s": ref["t_s"],
            "samples": rss,
        },
    }


def format_table(r: dict[str, Any]) -> str:
    m = r["rss_mb"]
    last = m["samples"][-1]["processes"]
    return "\n".join(
        [
            f"soak {r['minutes']:g} min, control core: {r['core']}",
            f"ticks {r['counts'].get('ticks')}, missed deadlines {r['counts'].get('missed')}, "
            f"late (> 1 ms) {r['counts'].get('late')}, dropped reports {r['counts'].get('dropped_reports')}",
            f"lateness p99 {r['lateness_ms'].get('p99', 0):.3f} ms (max {r['lateness_ms'].get('max', 0):.3f}), "
            f"in-loop inference p50 {r['inference_ms'].get('p50', 0):.3f} "
            f"/ p99 {r['inference_ms'].get('p99', 0):.3f} ms",
            f"RSS of all service processes: max {m['max_total']} MB, last {m['last_total']} MB, "
            f"growth over the last 20 min {m['growth_last_20_min_pct']} % (from t = {m['growth_from_t_s']} s)",
            "last sample per process, MB: " + ", ".join(f"{k} {v:.1f}" for k, v in last.items()),
            "requests: " + ", ".join(f"{k} {v}" for k, v in sorted(r["requests"].items())),
        ]
    )


def main(minutes: float, archive: Path | None, json_path: Path | None) -> dict[str, Any]:
    started = time.monotonic()
    result = asyncio.run(run(minutes, archive))
    result["wall_s"] = round(time.monotonic() - started, 1)
    print(format_table(result))
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result, indent=2) + "\n")
    return result
