"""Collision sweep: constant set points across the action box, each on several seeds.

A policy's action is a set point; the controller under it must not collide
whatever constant set point it is given (issue 11: every deployed policy has 0
collisions). This runs a Latin hypercube of constant actions over [-1, 1]^5,
plus the scripted set point, on M seeds with the person and the safety filter
on, and reports every collision with its kind, the controller phase at that
tick and the phases just before it, and the set point and seed that reproduce it
(`apo-morl sim sweep`).
"""

from __future__ import annotations

import multiprocessing as mp
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim_client import layout
from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.control import DeployedPolicy
from sim_client.scripted import scripted_action

#: Phases kept before a collision, for its context (1 s of ticks).
HISTORY_TICKS = 20


@dataclass(frozen=True)
class Collision:
    """One collision event: what, when, in which phase, and how to reproduce it."""

    point: int
    seed: int
    kind: str
    t: float
    phase: str
    before: tuple[str, ...]  # the distinct phases of the second before, oldest first
    tcp_z: float
    action: tuple[float, ...]


@dataclass(frozen=True)
class EpisodeSummary:
    point: int
    seed: int
    placed: int
    collisions: tuple[Collision, ...]


def latin_hypercube(n: int, dims: int, rng: np.random.Generator) -> NDArray[np.float32]:
    """n points in [-1, 1]^dims, one in each of n equal slices of every axis."""
    u = (rng.permuted(np.tile(np.arange(n), (dims, 1)), axis=1).T + rng.random((n, dims))) / n
    return (2.0 * u - 1.0).astype(np.float32)


def set_points(n: int, seed: int = 0) -> NDArray[np.float32]:
    """The scripted set point (row 0), then n Latin-hypercube points over the action box."""
    lhs = latin_hypercube(n, layout.ACTION.size, np.random.default_rng(seed))
    return np.vstack([scripted_action()[None, :], lhs])


#: The person radius (m) inside which a "slow near people" policy drops its speed.
SLOW_RADIUS = 1.5
_PERSON = layout.OBSERVATION.slice("person_radius")
_SPEED = layout.ACTION.names.index("speed")


class _Constant:
    """A constant set point; with `slow_near_people`, the slowest speed while anyone is within 1.5 m.

    The switching variant is the simplest state-dependent policy a learner finds (it
    slows down near the person), and the one whose speed change in mid-move found the
    controller's re-plan under the speed override (seed 505 of tests/sim_client/test_objectives.py).
    """

    def __init__(self, action: NDArray[np.float32], slow_near_people: bool = False) -> None:
        self.action = np.asarray(action, dtype=np.float32)
        self.slow = self.action.copy()
        self.slow[_SPEED] = -1.0
        self.switching = slow_near_people

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        if self.switching and float(obs[_PERSON][0]) < SLOW_RADIUS:
            return self.slow
        return self.action


def run_point(
    cell: Cell, point: int, action: NDArray[np.float32], seed: int, slow_near_people: bool = False
) -> EpisodeSummary:
    """One episode of a set point, with each collision event's phase and context."""
    runner = DeployedPolicy(cell)
    policy = _Constant(action, slow_near_people)
    runner.reset(seed)
    history: list[str] = []
    seen: Counter[str] = Counter()
    found: list[Collision] = []
    while True:
        result = runner.tick(policy).result
        ctl = cell.controller
        phase = ctl.phase if ctl.phase != "stopped" else f"stopped({ctl.stopped_from})"
        history = [*history[-HISTORY_TICKS:], phase]
        kinds = cell.kpi.collision_kinds
        for kind, count in kinds.items():
            for _ in range(count - seen[kind]):
                before = tuple(dict.fromkeys(history[:-1]))
                tcp_z = float(cell.data.site_xpos[cell._tcp][2] - cell._base_z)
                found.append(Collision(point, seed, kind, cell.time, phase, before, tcp_z, tuple(map(float, action))))
            seen[kind] = count
        if result.terminated or result.truncated:
            return EpisodeSummary(point, seed, int(cell.kpi.placed_ok), tuple(found))


_WORKER: dict[str, Cell] = {}


def _init_worker(config: CellConfig) -> None:
    _WORKER["cell"] = Cell(config)


def _task(point: int, action: NDArray[np.float32], seed: int, slow_near_people: bool) -> EpisodeSummary:
    return run_point(_WORKER["cell"], point, action, seed, slow_near_people)


def sweep(
    actions: NDArray[np.float32],
    seeds: Sequence[int],
    workers: int = 1,
    config: CellConfig | None = None,
    slow_near_people: bool = False,
) -> list[EpisodeSummary]:
    """Every set point on every seed, in (point, seed) order."""
    cfg = config or CellConfig()
    jobs = [(i, actions[i], s) for i in range(len(actions)) for s in seeds]
    if workers <= 1:
        cell = Cell(cfg)
        return [run_point(cell, i, a, s, slow_near_people) for i, a, s in jobs]
    ctx = mp.get_context("spawn")  # MuJoCo is not fork-safe
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(cfg,)) as pool:
        futures = [pool.submit(_task, i, a, s, slow_near_people) for i, a, s in jobs]
        return [f.result() for f in futures]


def tally(results: Sequence[EpisodeSummary]) -> dict[str, Counter[str]]:
    """Collision counts by kind, by phase, and by (kind, phase)."""
    events = [c for r in results for c in r.collisions]
    return {
        "kind": Counter(c.kind for c in events),
        "phase": Counter(c.phase for c in events),
        "kind_phase": Counter(f"{c.kind} @ {c.phase}" for c in events),
    }
