"""The scene is built from the public facts (../shared/docs/cell-facts.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_client import specs
from sim_client.cell import Cell
from sim_client.config import CellConfig

FACT_MASSES = {
    "shoulder_link": 3.7,
    "upper_arm_link": 8.393,
    "forearm_link": 2.275,
    "wrist_1_link": 1.219,
    "wrist_2_link": 1.219,
    "wrist_3_link": 0.1879,
}
FACT_OBJECTS = {  # kind: (count, L, W, H mm, mass kg, station)
    "cube": (5, 50, 50, 50, 0.125, "high"),
    "long_narrow_prism": (3, 100, 30, 30, 0.090, "medium"),
    "short_wide_prism": (2, 60, 50, 30, 0.090, "low"),
    "short_thin_prism": (2, 70, 25, 15, 0.026, "reject"),
}


@pytest.mark.parametrize("body", sorted(FACT_MASSES))
def test_link_masses(cell: Cell, body: str) -> None:
    assert cell.model.body(body).mass[0] == pytest.approx(FACT_MASSES[body], rel=1e-6)


def test_link_inertias_come_from_geoms(cell: Cell) -> None:
    for body in FACT_MASSES:
        inertia = cell.model.body(body).inertia
        assert np.all(inertia > 0), body


def test_joint_limits_speed_and_torque(cell: Cell) -> None:
    m = cell.model
    for j, tau in zip(
        ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3"),
        (150, 150, 150, 28, 28, 28),
        strict=True,
    ):
        jid = m.joint(j).id
        assert tuple(m.jnt_actfrcrange[jid]) == (-tau, tau)
        assert m.jnt_range[jid][1] == pytest.approx(2 * math.pi, rel=1e-6)
    assert pytest.approx(math.pi) == specs.JOINT_SPEED_LIMIT


@pytest.mark.parametrize("name", sorted(FACT_OBJECTS))
def test_objects_match_facts(cell: Cell, name: str) -> None:
    count, length, width, height, mass, station = FACT_OBJECTS[name]
    idx = [i for i, t in enumerate(specs.OBJECT_BODY_TYPES) if specs.OBJECT_TYPES[t].name == name]
    assert len(idx) == count
    for i in idx:
        size = 2000 * cell.model.geom(f"obj_{i}").size  # full extents, mm
        np.testing.assert_allclose(size, (length, width, height), atol=1e-9)
        assert cell.model.body(f"obj_{i}").mass[0] == pytest.approx(mass, rel=0.02)
        assert specs.OBJECT_TYPES[specs.OBJECT_BODY_TYPES[i]].station == station
    assert sum(t.count for t in specs.OBJECT_TYPES) == 12


def test_stations_conveyor_and_barrier(cell: Cell) -> None:
    m = cell.model
    for station, (x, y) in {
        "high": (0.3, 0.4),
        "medium": (0.3, -0.4),
        "low": (-0.3, -0.4),
        "reject": (-0.3, 0.4),
    }.items():
        g = m.geom(f"table_{station}")
        np.testing.assert_allclose(m.geom_pos[g.id][:2], (x, y))
        np.testing.assert_allclose(2 * m.geom_size[g.id][:2], (0.2, 0.2))
        assert m.geom_pos[g.id][2] + m.geom_size[g.id][2] == pytest.approx(0.4)
    belt = m.geom("belt")
    np.testing.assert_allclose(2 * m.geom_size[belt.id][:2], (0.3, 1.5))
    top = m.body("belt").pos[2] + m.geom_size[belt.id][2]
    assert top == pytest.approx(0.4)
    assert m.geom("barrier_px").pos[0] == pytest.approx(1.2)
    assert 2 * m.geom("barrier_px").size[2] == pytest.approx(1.8)


def test_gripper_pads_and_force_range(cell: Cell) -> None:
    m = cell.model
    pads = [i for i in range(m.ngeom) if m.geom(i).name.startswith("pad_")]
    assert len(pads) == 8
    assert all(m.geom_friction[i][0] == pytest.approx(0.6) for i in pads)
    assert specs.GRIP_FORCE_RANGE == (20.0, 120.0)
    jaw = m.tendon("jaw").id
    assert m.jnt_range[m.joint("finger_right").id][1] * 2 == pytest.approx(specs.JAW_STROKE)
    assert jaw >= 0


def test_physics_step_is_fine_enough() -> None:
    cfg = CellConfig()
    assert cfg.sim_dt <= 0.005
    assert cfg.n_substeps * cfg.sim_dt == pytest.approx(cfg.ctrl_dt)
    with pytest.raises(ValueError, match="does not divide"):
        _ = CellConfig(sim_dt=0.003).n_substeps
