"""`SortingCell-v0`: the cell as a multi-objective Gymnasium environment.

It follows MO-Gymnasium's conventions: `step` returns a (6,) float32 reward
vector in layout.OBJECTIVES order and `reward_space` bounds it. One `step` is
one policy decision: the action is held for `CellConfig.decision_ticks` control
ticks (sim_client.control, as everywhere a policy runs) and their rewards are
summed; `ticks` counts the 20 Hz ticks for budgets. Each component
is the change of that objective's running score, so an episode's rewards sum
to its final scores, each in [0, 1]. The preference weights are part of the
observation: set them at reset (`options={"weights": w}`) or mid-episode with
`set_weights`, or let every reset draw them (`random_weights=True`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from sim_client import layout
from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.control import DeployedPolicy


class SortingCellEnv(gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """UR5 sorting cell with a 5-D set-point action and a 6-objective vector reward."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}  # noqa: RUF012 - gymnasium declares it this way

    def __init__(
        self,
        config: CellConfig | None = None,
        render_mode: str | None = None,
        weights: NDArray[np.float64] | None = None,
        random_weights: bool = False,
    ) -> None:
        self.cell = Cell(config)
        self.stack = DeployedPolicy(self.cell)
        self._held = _Held()
        self.ticks = 0
        self.observation_space = spaces.Box(layout.OBSERVATION.low, layout.OBSERVATION.high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(layout.ACTION.size,), dtype=np.float32)
        # Per-step increments of scores that live in [0, 1].
        self.reward_space = spaces.Box(-1.0, 1.0, shape=(layout.N_OBJECTIVES,), dtype=np.float32)
        self.reward_dim = layout.N_OBJECTIVES
        self.render_mode = render_mode
        self.random_weights = random_weights
        self._weights = None if weights is None else np.asarray(weights, dtype=np.float64)
        self._renderer: Any = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        episode_seed = seed if seed is not None else int(self.np_random.integers(2**31 - 1))
        weights = options.get("weights", self._weights)
        if weights is None and self.random_weights:
            weights = self.np_random.dirichlet(np.ones(layout.N_OBJECTIVES))
        self.stack.reset(episode_seed, None if weights is None else np.asarray(weights, dtype=np.float64))
        return self.cell.observation(), {"episode_seed": episode_seed}

    def step(
        self, action: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], bool, bool, dict[str, Any]]:
        self._held.action = np.asarray(action, dtype=np.float32)
        self.stack.decide_next()
        total = np.zeros(layout.N_OBJECTIVES)
        for _ in range(self.stack.k):
            result = self.stack.tick(self._held).result
            total += result.reward
            self.ticks += 1
            if result.terminated or result.truncated:
                break
        info: dict[str, Any] = {"scores": result.scores.copy(), "phase": self.cell.controller.phase}
        if result.terminated or result.truncated:
            info["kpis"] = self.cell.kpi.summary()
        reward = total.astype(np.float32)
        return self.cell.observation(), reward, result.terminated, result.truncated, info

    def set_weights(self, weights: NDArray[np.float64]) -> None:
        """Change the preference weights shown in the observation, mid-episode."""
        self.cell.set_weights(np.asarray(weights, dtype=np.float64))

    def render(self) -> NDArray[np.uint8] | None:
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            from sim_client.render import CellRenderer

            self._renderer = CellRenderer(self.cell.model)
        image: NDArray[np.uint8] = self._renderer.render(self.cell.data)
        return image

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class _Held:
    """The env's action as a policy for one decision."""

    action: NDArray[np.float32] = np.zeros(layout.ACTION.size, dtype=np.float32)

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        return self.action
