"""Offscreen pictures of the cell (MuJoCo's renderer on EGL or OSMesa)."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
from numpy.typing import NDArray


class CellRenderer:
    """Renders a MuJoCo model/data pair from the overview camera."""

    def __init__(self, model: mujoco.MjModel, width: int = 640, height: int = 480) -> None:
        self.renderer = mujoco.Renderer(model, height=height, width=width)
        self.camera = model.camera("overview").id

    def render(self, data: mujoco.MjData) -> NDArray[np.uint8]:
        self.renderer.update_scene(data, camera=self.camera)
        return self.renderer.render()

    def close(self) -> None:
        self.renderer.close()


def save_png(image: NDArray[np.uint8], path: Path) -> None:
    """Write an RGB array as a PNG file."""
    from PIL import Image

    Image.fromarray(image).save(path, format="PNG")
