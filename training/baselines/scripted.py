"""The scripted controller: fixed settings, no training, one point."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from sim_client.scripted import ScriptedPolicy
from training.evaluate import Deployment
from training.interface import Trained, TrainRequest


def train(req: TrainRequest) -> Trained:
    policy = ScriptedPolicy()

    def deploy(w: NDArray[np.float64]) -> Deployment:
        return Deployment(policy, "scripted", weight_blind=True)

    return Trained(deploy, 0, 0.0, [], {"note": "fixed settings, nothing learned"})
