from __future__ import annotations

import pytest

from sim_client.cell import Cell
from sim_client.config import CellConfig


@pytest.fixture()
def cell() -> Cell:
    return Cell()


@pytest.fixture()
def quiet_cell() -> Cell:
    """A cell with nobody walking in: objective comparisons without the person's randomness."""
    return Cell(CellConfig(person_enabled=False))
