"""Shared fixtures. Heavy objects are built once per session where it is safe."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")


from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session", autouse=True)
def no_mujoco_log() -> Iterator[None]:
    """MuJoCo's warnings go to logging, and no test may leave MUJOCO_LOG.TXT in the checkout.

    Subprocesses started as `apo-morl ...` install the same handler in apo_morl.cli.main.
    """
    from sim_client.mjlog import route_warnings_to_logging

    route_warnings_to_logging()
    path = REPO / "MUJOCO_LOG.TXT"
    before = path.stat().st_size if path.exists() else -1
    yield
    after = path.stat().st_size if path.exists() else -1
    assert after == before, f"a test made MuJoCo write {path}: {path.read_text()[-500:]}"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Files with a slow or container test run first, each file's tests kept together and in order.

    The suite runs on two workers with --dist loadfile, which hands out whole files in this
    order; a long file handed out last leaves one worker idle while the other finishes it.
    """
    heavy = {item.path for item in items if item.get_closest_marker("slow") or item.get_closest_marker("container")}
    items.sort(key=lambda item: item.path not in heavy)  # stable: files stay contiguous
