"""Where to render the cell view: a 20 Hz loop of the cell beside an 8 fps renderer, in a thread or a process.

    python -m tests.ui.render_priority none thread-0 thread-10 thread-idle process-10 process-idle

Each mode runs 20 s and prints tick compute and lateness percentiles and the ticks
that overran the 50 ms period. docs/operator-page.md quotes three interleaved rounds.
"""

from __future__ import annotations

import io
import multiprocessing as mp
import os
import sys
import threading
import time
from typing import Any

import numpy as np

import sim_client  # noqa: F401 - sets MUJOCO_GL before MuJoCo is imported

PERIOD, FPS, SECONDS = 0.05, 8.0, 20.0


def _lower(priority: str) -> None:
    tid = threading.get_native_id()
    if priority == "idle":
        os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
    else:
        os.setpriority(os.PRIO_PROCESS, tid, int(priority))


def _render(stop: Any, priority: str) -> None:
    import copy

    import mujoco
    from PIL import Image

    from sim_client.cell import Cell
    from sim_client.render import CellRenderer

    _lower(priority)
    cell = Cell()
    cell.reset(0, np.full(6, 1 / 6))
    model = copy.deepcopy(cell.model)
    model.vis.quality.offsamples = 0
    r = CellRenderer(model, 640, 480)
    r.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    r.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    data = mujoco.MjData(model)
    data.qpos[:] = cell.data.qpos
    while not stop.is_set():
        due = time.monotonic() + 1 / FPS
        mujoco.mj_forward(model, data)
        Image.fromarray(r.render(data)).save(io.BytesIO(), format="JPEG", quality=80)
        stop.wait(max(0.0, due - time.monotonic()))


def _control() -> str:
    from sim_client.cell import Cell
    from sim_client.scripted import scripted_action

    cell = Cell()
    cell.reset(0, np.full(6, 1 / 6))
    action = scripted_action()
    compute, late = [], []
    t0 = deadline = time.monotonic()
    while time.monotonic() - t0 < SECONDS:
        start = time.monotonic()
        late.append(max(0.0, start - deadline))
        cell.step(action)
        compute.append(time.monotonic() - start)
        deadline += PERIOD
        time.sleep(max(0.0, deadline - time.monotonic()))
    c, la = np.array(compute) * 1e3, np.array(late) * 1e3
    return (
        f"compute p50 {np.percentile(c, 50):.2f} p99 {np.percentile(c, 99):.2f} max {c.max():.1f} ms | "
        f"lateness p99 {np.percentile(la, 99):.2f} max {la.max():.1f} ms | over the period {(c + la > 50).sum()}"
    )


def run(mode: str) -> str:
    if mode == "none":
        return _control()
    where, priority = mode.split("-")
    if where == "thread":
        stop: Any = threading.Event()
        worker: Any = threading.Thread(target=_render, args=(stop, priority))
    else:
        ctx = mp.get_context("spawn")
        stop = ctx.Event()
        worker = ctx.Process(target=_render, args=(stop, priority))
    worker.start()
    time.sleep(3.0)  # past the GL context and shader set-up
    try:
        return _control()
    finally:
        stop.set()
        worker.join()


if __name__ == "__main__":
    for m in sys.argv[1:] or ["none", "thread-0", "thread-10", "thread-idle", "process-10", "process-idle"]:
        print(f"{m:<14}{run(m)}", flush=True)
