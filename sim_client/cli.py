"""`apo-morl sim ...`: run, benchmark and render the simulated cell."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import track
from rich.table import Table

app = typer.Typer(no_args_is_help=True)
console = Console()
if not console.is_terminal:
    console = Console(width=160)  # logs and pipes get the whole table, not an 80-column squeeze


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


@app.command("run")
def run(
    controller: Annotated[str, typer.Option(help="Controller to run: 'scripted'.")] = "scripted",
    episodes: Annotated[int, typer.Option(min=1, help="Number of episodes (seeds S .. S+N-1).")] = 10,
    seed: Annotated[int, typer.Option(help="First episode seed.")] = 1000,
    belt_speed: Annotated[float, typer.Option(min=0.1, max=0.5, help="Belt speed set point, m/s.")] = 0.3,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write per-episode and aggregate KPIs here.")] = None,
) -> None:
    """Run episodes and print the KPI table."""
    from sim_client.cell import Cell
    from sim_client.runner import aggregate, run_episode
    from sim_client.scripted import ScriptedPolicy

    if controller != "scripted":
        raise typer.BadParameter(f"unknown controller {controller!r}; available: scripted", param_hint="--controller")
    cell = Cell()
    policy = ScriptedPolicy(belt_speed)
    results = [run_episode(cell, policy, seed + i) for i in track(range(episodes), description="episodes")]
    agg = aggregate(results)
    table = Table(title=f"{controller} controller, belt {belt_speed} m/s, seeds {seed}..{seed + episodes - 1}")
    for col in (
        "seed",
        "placed",
        "cycle s",
        "parts/h",
        "success %",
        "class. acc %",
        "err mm",
        "err p95 mm",
        "J/placement",
        "collisions",
        "min sep m",
    ):
        table.add_column(col, justify="right")
    for r in results:
        k = r.kpis
        table.add_row(
            str(r.seed),
            f"{k['placed_ok']}/{k['parts']}",
            _fmt(k["cycle_time_s"]),
            _fmt(k["placements_per_hour"], 0),
            _fmt(100 * k["success_rate"], 1),
            _fmt(None if k["classification_accuracy"] is None else 100 * k["classification_accuracy"], 1),
            _fmt(k["placement_error_mm"]),
            _fmt(k["placement_error_p95_mm"]),
            _fmt(k["energy_per_placement_j"], 0),
            str(k["collisions"]),
            _fmt(k["min_separation_m"]),
        )
    table.add_section()
    table.add_row(
        "all",
        f"{agg['placed_ok']}/{agg['parts']}",
        _fmt(agg["cycle_time_s"]),
        _fmt(agg["placements_per_hour"], 0),
        _fmt(100 * agg["success_rate_overall"], 1),
        _fmt(None if agg["classification_accuracy"] is None else 100 * agg["classification_accuracy"], 1),
        _fmt(agg["placement_error_mm"]),
        _fmt(agg["placement_error_p95_mm"]),
        _fmt(agg["energy_per_placement_j"], 0),
        str(agg["collisions"]),
        _fmt(agg["min_separation_m"]),
    )
    console.print(table)
    console.print(
        f"misrouted {agg['misrouted']}, dropped {agg['dropped']}, missed {agg['missed']}, "
        f"belt holds {agg['belt_holds']}; {agg['steps_per_s']:.0f} control steps/s"
    )
    if json_path is not None:
        payload = {
            "controller": controller,
            "belt_speed": belt_speed,
            "episodes": [r.to_dict() for r in results],
            "aggregate": agg,
        }
        json_path.write_text(json.dumps(payload, indent=2))
        console.print(f"wrote {json_path}")


@app.command("sweep")
def sweep_cmd(
    points: Annotated[
        int, typer.Option(min=1, help="Latin-hypercube set points over [-1, 1]^5 (plus the scripted one).")
    ] = 40,
    seeds: Annotated[int, typer.Option(min=1, help="Episodes per set point (seeds S .. S+M-1).")] = 6,
    seed: Annotated[int, typer.Option(help="First episode seed.")] = 90000,
    design_seed: Annotated[int, typer.Option(help="Seed of the Latin hypercube.")] = 0,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes.")] = 2,
    slow_near_people: Annotated[
        bool, typer.Option(help="Each set point drops to the slowest speed while a person is within 1.5 m.")
    ] = False,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write every collision event here.")] = None,
) -> None:
    """Constant set points x seeds with the person on: collisions by kind and by controller phase."""
    from dataclasses import asdict

    from sim_client.sweep import set_points, sweep, tally

    actions = set_points(points, design_seed)
    seed_list = list(range(seed, seed + seeds))
    t0 = time.perf_counter()
    results = sweep(actions, seed_list, workers, slow_near_people=slow_near_people)
    wall = time.perf_counter() - t0
    events = [c for r in results for c in r.collisions]
    bad = {(r.point, r.seed) for r in results if r.collisions}
    mode = " (slow near people)" if slow_near_people else ""
    console.print(
        f"{len(actions)} set points{mode} x {len(seed_list)} seeds ({seed}..{seed_list[-1]}), "
        f"design seed {design_seed}: {len(events)} collisions in {len(bad)} of {len(results)} episodes, "
        f"{sum(r.placed for r in results)} parts placed, {wall:.0f} s"
    )
    counts = tally(results)
    table = Table(title="collisions by kind and phase")
    for col in ("kind @ phase", "events"):
        table.add_column(col, justify="right")
    for key, n in counts["kind_phase"].most_common():
        table.add_row(key, str(n))
    console.print(table)
    detail = Table(title="each collision (reproduce: point's action, seed)")
    for col in ("point", "seed", "t s", "kind", "phase", "phases before", "tcp z m", "action"):
        detail.add_column(col)
    for c in events:
        detail.add_row(
            str(c.point),
            str(c.seed),
            f"{c.t:.2f}",
            c.kind,
            c.phase,
            ">".join(c.before),
            f"{c.tcp_z:.3f}",
            "[" + ", ".join(f"{v:+.3f}" for v in c.action) + "]",
        )
    console.print(detail)
    if json_path is not None:
        payload = {
            "points": len(actions),
            "seeds": seed_list,
            "design_seed": design_seed,
            "slow_near_people": slow_near_people,
            "episodes": len(results),
            "collisions": [asdict(c) for c in events],
            "by_kind": dict(counts["kind"]),
            "by_phase": dict(counts["phase"]),
        }
        json_path.write_text(json.dumps(payload, indent=2))
        console.print(f"wrote {json_path}")


@app.command("bench")
def bench(
    episodes: Annotated[int, typer.Option(min=1, help="Scripted episodes to time.")] = 3,
    seed: Annotated[int, typer.Option(help="First episode seed.")] = 2000,
    full_scene_ticks: Annotated[int, typer.Option(min=10, help="Ticks of the all-parts-out scene.")] = 400,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the figures here.")] = None,
) -> None:
    """Control steps per second on one core: whole episodes, and a scene with all 12 parts out."""
    from sim_client.bench import bench_episodes, bench_full_scene

    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    ep = bench_episodes(episodes, seed)
    full = bench_full_scene(full_scene_ticks)
    table = Table(title="sim bench (one core)")
    for col in ("case", "control steps/s", "x real time", "physics us/step", "ms/control step"):
        table.add_column(col, justify="right")
    for name, r in (("scripted episodes", ep), ("12 parts out, 6 on the moving belt", full)):
        table.add_row(
            name,
            f"{r['steps_per_s']:.0f}",
            f"{r['real_time_factor']:.1f}",
            f"{r['physics_us_per_step']:.1f}",
            f"{1000 / r['steps_per_s']:.2f}",
        )
    console.print(table)
    payload = {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "cores_used": 1,
        },
        "episodes": ep,
        "full_scene": full,
        "timestamp": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    if json_path is not None:
        json_path.write_text(json.dumps(payload, indent=2))
        console.print(f"wrote {json_path}")


@app.command("render")
def render(
    out: Annotated[Path, typer.Option(help="PNG file to write.")] = Path("cell.png"),
    seed: Annotated[int, typer.Option(help="Episode seed.")] = 1000,
    time_s: Annotated[float, typer.Option("--time", help="Seconds of scripted operation before the picture.")] = 14.0,
    width: Annotated[int, typer.Option(min=64, max=1920)] = 960,
    height: Annotated[int, typer.Option(min=64, max=1080)] = 720,
) -> None:
    """A picture of the cell from MuJoCo's offscreen renderer (EGL or OSMesa)."""
    from sim_client.cell import Cell
    from sim_client.render import CellRenderer, save_png
    from sim_client.scripted import scripted_action

    cell = Cell()
    cell.reset(seed)
    action = scripted_action()
    for _ in range(round(time_s / cell.cfg.ctrl_dt)):
        cell.step(action)
    renderer = CellRenderer(cell.model, width, height)
    save_png(renderer.render(cell.data), out)
    renderer.close()
    console.print(f"wrote {out} ({width}x{height}, t = {cell.time:.1f} s, MUJOCO_GL={os.environ.get('MUJOCO_GL')})")
