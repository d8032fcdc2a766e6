"""MuJoCo's warnings into Python logging, instead of MUJOCO_LOG.TXT in the working directory.

By default MuJoCo appends every warning ("Nan, Inf or huge value in CTRL ...") to
MUJOCO_LOG.TXT in whatever directory the process runs in: a checkout, or the data
volume of the container. Its own hook, `mujoco.set_mju_user_warning`, replaces that
handler for the whole process; the warnings then go to the `mujoco` logger.
"""

from __future__ import annotations

import logging

import mujoco

log = logging.getLogger("mujoco")


def _warn(message: str) -> None:
    log.warning("%s", message)


def route_warnings_to_logging() -> None:
    """Install the handler (idempotent). MuJoCo still counts each warning in `MjData.warning`."""
    mujoco.set_mju_user_warning(_warn)
