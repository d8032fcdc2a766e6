"""Every algorithm behind one interface: train on a tick budget, then deploy a policy per preference."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim_client.config import CellConfig
from training.evaluate import Deployment


@dataclass
class TrainRequest:
    algorithm: str
    seed: int
    ticks: int
    out_dir: Path
    progress: bool = False
    cell_config: CellConfig = field(default_factory=CellConfig)
    episodes: int | None = None  # APO-MORL only: an episode cap instead of a tick budget


@dataclass
class Trained:
    """A trained algorithm: how it deploys, what it cost, how it converged."""

    deploy: Callable[[NDArray[np.float64]], Deployment]
    ticks: int
    wall_s: float
    hv_curve: list[dict[str, float]]
    info: dict[str, Any] = field(default_factory=dict)
    n_policies: int = 1


def _apo_morl(req: TrainRequest) -> Trained:
    from training.baselines.apo import train

    return train(req)


def _apo_morl_utility(req: TrainRequest) -> Trained:
    from training.baselines.apo import reuse_with_utility

    return reuse_with_utility(req)


def _scripted(req: TrainRequest) -> Trained:
    from training.baselines.scripted import train

    return train(req)


def _sb3(name: str) -> Callable[[TrainRequest], Trained]:
    def run(req: TrainRequest) -> Trained:
        from training.baselines.sb3 import train

        return train(req, name)

    return run


def _pymoo(name: str) -> Callable[[TrainRequest], Trained]:
    def run(req: TrainRequest) -> Trained:
        from training.baselines.evolutionary import train

        return train(req, name)

    return run


def _peer(name: str) -> Callable[[TrainRequest], Trained]:
    def run(req: TrainRequest) -> Trained:
        from training.baselines.peers import train

        return train(req, name)

    return run


ALGORITHMS: dict[str, Callable[[TrainRequest], Trained]] = {
    "apo-morl": _apo_morl,
    "apo-morl-utility": _apo_morl_utility,
    "scripted": _scripted,
    "ppo": _sb3("ppo"),
    "ddpg": _sb3("ddpg"),
    "sac": _sb3("sac"),
    "nsga2": _pymoo("nsga2"),
    "spea2": _pymoo("spea2"),
    "moead": _pymoo("moead"),
    "capql": _peer("capql"),
    "gpi-ls": _peer("gpi-ls"),
}
#: Algorithms that reuse another's finished run (so they run after it).
DEPENDS: dict[str, str] = {"apo-morl-utility": "apo-morl"}
#: The ones that need the optional `peers` extra (morl-baselines).
PEERS = ("capql", "gpi-ls")
