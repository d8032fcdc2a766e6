"""The scripted controller: fixed settings, no training, one point."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from sim_client.scripted import ScriptedPolicy
from training.evaluate import Deployment
from training.interface import Trained, TrainRequest


def deploy_rule() -> Callable[[NDArray[np.float64]], Deployment]:
    """The same controller at every preference."""
    policy = ScriptedPolicy()

    def deploy(w: NDArray[np.float64]) -> Deployment:
        return Deployment(policy, "scripted", weight_blind=True)

    return deploy


def train(req: TrainRequest) -> Trained:
    return Trained(deploy_rule(), 0, 0.0, [], {"note": "fixed settings, nothing learned"})
