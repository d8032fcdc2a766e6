"""What the controller sees: noisy part measurements, a tracker and a classifier.

The camera reports every part on the belt each tick with Gaussian noise on its
position, yaw and three dimensions; it never reports the type. The tracker
averages measurements in belt coordinates (the belt encoder gives the belt's
travel exactly, as in conveyor tracking), so the estimate sharpens while a part
rides towards the pick zone. The classifier maps measured dimensions to a
station by the nearest nominal shape.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from sim_client import specs

_PROTOTYPES = np.array([t.dims for t in specs.OBJECT_TYPES])


def classify(dims: NDArray[np.float64]) -> int:
    """Type index whose nominal (L, W, H) is nearest to the measured dimensions."""
    d = np.asarray(dims, dtype=np.float64)
    length, width = max(d[0], d[1]), min(d[0], d[1])
    meas = np.array([length, width, d[2]])
    return int(np.argmin(np.sum((_PROTOTYPES - meas) ** 2, axis=1)))


def station_of(type_index: int) -> str:
    return specs.OBJECT_TYPES[type_index].station


#: The tracker averages the last few measurements (an exponential window of
#: about this many ticks), so it sharpens the estimate yet follows a part that
#: slips on the belt or is nudged.
TRACK_WINDOW = 8

#: A measured (L, W, H) this far (m, Euclidean) from a track's mean is a part
#: that fell onto another face: 6 sigma of the camera's 2 mm noise, below the
#: 14 mm that the thinnest prism changes by when it rolls onto its side.
DIMS_JUMP = 0.012


Dims = tuple[float, float, float]


def visible_pose(rot: NDArray[np.float64], dims: Dims) -> tuple[float, Dims]:
    """Yaw and (L, W, H) that a top-down camera sees of a box part with rotation `rot`.

    Upright (body z vertical) that is the body's yaw and its nominal dimensions. A
    part knocked onto another face shows another footprint: its yaw is the heading
    of its first horizontal axis and its height the dimension along the vertical
    one. Reading the heading of the body's x axis instead, once that axis stood
    up, put the jaws 40 degrees off a rolled-over cube, and the next grasp pressed
    it into the belt with 86 N (issue 11, seed 70 009).
    """
    up = int(np.argmax(np.abs(rot[2])))
    if up == 2:
        return math.atan2(rot[1, 0], rot[0, 0]), dims
    i, j = (k for k in range(3) if k != up)
    return math.atan2(rot[1, i], rot[0, i]), (dims[i], dims[j], dims[up])


@dataclass
class Track:
    """Running estimate of one part, in belt coordinates.

    Pose terms are exponentially weighted (a plain mean for the first
    TRACK_WINDOW samples); the dimensions are a plain mean, restarted (with the
    yaw) when a measurement jumps by DIMS_JUMP: the part fell onto another face.
    """

    n: int = 0
    x: float = 0.0
    b: float = 0.0  # y minus belt travel
    yaw_c: float = 0.0  # mean of cos(2 yaw): parts are symmetric under a half turn
    yaw_s: float = 0.0
    dims_sum: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    dims_n: int = 0

    def update(self, x: float, y: float, yaw: float, dims: NDArray[np.float64], travel: float) -> None:
        self.n += 1
        a = 1.0 / min(self.n, TRACK_WINDOW)
        self.x += a * (x - self.x)
        self.b += a * (y - travel - self.b)
        self.yaw_c += a * (math.cos(2 * yaw) - self.yaw_c)
        self.yaw_s += a * (math.sin(2 * yaw) - self.yaw_s)
        if self.dims_n and float(np.linalg.norm(dims - self.dims_sum / self.dims_n)) > DIMS_JUMP:
            self.dims_sum, self.dims_n = np.array(dims, dtype=np.float64), 1
            self.yaw_c, self.yaw_s = math.cos(2 * yaw), math.sin(2 * yaw)
            return
        self.dims_sum += dims
        self.dims_n += 1

    def position(self, travel: float) -> tuple[float, float]:
        return self.x, self.b + travel

    @property
    def yaw(self) -> float:
        """Mean yaw in (-pi/2, pi/2]."""
        return 0.5 * math.atan2(self.yaw_s, self.yaw_c)

    @property
    def dims(self) -> NDArray[np.float64]:
        return self.dims_sum / self.dims_n


class Camera:
    """Noisy measurements of parts on the belt."""

    def __init__(self, rng: np.random.Generator, sigma: float, yaw_sigma_deg: float) -> None:
        self.rng = rng
        self.sigma = sigma
        self.yaw_sigma = math.radians(yaw_sigma_deg)

    def measure(
        self, pos: NDArray[np.float64], yaw: float, dims: tuple[float, float, float]
    ) -> tuple[float, float, float, NDArray[np.float64]]:
        n = self.rng.normal(size=6)
        return (
            float(pos[0] + self.sigma * n[0]),
            float(pos[1] + self.sigma * n[1]),
            float(yaw + self.yaw_sigma * n[2]),
            np.asarray(dims) + self.sigma * n[3:6],
        )
