"""The MuJoCo sorting cell: a UR5 with an RG2 gripper, a conveyor and four stations.

Importing the package registers the Gymnasium environment `SortingCell-v0`.
"""

import os

# Offscreen rendering without a display: must be set before MuJoCo is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium

ENV_ID = "SortingCell-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="sim_client.env:SortingCellEnv")
