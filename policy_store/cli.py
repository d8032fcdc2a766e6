"""`apo-morl bench store`: the policy store benchmark (mounted by the main CLI)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(no_args_is_help=True, add_completion=False)
console = Console()
if not console.is_terminal:
    console = Console(width=160)


@app.callback()
def _group() -> None:
    """Benchmarks of the policy store."""  # a callback keeps `store` a subcommand even when it is the only one


def _hidden(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise typer.BadParameter(f"expected comma-separated layer sizes, got {text!r}", param_hint="--hidden") from None
    if not sizes or min(sizes) < 1:
        raise typer.BadParameter("layer sizes must be >= 1", param_hint="--hidden")
    return sizes


def _row(table: Table, case: str, s: dict[str, Any], unit: str, target: float | None = None) -> None:
    ok = "-" if target is None else ("yes" if s["p99"] <= target else "NO")
    table.add_row(
        case, f"{s['n']:,}", f"{s['p50']:.4g}", f"{s['p99']:.4g}", f"{s['max']:.4g}", unit,
        "-" if target is None else f"p99 ≤ {target:g}", ok,
    )  # fmt: skip


@app.command("store")
def store(
    archive: Annotated[Path | None, typer.Option(help="Benchmark this archive instead of a synthetic one.")] = None,
    entries: Annotated[int, typer.Option(min=1, help="Entries of the synthetic archive.")] = 100,
    files: Annotated[int, typer.Option(min=0, help="Distinct ONNX files (0: one per entry).")] = 0,
    hidden: Annotated[str, typer.Option(help="Hidden layer sizes of the synthetic MLP.")] = "256,256,256",
    n_obs: Annotated[int, typer.Option(min=7, help="Observation size of the synthetic layout.")] = 49,
    n_action: Annotated[int, typer.Option(min=1, help="Action size of the synthetic layout.")] = 10,
    select_calls: Annotated[int, typer.Option(min=10, help="Timed select() calls per mode.")] = 100_000,
    infer_calls: Annotated[int, typer.Option(min=10, help="Timed single-observation inferences.")] = 20_000,
    loads: Annotated[int, typer.Option(min=1, help="Load+validate repetitions (median reported).")] = 5,
    use_torch: Annotated[bool, typer.Option("--torch/--no-torch", help="Compare with torch eager.")] = True,
    pin_cpu: Annotated[bool, typer.Option("--pin-cpu/--no-pin-cpu", help="Pin the process to one core.")] = False,
    seed: Annotated[int, typer.Option(help="Seed of the synthetic archive and the requests.")] = 0,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the figures here.")] = None,
) -> None:
    """Selection and inference latency, load/validate time and memory of a 100-entry archive."""
    from policy_store.bench import run_bench

    if pin_cpu and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    res = run_bench(
        archive,
        entries=entries,
        files=files,
        hidden=_hidden(hidden),
        n_obs=n_obs,
        n_action=n_action,
        select_calls=select_calls,
        infer_calls=infer_calls,
        loads=loads,
        use_torch=use_torch,
        seed=seed,
    )
    a, t = res["archive"], res["targets"]
    table = Table(
        title=f"policy store bench: {a['entries']} entries, {a['files']} files, MLP {a['n_obs']}-"
        f"{'-'.join(str(h) for h in a['hidden'] or ['?'])}-{a['n_action']}"
    )
    for col, just in (
        ("case", "left"), ("calls", "right"), ("p50", "right"), ("p99", "right"), ("max", "right"),
        ("unit", "left"), ("target", "left"), ("ok", "left"),
    ):  # fmt: skip
        table.add_column(col, justify=just)  # type: ignore[arg-type]
    _row(table, "select(), nearest", res["select_us"]["nearest"], "µs", t["select_p99_us"])
    _row(table, "select(), utility", res["select_us"]["utility"], "µs", t["select_p99_us"])
    _row(table, "inference, one entry (ORT)", res["inference_ms"], "ms", t["inference_p99_ms"])
    _row(table, "inference, entry changes every call", res["inference_switching_ms"], "ms")
    _row(table, "inference, arena off (default)", res["arena"]["off_ms"], "ms")
    _row(table, "inference, arena on", res["arena"]["on_ms"], "ms")
    tr = res["torch"]
    if tr is not None and "p50" in tr:
        _row(table, f"inference, torch {tr['torch']} eager", tr, "ms")
    console.print(table)
    load = res["load_validate_s"]
    console.print(
        f"load + validate: median {load['median_s']:.3f} s over {len(load['runs_s'])} loads; "
        f"resident memory of the loaded archive: {res['rss_mb']:.1f} MB"
    )
    if tr is not None and "p50" in tr:
        console.print(
            f"torch/ORT: p50 x{tr['ratio_p50_torch_over_ort']:.1f}, p99 x{tr['ratio_p99_torch_over_ort']:.1f} "
            f"(max |torch - ORT| = {tr['max_abs_diff_vs_ort']:.1e})"
        )
    elif tr is not None:
        console.print(f"torch comparison skipped: {tr['skipped']}")
    else:
        console.print("torch comparison skipped: torch is not importable")
    m, s = res["machine"], res["settings"]["session"]
    console.print(
        f"machine: {m['cpu']}, {m['logical_cpus']} logical CPUs, affinity {m['affinity']}, Python {m['python']}; "
        f"ORT {s['onnxruntime']} {s['providers'][0]}, intra/inter threads {s['intra_op_num_threads']}/"
        f"{s['inter_op_num_threads']}, {s['execution_mode']}, spinning off, arena "
        f"{'on' if s['enable_cpu_mem_arena'] else 'off'}, {s['graph_optimization_level']}"
    )
    if json_path is not None:
        json_path.write_text(json.dumps(res, indent=2))
        console.print(f"wrote {json_path}")


if __name__ == "__main__":
    app()
