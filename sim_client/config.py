"""One config object for the cell: timing, disturbances, sensing and episodes."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

ASSETS = Path(__file__).parent / "assets"
SCENE_XML = ASSETS / "cell.xml"


@dataclass(frozen=True)
class ObjectiveScales:
    """Constants that map raw episode KPIs to the [0, 1] objective scores.

    Each score is linear between a floor (score 0) and a ceiling (score 1) and
    clipped, except safety, which decays exponentially with the accumulated
    penalty. docs/objectives.md gives the measurements behind the constants.
    """

    throughput_max: float = 24.0
    """correct placements/min scoring 1 (2.5 s a part, about the arm's limit at full speed)."""
    cycle_best: float = 2.0
    """s per cycle scoring 1 (about the arm's limit)."""
    cycle_worst: float = 10.0
    """s per cycle scoring 0."""
    energy_best: float = 100.0
    """J per placement scoring 1."""
    energy_worst: float = 700.0
    """J per placement scoring 0."""
    precision_worst: float = 8.0
    """mean pose error in mm scoring 0 (0 mm scores 1)."""
    wear_worst: float = 10.0
    """wear index per placement scoring 0 (0 scores 1)."""
    safety_scale: float = 1.0
    """exposure risk (mean TCP speed in the collaborative zone / 250 mm/s, plus penalties) that
    reduces the safety score to 1/e."""
    collision_penalty: float = 5.0
    """risk added per collision event."""


@dataclass(frozen=True)
class CellConfig:
    """Everything that defines one cell configuration. Hashed into archives."""

    ctrl_dt: float = 0.05
    """control period, s (20 Hz)."""
    sim_dt: float = 0.002
    """physics step, s; must divide ctrl_dt."""
    time_cap: float = 120.0
    """episode time cap, s (the scripted controller resolves its 12 parts in about 45 s)."""
    arrival_rate: float = 0.5
    """Poisson arrival rate of parts on the belt, 1/s: above what the arm can take (about
    0.27/s), so the infeed never starves the cell and throughput measures the controller
    (the article's 0.2/s left the arm waiting; docs/objectives.md)."""
    min_spacing: float = 0.2
    """minimum distance between consecutive parts on the belt, m."""
    belt_variation: float = 0.10
    """relative amplitude of the belt speed disturbance."""
    belt_accel: float = 0.5
    """belt acceleration limit, m/s^2."""
    sensor_noise: float = 0.002
    """std of measured part position and dimensions, m."""
    yaw_noise_deg: float = 2.0
    """std of measured part yaw, degrees."""
    person_enabled: bool = True
    """whether a person walks into the cell."""
    person_first_visit: tuple[float, float] = (2.0, 10.0)
    """range of the start of the person's first visit, s (every episode has one)."""
    person_gap: tuple[float, float] = (15.0, 25.0)
    """range of the time from the end of one visit to the start of the next, s."""
    sleep: bool = True
    """let MuJoCo put resting parts to sleep (a pure speed-up)."""
    safety_filter: bool = True
    """speed-and-separation monitoring inside the cell (sim_client.safety); on everywhere the
    project runs a policy, off only for tests of the raw cell."""
    decision_ticks: int = 5
    """control ticks per policy decision: the policy acts every 0.25 s and its action is held
    in between, in training, evaluation and the service alike (sim_client.control)."""
    scales: ObjectiveScales = field(default_factory=ObjectiveScales)

    @property
    def n_substeps(self) -> int:
        """Physics steps per control step, derived from the two periods."""
        n = round(self.ctrl_dt / self.sim_dt)
        if abs(n * self.sim_dt - self.ctrl_dt) > 1e-9:
            raise ValueError(f"sim_dt {self.sim_dt} does not divide ctrl_dt {self.ctrl_dt}")
        return n

    @property
    def max_steps(self) -> int:
        return round(self.time_cap / self.ctrl_dt)

    def config_hash(self) -> str:
        """sha256 over this config and the MJCF assets: the archive's cell identity."""
        h = hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode())
        for path in sorted(ASSETS.glob("*.xml")):
            h.update(path.name.encode())
            h.update(path.read_bytes())
        return h.hexdigest()
