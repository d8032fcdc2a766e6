"""Selection episodes on several processes: the archive's racing is most of a run's ticks.

A default run (200 episodes) spent 666 633 ticks racing candidates against the
archive and 270 759 training, in one process on a 2-core machine. Each selection
episode is fixed by its seed (common random numbers), so the episodes of one
candidate can run anywhere and in any order: a pool of worker processes, each
with its own cell, runs one seed per task and the results come back in seed
order, exactly as one process would have produced them.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim_client.cell import Cell
from sim_client.config import CellConfig

#: ("constant", action) or ("actor", hidden layer sizes, state dict as numpy arrays)
PolicySpec = tuple[Any, ...]
#: (scores, KPI summary, ticks) of one episode
EpisodeResult = tuple[NDArray[np.float64], dict[str, Any], int]

#: The worker process's own cell, made once by the pool's initializer.
_WORKER: dict[str, Cell] = {}


def _init_worker(cell_config: CellConfig) -> None:
    import torch

    torch.set_num_threads(1)
    _WORKER["cell"] = Cell(cell_config)


def build_policy(spec: PolicySpec) -> Any:
    """The act(obs) policy a spec describes."""
    if spec[0] == "constant":
        from training.apo_morl import ConstantPolicy

        return ConstantPolicy(spec[1])
    import torch

    from training.agent import TorchPolicy
    from training.nets import Actor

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
    """Runs the selection episodes of one candidate on `workers` processes (1: in this process)."""

    def __init__(self, cell_config: CellConfig, workers: int = 1) -> None:
        self.workers = workers
        self._config = cell_config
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
        if self._pool is None or len(seeds) <= 1:
            # A single seed is not worth a round trip to a worker.
            if self._cell is None:
                self._cell = Cell(self._config)
            for s in seeds:
                yield run_one(spec, weights, s, self._cell)
            return
        futures = [self._pool.submit(run_one, spec, weights, s) for s in seeds]
        for f in futures:
            yield f.result()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
