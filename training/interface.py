"""What every algorithm and the evaluation share: the request, the trained result, the deployment.

In its own module so that the registry (`training.algorithms`), the baselines
and the evaluation import it, and not each other.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from sim_client.config import CellConfig


class Policy(Protocol):
    """The contract shared by torch policies, ONNX policies and the baselines."""

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]: ...


class Deployment(NamedTuple):
    """What an algorithm runs for a requested preference vector."""

    policy: Policy
    label: str
    obs_weights: NDArray[np.float64] | None = None  # weights written into the observation (default: requested)
    # The policy's action ignores the weights in its observation (a fixed action).
    weight_blind: bool = False


@dataclass
class TrainRequest:
    algorithm: str
    seed: int
    ticks: int
    out_dir: Path
    progress: bool = False
    cell_config: CellConfig = field(default_factory=CellConfig)
    episodes: int | None = None  # APO-MORL only: an episode cap instead of a tick budget
    #: APO-MORL only: config fields set for this run (experiments such as more updates per decision).
    overrides: dict[str, Any] = field(default_factory=dict)
    #: APO-MORL only: processes for the archive's selection episodes (the results do not
    #: depend on it). A comparison runs its trainings in parallel and keeps 1.
    workers: int = 1

    #: Tick budgets up to this are smoke runs: every code path, at a fraction of the cost.
    SMOKE_TICKS = 5_000

    @property
    def is_smoke(self) -> bool:
        return self.episodes is None and self.ticks <= self.SMOKE_TICKS


@dataclass
class Trained:
    """A trained algorithm: how it deploys, what it cost, how it converged."""

    deploy: Callable[[NDArray[np.float64]], Deployment]
    ticks: int
    wall_s: float
    hv_curve: list[dict[str, float]]
    info: dict[str, Any] = field(default_factory=dict)
    n_policies: int = 1
    #: Episode ticks spent choosing what to deploy (the archive's racing, a final
    #: re-evaluation), on the selection seeds; not part of the training budget.
    selection_ticks: int = 0


def run_constants(run: Mapping[str, Any]) -> dict[int, NDArray[np.float32]]:
    """run.json's `constants`: snapshot id -> the exact float32 set point the race and the
    certification ran (an actor's snapshot holds it only to within 0.001 of a bound).
    Runs older than the field have none."""
    return {int(k): np.asarray(v, dtype=np.float32) for k, v in (run.get("constants") or {}).items()}
