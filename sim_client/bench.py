"""Throughput of the simulated cell: control steps per second."""

from __future__ import annotations

import math
import time
from typing import Any

import mujoco
import numpy as np

from sim_client import specs
from sim_client.cell import Cell
from sim_client.runner import run_episode
from sim_client.scripted import ScriptedPolicy, scripted_action


def _physics_us(cell: Cell) -> float:
    d = cell.data
    t = d.timer[int(mujoco.mjtTimer.mjTIMER_STEP)]
    return 1e6 * t.duration / t.number if t.number else math.nan


def _reset_timers(cell: Cell) -> None:
    for t in cell.data.timer:
        t.duration = 0.0
        t.number = 0


def bench_episodes(episodes: int, seed: int) -> dict[str, Any]:
    """Whole scripted episodes: every part arrives, is picked and placed."""
    cell = Cell()
    policy = ScriptedPolicy()
    run_episode(cell, policy, seed - 1)  # warm-up
    steps, wall, phys = 0, 0.0, []
    for i in range(episodes):
        cell.reset(seed + i)
        _reset_timers(cell)
        r = run_episode(cell, policy, seed + i)
        steps += r.steps
        wall += r.wall_s
        phys.append(_physics_us(cell))
    sps = steps / wall
    return {
        "steps": steps,
        "wall_s": wall,
        "steps_per_s": sps,
        "real_time_factor": sps * cell.cfg.ctrl_dt,
        "physics_us_per_step": float(np.mean(phys)),
        "substeps": cell.n_sub,
    }


def bench_full_scene(ticks: int = 400) -> dict[str, Any]:
    """All 12 parts out at once: six riding the moving belt, six resting on the tables."""
    cell = Cell()
    cell.reset(0)
    action = scripted_action()
    on_belt = 0
    for p in cell.parts:
        cell._spawn_part(p)
        a = cell._obj_qadr[p.index]
        h = p.spec.dims[2] / 2
        if on_belt < 6:
            y = specs.BELT_Y_ENTRY + 0.2 * on_belt
            cell.data.qpos[a : a + 3] = (specs.BELT_X, y, specs.BASE_HEIGHT + h + 0.0005)
            on_belt += 1
        else:
            station = specs.STATIONS[p.index % 4]
            sx, sy = specs.station_slot(station, p.index // 4)
            cell.data.qpos[a : a + 3] = (sx, sy, specs.BASE_HEIGHT + h + 0.0005)
            p.state = "placed"
    cell._queue = []
    mujoco.mj_forward(cell.model, cell.data)
    # The belt keeps running (the controller holds it only for parts it tracks).
    for _ in range(20):
        cell.step(action)
    _reset_timers(cell)
    t0 = time.perf_counter()
    n = 0
    while n < ticks:
        n += 1
        cell.step(action)
        if all(cell.part_pose(p.index)[0][1] > specs.BELT_Y_END for p in cell.parts if p.state == "belt"):
            break
    wall = time.perf_counter() - t0
    sps = n / wall
    return {
        "steps": n,
        "wall_s": wall,
        "steps_per_s": sps,
        "real_time_factor": sps * cell.cfg.ctrl_dt,
        "physics_us_per_step": _physics_us(cell),
        "contacts": int(cell.data.ncon),
        "substeps": cell.n_sub,
    }
