"""Selection episodes, and first-stage training episodes, on several processes.

A default run (200 episodes) spent 666 633 ticks racing candidates against the
archive and 270 759 training, in one process on a 2-core machine. Each selection
episode is fixed by its seed (common random numbers), so the episodes of one
candidate can run anywhere and in any order: a pool of worker processes, each
with its own cell, runs one seed per task and the results come back in seed
order, exactly as one process would have produced them. The first stage's training
episodes (constant set points, no learner update in between) are independent
in the same way, and come back as their decisions' transitions.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.env import SortingCellEnv
from training.episode_store import EpisodeStore, code_digest, key_from, policy_digest

#: ("constant", action) or ("actor", hidden layer sizes, state dict as numpy arrays)
PolicySpec = tuple[Any, ...]
#: (scores, KPI summary, ticks) of one episode
EpisodeResult = tuple[NDArray[np.float64], dict[str, Any], int]

#: (policy, weights, seed) of one selection episode
Job = tuple[PolicySpec, NDArray[np.float64], int]
#: (observation, action, reward, next observation, terminated, truncated) of one decision
Step = tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32], NDArray[np.float32], bool, bool]

#: The worker process's own cell (made by the pool's initializer) and training env (made on first use).
_WORKER: dict[str, Any] = {}


def _init_worker(cell_config: CellConfig) -> None:
    import torch

    torch.set_num_threads(1)
    _WORKER["config"] = cell_config
    _WORKER["cell"] = Cell(cell_config)


@dataclass(frozen=True)
class Rollout:
    """One training episode of a constant action: every decision's transition, and how it ended."""

    steps: list[Step]
    info: dict[str, Any]
    """the last decision's info (final scores and KPIs)"""
    ticks: int
    env_s: float
    """seconds spent in the env's step"""


def rollout_constant(
    env: SortingCellEnv, action: NDArray[np.float32], weights: NDArray[np.float64], seed: int
) -> Rollout:
    """Run one episode holding `action` (the first stage of APO-MORL), as the trainer's own env would."""
    obs, _ = env.reset(seed=seed, options={"weights": weights})
    ticks0 = env.ticks
    steps: list[Step] = []
    env_s = 0.0
    while True:
        t0 = time.perf_counter()
        nxt, reward, terminated, truncated, info = env.step(action)
        env_s += time.perf_counter() - t0
        steps.append((obs, action, reward, nxt, terminated, truncated))
        obs = nxt
        if terminated or truncated:
            return Rollout(steps, info, env.ticks - ticks0, env_s)


def _rollout_task(action: NDArray[np.float32], weights: NDArray[np.float64], seed: int) -> Rollout:
    if "env" not in _WORKER:
        _WORKER["env"] = SortingCellEnv(_WORKER["config"])
    return rollout_constant(_WORKER["env"], action, weights, seed)


def build_policy(spec: PolicySpec) -> Any:
    """The act(obs) policy a spec describes."""
    if spec[0] == "constant":
        from training.apo_morl import ConstantPolicy

        return ConstantPolicy(spec[1])
    import torch

    from training.agent import TorchPolicy
    from training.nets import Actor

    # The new layers' random initialisation, overwritten at once, must not draw from the
    # process's torch generator: in a one-process run that is the learner's, and a
    # selection episode run here would otherwise change its target noise from then on.
    with torch.random.fork_rng(devices=[]):
        actor = Actor(tuple(spec[1]))
    actor.load_state_dict({k: torch.as_tensor(v) for k, v in spec[2].items()})
    return TorchPolicy(actor)


def run_one(spec: PolicySpec, weights: NDArray[np.float64], seed: int, cell: Cell | None = None) -> EpisodeResult:
    """One selection episode (in a worker, on its cell)."""
    from training.evaluate import run_episodes

    cell = cell if cell is not None else _WORKER["cell"]
    ((scores, kpis),) = run_episodes(build_policy(spec), weights, [seed], cell)
    return scores, kpis, cell.steps


class SelectionPool:
    """Runs the selection episodes of one candidate on `workers` processes (1: in this process).

    With a `store`, an episode already run (same policy, weights, seed, cell and episode
    code) is taken from it instead of run again, and every new one is added to it.
    """

    def __init__(self, cell_config: CellConfig, workers: int = 1, store: EpisodeStore | None = None) -> None:
        self.workers = workers
        self._config = cell_config
        self._store = store
        # The cell (its config and MJCF) and the code that runs an episode, as the store's salt.
        self._salt = cell_config.config_hash() + code_digest() if store is not None else ""
        self._cell: Cell | None = None
        self._pool: ProcessPoolExecutor | None = None
        if workers > 1:
            ctx = mp.get_context("spawn")  # torch and MuJoCo are not fork-safe
            self._pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(cell_config,))

    def run(self, spec: PolicySpec, weights: NDArray[np.float64], seeds: Sequence[int]) -> list[EpisodeResult]:
        """One episode per seed, in seed order."""
        return list(self.run_iter(spec, weights, seeds))

    def run_iter(self, spec: PolicySpec, weights: NDArray[np.float64], seeds: Sequence[int]) -> Iterator[EpisodeResult]:
        """One episode per seed, yielded in seed order as each is done (for a progress bar)."""
        yield from self._run_fresh([(spec, weights, s) for s in seeds], stream=True)

    def run_jobs(self, jobs: Sequence[Job]) -> list[EpisodeResult]:
        """Episodes of several (policy, weights, seed) at once, in job order: the workers stay busy."""
        return list(self._run_fresh(jobs, stream=False))

    def _run_fresh(self, jobs: Sequence[Job], stream: bool) -> Iterator[EpisodeResult]:
        """The jobs' results in order: from the store where it has them, else run (and stored)."""
        if self._store is None:
            yield from self._run(jobs, stream)
            return
        # An actor's weights are hashed once per call, not once per seed of the same spec.
        digests: dict[int, Any] = {}
        for spec, _, _ in jobs:
            if id(spec) not in digests:
                digests[id(spec)] = policy_digest(spec, self._salt)
        keys = [key_from(digests[id(spec)], w, s) for spec, w, s in jobs]
        known = [self._store.get(k) for k in keys]
        todo = [j for j, got in zip(jobs, known, strict=True) if got is None]
        ran = self._run(todo, stream)
        for key, got in zip(keys, known, strict=True):
            if got is not None:
                yield got
                continue
            result = next(ran)
            self._store.put(key, result)
            yield result

    def _run(self, jobs: Sequence[Job], stream: bool) -> Iterator[EpisodeResult]:
        # A single episode is not worth a round trip to a worker, unless others run beside it.
        if self._pool is None or (stream and len(jobs) <= 1):
            if self._cell is None:
                self._cell = Cell(self._config)
            for spec, w, s in jobs:
                yield run_one(spec, w, s, self._cell)
            return
        futures = [self._pool.submit(run_one, spec, w, s) for spec, w, s in jobs]
        for f in futures:
            yield f.result()

    def rollouts(
        self, actions: Sequence[NDArray[np.float32]], weights: Sequence[NDArray[np.float64]], seed: int
    ) -> Iterator[Rollout]:
        """Training episodes of constant actions on the workers, yielded in order (needs workers > 1)."""
        if self._pool is None:
            raise RuntimeError("rollouts need worker processes; with one, the trainer runs them on its own env")
        futures = [self._pool.submit(_rollout_task, a, w, seed) for a, w in zip(actions, weights, strict=True)]
        for f in futures:
            yield f.result()

    def close(self) -> None:
        if self._store is not None:
            self._store.close()
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
