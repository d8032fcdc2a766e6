"""Shared fixtures. Heavy objects are built once per session where it is safe."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
