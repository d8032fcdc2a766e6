"""Policy store benchmark: selection, inference, load/validate time and memory on this machine.

Every figure is a distribution over single calls timed with perf_counter_ns
(p50 / p99 / max), after a warm-up, because the control loop cares about the
slow tick, not the mean.
"""

from __future__ import annotations

import gc
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from numpy.typing import NDArray

from policy_store.archive import LoadedArchive
from policy_store.loader import load_archive, reference_observation
from policy_store.machine import cpu_model, cpu_simd
from policy_store.manifest import Layouts, read_manifest
from policy_store.selection import Mode
from policy_store.session import LoadedEntry, create_session, session_settings
from policy_store.store import PolicyStore
from policy_store.synthetic import build_archive, mlp_layers, synthetic_layouts

TARGETS = {"select_p99_us": 50.0, "inference_p99_ms": 0.2}


def _summary(samples_ns: Sequence[int] | NDArray[np.int64], scale: float) -> dict[str, float]:
    a = np.asarray(samples_ns, dtype=np.float64) / scale
    return {
        "n": len(a),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


def _time_calls(fn: Callable[[int], object], n: int, warmup: int) -> NDArray[np.int64]:
    """Call fn(i) n times (after `warmup` untimed calls); nanoseconds per call."""
    for i in range(warmup):
        fn(i)
    out = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(i)
        out[i] = clock() - t0
    return out


def rss_bytes() -> int:
    """Resident set size from /proc/self/statm (Linux); 0 elsewhere."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def bench_select(store: PolicyStore, mode: Mode, calls: int, seed: int = 0) -> dict[str, float]:
    """select() over `calls` random simplex points (1000 distinct, cycled), µs."""
    requests = list(np.random.default_rng(seed).dirichlet(np.ones(6), 1000))
    select = store.select
    ns = _time_calls(lambda i: select(requests[i % 1000], mode), calls, warmup=min(calls, 5000))
    return _summary(ns, 1e3)


def _observations(layouts: Layouts, n: int, seed: int) -> list[NDArray[np.float32]]:
    low = np.asarray(layouts.observation.low)
    high = np.asarray(layouts.observation.high)
    rng = np.random.default_rng(seed)
    return [rng.uniform(low, high).astype(np.float32) for _ in range(n)]


def bench_inference(act: Callable[[NDArray[np.float32]], object], obs: list[NDArray[np.float32]], calls: int) -> dict:
    """One observation per call, ms."""
    k = len(obs)
    ns = _time_calls(lambda i: act(obs[i % k]), calls, warmup=min(calls, 2000))
    return _summary(ns, 1e6)


def bench_switching(entries: Sequence[LoadedEntry], obs: list[NDArray[np.float32]], calls: int) -> dict:
    """Inference with a different entry every call (cold caches: the worst case of a switch), ms."""
    k, m = len(obs), len(entries)
    ns = _time_calls(lambda i: entries[i % m].act(obs[i % k]), calls, warmup=min(calls, 2 * m))
    return _summary(ns, 1e6)


def bench_load(path: Path, layouts: Layouts, repeats: int) -> dict[str, Any]:
    """Full load + validation (checksums, sessions, warm-up of every entry), seconds."""
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        archive = load_archive(path, layouts)
        runs.append(time.perf_counter() - t0)
        del archive
        gc.collect()
    return {"median_s": statistics.median(runs), "runs_s": runs}


def _torch_compare(
    model_path: Path, ort_entry: LoadedEntry, obs: list[NDArray[np.float32]], calls: int
) -> dict[str, Any] | None:
    """The same MLP in torch eager mode (1 thread), if torch is importable and the graph is a plain MLP."""
    try:
        import torch
    except ImportError:
        return None
    layers = mlp_layers(onnx.load(str(model_path)))
    if layers is None:
        return {"skipped": "graph is not a plain Gemm/ReLU/Tanh chain"}
    torch.set_num_threads(1)
    mods: list[torch.nn.Module] = []
    for k, (w, b) in enumerate(layers):
        lin = torch.nn.Linear(w.shape[0], w.shape[1])
        with torch.no_grad():
            lin.weight.copy_(torch.from_numpy(w.T.copy()))
            lin.bias.copy_(torch.from_numpy(b))
        mods += [lin, torch.nn.Tanh() if k == len(layers) - 1 else torch.nn.ReLU()]
    net = torch.nn.Sequential(*mods).eval()
    k_obs = len(obs)

    def act(i: int) -> object:
        with torch.inference_mode():
            return net(torch.from_numpy(obs[i % k_obs]).unsqueeze(0))

    with torch.inference_mode():
        diff = float(np.abs(net(torch.from_numpy(obs[0]).unsqueeze(0)).numpy()[0] - ort_entry.act_raw(obs[0])).max())
    summary = _summary(_time_calls(act, calls, warmup=min(calls, 2000)), 1e6)
    return {"torch": torch.__version__, "threads": 1, "max_abs_diff_vs_ort": diff, **summary}


def run_bench(
    archive: Path | None = None,
    *,
    entries: int = 100,
    files: int = 0,
    hidden: Sequence[int] = (256, 256, 256),
    n_obs: int = 49,
    n_action: int = 10,
    select_calls: int = 100_000,
    infer_calls: int = 20_000,
    loads: int = 5,
    use_torch: bool = True,
    seed: int = 0,
) -> dict[str, Any]:
    """Everything the CLI prints. Builds a synthetic archive in a temp dir unless `archive` is given."""
    with tempfile.TemporaryDirectory(prefix="policy_store_bench_") as tmp:
        if archive is None:
            path = Path(tmp) / "archive"
            t0 = time.perf_counter()
            build_archive(
                path, entries, synthetic_layouts(n_obs, n_action), hidden, seed, share_files=files if files else False
            )
            build_s = time.perf_counter() - t0
        else:
            path, build_s = Path(archive), 0.0
        manifest = read_manifest(path)
        layouts = manifest.layouts
        first_file = path / manifest.entries[0].file

        # ONNX Runtime's process-wide state (environment, allocators, kernels) is paid once;
        # create a throwaway session first so the RSS delta is the archive's own cost.
        warm = create_session(first_file)
        warm.run(None, {warm.get_inputs()[0].name: reference_observation(layouts.observation)[None]})
        del warm
        gc.collect()
        rss0 = rss_bytes()
        store = PolicyStore(layouts)
        active = store.load(path)
        assert isinstance(active, LoadedArchive)  # a store with sessions loads them
        gc.collect()
        rss_mb = (rss_bytes() - rss0) / 2**20

        select = {m: bench_select(store, m, select_calls, seed) for m in ("nearest", "utility")}
        obs = _observations(layouts, 1000, seed)
        entry = active.entry(store.select(np.full(6, 1 / 6)).id)
        inference = bench_inference(entry.act, obs, infer_calls)
        switching = bench_switching(active.entries, obs, max(infer_calls // 4, 1))

        arena_session = create_session(first_file, enable_cpu_mem_arena=True)
        arena_entry = LoadedEntry(active.entries[0].entry, arena_session, layouts.observation.size, None)
        no_arena = bench_inference(active.entries[0].act_raw, obs, infer_calls)
        arena = bench_inference(arena_entry.act_raw, obs, infer_calls)

        torch_res = (
            _torch_compare(path / entry.file, entry, obs, infer_calls) if use_torch else {"skipped": "--no-torch"}
        )
        if torch_res is not None and "p50" in torch_res:
            torch_res["ratio_p50_torch_over_ort"] = torch_res["p50"] / inference["p50"]
            torch_res["ratio_p99_torch_over_ort"] = torch_res["p99"] / inference["p99"]

        load = bench_load(path, layouts, loads)
        distinct = len({e.file for e in manifest.entries})
        hidden_used = list(hidden) if archive is None else manifest.training.get("hidden")

    return {
        "machine": {
            "cpu": cpu_model(),
            "simd": cpu_simd(),
            "logical_cpus": os.cpu_count(),
            "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "python": platform.python_version(),
            "numpy": np.__version__,
            "platform": platform.platform(),
        },
        "settings": {
            "session": session_settings(),
            "selection_mode_default": store.mode,
            "distance_weights": store.distance_weights.tolist(),
            "timer": "time.perf_counter_ns per call, gc enabled",
        },
        "archive": {
            "path": str(archive) if archive is not None else "(synthetic, temporary)",
            "entries": len(manifest.entries),
            "files": distinct,
            "n_obs": layouts.observation.size,
            "n_action": layouts.action.size,
            "hidden": hidden_used,
            "build_s": build_s,
        },
        "select_us": select,
        "inference_ms": inference,
        "inference_switching_ms": switching,
        "arena": {"off_ms": no_arena, "on_ms": arena},
        "load_validate_s": load,
        "rss_mb": rss_mb,
        "torch": torch_res,
        "targets": TARGETS,
        "meets_targets": {
            "select_p99": all(s["p99"] <= TARGETS["select_p99_us"] for s in select.values()),
            "inference_p99": inference["p99"] <= TARGETS["inference_p99_ms"],
        },
        "timestamp": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
