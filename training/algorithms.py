"""Every algorithm behind one interface: train on a tick budget, then deploy a policy per preference."""

from __future__ import annotations

from collections.abc import Callable

from training.interface import Trained, TrainRequest

__all__ = ["ALGORITHMS", "DEPENDS", "PEERS", "TrainRequest", "Trained"]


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
