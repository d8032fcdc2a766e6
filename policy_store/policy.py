"""What the edge service runs: anything with `act(obs) -> action`."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray


@runtime_checkable
class Policy(Protocol):
    """One observation (n_obs,) float32 -> one bounded action (n_action,) float32 in [-1, 1]."""

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]: ...
