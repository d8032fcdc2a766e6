"""The scripted baseline ("PID + trajectory planning"): the same controller, fixed settings."""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import NDArray

from sim_client import layout

#: Physical set points of the scripted controller: 80 % joint speed, the
#: article's 40 N grip, the nominal 0.3 m/s belt, 40 mm clearance, 0.1 s settle
#: before the jaws open (in layout.ACTION_FIELDS order).
SCRIPTED_SETTINGS: Final = np.array([0.8, 40.0, 0.3, 0.04, 0.1])


def scripted_action(belt_speed: float | None = None) -> NDArray[np.float32]:
    """The fixed [-1, 1] action of the scripted controller (optionally another belt speed)."""
    phys = SCRIPTED_SETTINGS.copy()
    if belt_speed is not None:
        phys[layout.ACTION.names.index("belt_speed")] = belt_speed
    return layout.physical_to_action(phys)


class ScriptedPolicy:
    """The scripted controller behind the common `act(obs) -> action` contract."""

    def __init__(self, belt_speed: float | None = None) -> None:
        self._action = scripted_action(belt_speed)

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        return self._action.copy()
