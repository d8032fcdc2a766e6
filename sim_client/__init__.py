"""The MuJoCo sorting cell: a UR5 with an RG2 gripper, a conveyor and four stations."""

import os

# Offscreen rendering without a display: must be set before MuJoCo is imported.
os.environ.setdefault("MUJOCO_GL", "egl")
