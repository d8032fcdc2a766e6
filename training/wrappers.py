"""Action repeat: the learner decides every k control ticks; the cell still runs at 20 Hz.

Every algorithm that learns from the environment gets the same wrapper and the
same k, and its budget is counted in 20 Hz ticks, so budgets stay comparable.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray


class ActionRepeat(gym.Wrapper[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]):
    """Repeat each action k ticks and sum the vector rewards."""

    def __init__(self, env: gym.Env[NDArray[np.float32], NDArray[np.float32]], k: int) -> None:
        super().__init__(env)
        if k < 1:
            raise ValueError("action repeat must be >= 1")
        self.k = k
        self.ticks = 0

    def step(self, action: NDArray[np.float32]) -> tuple[NDArray[np.float32], Any, bool, bool, dict[str, Any]]:
        total: Any = None
        obs, terminated, truncated = None, False, False
        info: dict[str, Any] = {}
        for _ in range(self.k):
            obs, reward, terminated, truncated, info = self.env.step(action)
            self.ticks += 1
            total = reward if total is None else total + reward
            if terminated or truncated:
                break
        assert obs is not None
        return obs, total, terminated, truncated, info
