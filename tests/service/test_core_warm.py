"""The core's warm-up pass before a deciding tick: off the critical path, and without effect on the cell.

After its 50 ms sleep the core runs the decision path twice, 1.5 ms before a deciding
tick's deadline, and discards it (service/core.py, WARM_LEAD). These tests check that the
pass changes no decision and that `serve` runs it before deciding ticks only.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np

from policy_store.index import coerce_layouts
from service.channel import Reader, Writer, pipe
from service.core import ControlCore, CoreConfig, Quit, Report, Select
from sim_client.config import CellConfig
from sim_client.layout import layouts_dict
from tests.service.conftest import make_archive


def _core(archive: Path, warm_lead: float, period: float = 0.05) -> ControlCore:
    return ControlCore(
        CoreConfig(
            period=period,
            seed=4242,
            cell=CellConfig(),
            layouts=coerce_layouts(layouts_dict()),  # as the service passes them: PolicyStore.expected_layouts
            config_hash=CellConfig().config_hash(),
            archive=str(archive),
            entry="p000",
            run="running",
            warm_lead=warm_lead,
        )
    )


def test_the_warm_up_pass_changes_no_decision(tmp_path: Path) -> None:
    # A synthetic MLP: its actions depend on the whole observation, so any state the pass
    # left behind (in the entry's buffer, in the cell) would show in the trajectory.
    archive = make_archive(tmp_path / "a", n_entries=2)
    plain, warmed = _core(archive, 0.0), _core(archive, 0.001)
    warm_calls = 0
    for _ in range(200):
        if warmed.stack.decides_next:
            assert warmed.warm() > 0.0
            warm_calls += 1
        a, b = plain.tick(), warmed.tick()
        assert a.decided == b.decided
        np.testing.assert_array_equal(plain.stack.action, warmed.stack.action)
    assert warm_calls == 200 // CellConfig().decision_ticks
    np.testing.assert_array_equal(plain.cell.data.qpos, warmed.cell.data.qpos)
    assert plain.totals == warmed.totals


def _serve(core: ControlCore, n_reports: int, select_after: int | None = None) -> list[Report]:
    """Run `serve` on a thread and collect reports; after the first deciding report at or past
    `select_after`, send a Select of entry p001 (the next tick would otherwise hold)."""
    cmd_r, cmd_w = pipe()
    rep_r, rep_w = pipe()
    commands, out = Reader(cmd_r), Writer(rep_w)
    thread = threading.Thread(target=core.serve, args=(commands, out), daemon=True)
    thread.start()
    reports: list[Report] = []
    reader, writer = Reader(rep_r), Writer(cmd_w)
    deadline = time.monotonic() + 30
    selected = False
    while len(reports) < n_reports and time.monotonic() < deadline:
        new = [r for r in reader.read() if isinstance(r, Report)]
        reports += new
        if select_after is not None and not selected and len(reports) >= select_after and new and new[-1].decided:
            writer.send(Select(next(iter(core.archives)), "p001", token=7))
            selected = True
        time.sleep(0.002)
    writer.send(Quit())
    thread.join(10)
    assert not thread.is_alive(), "serve did not return on Quit"
    for fd in (cmd_r, cmd_w, rep_r, rep_w):
        os.close(fd)
    return reports


def test_serve_warms_before_deciding_ticks_only(tmp_path: Path) -> None:
    archive = make_archive(tmp_path / "a", n_entries=2)
    reports = _serve(_core(archive, 0.001, period=0.01), 30)
    assert len(reports) >= 30
    decided = [r for r in reports if r.decided]
    held = [r for r in reports if not r.decided]
    assert decided and held
    assert all(r.warm_s > 0.0 for r in decided)
    assert all(r.warm_s == 0.0 for r in held)


def test_no_warm_up_pass_when_the_lead_is_zero(tmp_path: Path) -> None:
    archive = make_archive(tmp_path / "a", n_entries=2)
    reports = _serve(_core(archive, 0.0, period=0.01), 12)
    assert any(r.decided for r in reports)
    assert all(r.warm_s == 0.0 for r in reports)


def test_a_switch_decision_between_hold_ticks_is_warmed_too(tmp_path: Path) -> None:
    # The Select lands ~45 ms before the next early wake-up, which reads it, sees the tick
    # will decide on p001 and warms that entry's path.
    archive = make_archive(tmp_path / "a", n_entries=2)
    reports = _serve(_core(archive, 0.0015), 14, select_after=6)
    (switch,) = [r for r in reports if r.switch == 7]
    before = reports[reports.index(switch) - 1]
    assert before.decided, "the tick before the switch decided, so the switch tick would have held"
    assert switch.decided and switch.warm_s > 0.0
    assert switch.snapshot.entry == "p001"
